"""The typed error every component raises and every transport carries: code, message, param."""

from __future__ import annotations

from enum import Enum

from pydantic import BaseModel, ValidationError, model_serializer


class ErrorCode(str, Enum):
    """Machine-readable error codes. Transports map them to status codes in one place."""

    INVALID_REQUEST = "invalid_request"  # a field is wrong; `param` names it
    UNSUPPORTED_VERSION = "unsupported_version"  # protocol version this server does not speak
    INVALID_FRAME = "invalid_frame"  # binary frame malformed or truncated
    UNSUPPORTED_MEDIA_TYPE = "unsupported_media_type"
    IMAGE_NOT_FOUND = "image_not_found"  # referenced by hash, not held: re-send the bytes
    INVALID_IMAGE = "invalid_image"  # corrupt, too large, decompression bomb
    INVALID_ANSWER_TOKEN = "invalid_answer_token"  # a token no answer may hold (vision placeholder, <|im_start|>)
    TOO_LONG = "too_long"  # prompt + answer over the maximum sequence length
    PAYLOAD_TOO_LARGE = "payload_too_large"  # body over the server's size limit
    UNAUTHORIZED = "unauthorized"  # no bearer token, or the wrong one (HTTP with a token set)
    NOT_READY = "not_ready"  # model still loading
    OVERLOADED = "overloaded"  # busy: queue full, or dropped past its deadline; retry after `retry_after_s`, elsewhere first
    INTERNAL = "internal_error"

    @property
    def retryable(self) -> bool:
        return self in (ErrorCode.NOT_READY, ErrorCode.OVERLOADED, ErrorCode.INTERNAL)


# The HTTP status of each code, defined once: the HTTP server answers with it, and the clients
# carry it on every `SopdError` they raise from a reply (over zenoh too, which has no status of
# its own), so a caller tells a refusal (4xx) from an outage (5xx) the same way on both.
HTTP_STATUS = {
    ErrorCode.INVALID_REQUEST: 400,
    ErrorCode.UNSUPPORTED_VERSION: 400,
    ErrorCode.INVALID_FRAME: 400,
    ErrorCode.INVALID_IMAGE: 400,
    ErrorCode.INVALID_ANSWER_TOKEN: 422,  # well-formed, but holds a token no answer may hold
    ErrorCode.TOO_LONG: 400,
    ErrorCode.IMAGE_NOT_FOUND: 409,  # the server's state lacks it: re-send the bytes
    ErrorCode.PAYLOAD_TOO_LARGE: 413,
    ErrorCode.UNAUTHORIZED: 401,
    ErrorCode.UNSUPPORTED_MEDIA_TYPE: 415,
    ErrorCode.NOT_READY: 503,
    ErrorCode.OVERLOADED: 503,
    ErrorCode.INTERNAL: 500,
}


class ErrorInfo(BaseModel):
    """What a caller needs to fix a request: `param` is a field path such as `answers[0][3]`."""

    message: str
    type: str = "invalid_request_error"
    param: str | None = None
    code: ErrorCode = ErrorCode.INVALID_REQUEST
    # How long to wait before trying this replica again (overloaded, not_ready): over HTTP also
    # the Retry-After header (whole seconds, so this is the precise one); over zenoh, which has
    # no headers, the only place it travels.
    retry_after_s: float | None = None

    @model_serializer(mode="wrap")
    def _retry_only_when_set(self, handler):
        # the OpenAI-style error is {message, type, param, code}: the retry hint only when there is one
        data = handler(self)
        if data.get("retry_after_s") is None:
            data.pop("retry_after_s", None)
        return data


class ErrorReply(BaseModel):
    error: ErrorInfo


class SopdError(Exception):
    """A domain error with a code; raised by schema checks, the engine and the clients alike."""

    def __init__(self, code: ErrorCode, message: str, param: str | None = None, *, status: int | None = None,
                 retry_after: float | None = None):
        super().__init__(f"[{code.value}] {message}" + (f" (param: {param})" if param else ""))
        self.code = code
        self.message = message
        self.param = param
        self.retry_after = retry_after  # seconds, for a busy replica (ErrorInfo.retry_after_s)
        # The HTTP reply's status where there was one, else the status of `code` (HTTP_STATUS):
        # the same number whichever transport (or none, for LocalTeacher) the error came over.
        self.status = status if status is not None else HTTP_STATUS[code]

    @property
    def is_refusal(self) -> bool:
        """The teacher refused this request (a 4xx: bad request, a token no answer may hold, too
        long, unauthorized): sending it again, or later, gets the same answer. A busy replica
        (`overloaded`, 503) is not a refusal: the same request succeeds later or elsewhere."""
        return 400 <= self.status < 500

    @property
    def info(self) -> ErrorInfo:
        kind = "server_error" if self.code in (ErrorCode.INTERNAL, ErrorCode.NOT_READY, ErrorCode.OVERLOADED) else "invalid_request_error"
        if self.code == ErrorCode.UNAUTHORIZED:
            kind = "authentication_error"
        return ErrorInfo(message=self.message, type=kind, param=self.param, code=self.code, retry_after_s=self.retry_after)

    @classmethod
    def from_info(cls, info: ErrorInfo, status: int | None = None, retry_after: float | None = None) -> "SopdError":
        """The error a reply carried; `retry_after`: the HTTP header's, used when the body has none."""
        return cls(info.code, info.message, info.param, status=status,
                   retry_after=info.retry_after_s if info.retry_after_s is not None else retry_after)


class TransportFailure(Exception):
    """One try failed on its way (no reply, replica gone, replica refused): retry on another replica."""


class FieldError(ValueError):
    """Raised inside schema validators when the precise field path is known (e.g. answers[2][7])."""

    def __init__(self, param: str, message: str):
        super().__init__(message)
        self.param = param
        self.message = message


def field_path(loc: tuple) -> str:
    """('answers', 0, 3) -> 'answers[0][3]'; union branch and discriminator segments are dropped."""
    out, prev = "", None
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif "[" in part or "-" in part or part == "str" or (isinstance(prev, int) and part in _PART_TAGS):
            pass  # branch names such as 'list[...]', 'function-after' or a content part's tag
        else:
            out += ("." if out else "") + part
        prev = part
    return out


_PART_TAGS = {"text", "image"}


def from_validation_error(exc: ValidationError) -> SopdError:
    """The most specific pydantic error as an INVALID_REQUEST (or UNSUPPORTED_VERSION) naming its field."""
    # With unions (content: str | list[part]) pydantic reports every branch: the deepest is the real one.
    err = max(exc.errors(include_url=False), key=lambda e: len(e["loc"]))
    param = field_path(tuple(err["loc"]))
    ctx_error = (err.get("ctx") or {}).get("error")
    if isinstance(ctx_error, FieldError):
        param = ctx_error.param
        return SopdError(ErrorCode.INVALID_REQUEST, f"{param}: {ctx_error.message}", param)
    message = err["msg"].removeprefix("Value error, ")
    code = ErrorCode.UNSUPPORTED_VERSION if param == "version" else ErrorCode.INVALID_REQUEST
    return SopdError(code, f"{param}: {message}" if param else message, param or None)
