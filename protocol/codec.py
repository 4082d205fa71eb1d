"""The binary frame and the JSON view of the same schema.

Frame layout (all integers little-endian):

    offset 0   4 bytes  magic b"SOPD"
           4   u16      protocol version
           6   u8       kind (1 = score request, 2 = score reply)
           7   u8       flags (0; reserved)
           8   u32      header length H
          12   H bytes  header: UTF-8 JSON of the non-tensor fields
        12+H   rest     tensors as a safetensors blob (raw little-endian arrays with dtype and shape)

Nothing here unpickles: safetensors parses a JSON header and copies raw bytes. Either encoding
ends in the same pydantic model, so validation is the same for both. Every malformed frame is an
`invalid_frame` (400) naming what is wrong, never another exception: a header nested past the
parser's recursion limit, answer lengths that are negative, unsigned past int64 or sum past the
ids sent (checked one by one before any sum, which could wrap), tensors of the wrong dtype or
shape (benchmarks/hostile_input.py generates such frames; tests/test_hostile_input.py sends them).
"""

from __future__ import annotations

import json
import struct

import numpy as np
from pydantic import BaseModel, ValidationError
from safetensors import SafetensorError
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from protocol.errors import ErrorCode, SopdError, from_validation_error
from protocol.schema import PROTOCOL_VERSION, ScoreReply, ScoreRequest

BINARY = "application/vnd.sopd.frame"
JSON = "application/json"
# The seconds a client waits for a reply, sent with a score or generate request (HTTP header; over
# zenoh the query parameter `timeout`): a request still queued past it is dropped unscored.
TIMEOUT_HEADER = "x-sopd-timeout"

MAGIC = b"SOPD"
KIND_REQUEST = 1
KIND_REPLY = 2
_PREFIX = struct.Struct("<4sHBBI")

_REPLY_TENSORS = ("topk_ids", "topk_logprobs", "tail_logprob", "entropy", "sampled_logprob", "full_logprobs")


def _frame(kind: int, header: dict, tensors: dict[str, np.ndarray]) -> bytes:
    head = json.dumps(header, separators=(",", ":")).encode()
    # safetensors rejects zero-sized tensors in some versions; top_k=0 gives [N, 0], so skip those
    # and let the header's shape fields rebuild them.
    body = st_save({k: np.ascontiguousarray(v) for k, v in tensors.items() if v.size > 0}) if tensors else b""
    return _PREFIX.pack(MAGIC, PROTOCOL_VERSION, kind, 0, len(head)) + head + body


def _unframe(buf: bytes, kind: int) -> tuple[dict, dict[str, np.ndarray]]:
    if len(buf) < _PREFIX.size:
        raise SopdError(ErrorCode.INVALID_FRAME, f"frame is {len(buf)} bytes, shorter than its {_PREFIX.size}-byte prefix")
    magic, version, got_kind, _flags, head_len = _PREFIX.unpack_from(buf)
    if magic != MAGIC:
        raise SopdError(ErrorCode.INVALID_FRAME, f"bad magic {magic!r}; expected {MAGIC!r} (is this a sopd frame?)")
    if version != PROTOCOL_VERSION:
        raise SopdError(ErrorCode.UNSUPPORTED_VERSION, f"frame protocol version {version}; this side speaks {PROTOCOL_VERSION}", "version")
    if got_kind != kind:
        raise SopdError(ErrorCode.INVALID_FRAME, f"frame kind {got_kind}, expected {kind}")
    end = _PREFIX.size + head_len
    if end > len(buf):
        raise SopdError(ErrorCode.INVALID_FRAME, f"truncated frame: header says {head_len} bytes, {len(buf) - _PREFIX.size} present")
    try:
        header = json.loads(buf[_PREFIX.size : end])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SopdError(ErrorCode.INVALID_FRAME, f"frame header is not valid JSON: {e}") from None
    except RecursionError:  # json's parser recurses per level: "[[[[..." past Python's limit
        raise SopdError(ErrorCode.INVALID_FRAME, "frame header JSON is nested too deeply") from None
    if not isinstance(header, dict):
        raise SopdError(ErrorCode.INVALID_FRAME, "frame header must be a JSON object")
    tensors: dict[str, np.ndarray] = {}
    if end < len(buf):
        try:
            tensors = st_load(bytes(buf[end:]))
        except (SafetensorError, ValueError, OverflowError) as e:
            raise SopdError(ErrorCode.INVALID_FRAME, f"tensor section is malformed or truncated: {e}") from None
    return header, tensors


def _tensor(tensors: dict[str, np.ndarray], name: str, ndim: int, kinds: str, shape_if_empty=None) -> np.ndarray:
    if name not in tensors:
        if shape_if_empty is not None:
            return np.zeros(shape_if_empty, dtype=np.float32 if "f" in kinds else np.int32)
        raise SopdError(ErrorCode.INVALID_FRAME, f"frame lacks tensor {name!r}", name)
    t = tensors[name]
    if t.ndim != ndim or t.dtype.kind not in kinds:
        raise SopdError(ErrorCode.INVALID_FRAME, f"tensor {name!r} has dtype {t.dtype} shape {t.shape}; expected {ndim}-d of kind {kinds!r}", name)
    return t


def _validate(model: type[BaseModel], data: dict) -> BaseModel:
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise from_validation_error(e) from None


# ---------------------------------------------------------------------------------------------


def encode_request(req: ScoreRequest, content_type: str = BINARY) -> bytes:
    # No `group` key without a group: the frame stays what a teacher from before groups reads.
    unset = {"group"} if req.group is None else set()
    if content_type == JSON:
        return req.model_dump_json(exclude=unset).encode()
    header = req.model_dump(mode="json", exclude={"images", "answers", *unset})
    header["images"] = [b.sha256 for b in req.images]
    tensors = {
        "answers": np.fromiter((t for a in req.answers for t in a), dtype=np.int32, count=req.n_answer_tokens),
        "answer_lengths": np.asarray([len(a) for a in req.answers], dtype=np.int32),
    }
    for i, blob in enumerate(req.images):
        tensors[f"image.{i}"] = np.frombuffer(blob.data, dtype=np.uint8)
    return _frame(KIND_REQUEST, header, tensors)


def decode_request(body: bytes, content_type: str = BINARY) -> ScoreRequest:
    if content_type == JSON:
        try:
            return ScoreRequest.model_validate_json(body)
        except ValidationError as e:
            if any(err["type"] == "json_invalid" for err in e.errors()):
                raise SopdError(ErrorCode.INVALID_REQUEST, f"body is not valid JSON: {e.errors()[0]['msg']}") from None
            raise from_validation_error(e) from None
    header, tensors = _unframe(body, KIND_REQUEST)
    ids = _tensor(tensors, "answers", 1, "iu")
    lengths = _tensor(tensors, "answer_lengths", 1, "iu")
    n = ids.shape[0]
    # Each length on its own first: a sum of huge ones wraps round, and uint64 offsets turn to float.
    if lengths.size and (lengths.min() < 0 or lengths.max() > n):
        bad = lengths[(lengths < 0) | (lengths > n)][0]
        raise SopdError(ErrorCode.INVALID_FRAME, f"answer_lengths holds {bad}, outside 0..{n} (the answer ids sent)", "answers")
    lengths = lengths.astype(np.int64)
    if int(lengths.sum()) != n:
        raise SopdError(ErrorCode.INVALID_FRAME, f"answer_lengths sum to {int(lengths.sum())} but {n} answer ids were sent", "answers")
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    header["answers"] = [ids[offsets[i] : offsets[i + 1]].tolist() for i in range(len(lengths))]
    hashes = header.get("images", [])
    if not isinstance(hashes, list):
        raise SopdError(ErrorCode.INVALID_FRAME, "header field images must be a list of sha256", "images")
    header["images"] = [{"sha256": h, "data": _tensor(tensors, f"image.{i}", 1, "u").tobytes()} for i, h in enumerate(hashes)]
    return _validate(ScoreRequest, header)


def encode_reply(reply: ScoreReply, content_type: str = BINARY) -> bytes:
    if content_type == JSON:
        return reply.model_dump_json().encode()
    header = reply.model_dump(mode="json", exclude=set(_REPLY_TENSORS))
    header["has_full_logprobs"] = reply.full_logprobs is not None
    tensors = {name: getattr(reply, name) for name in _REPLY_TENSORS if getattr(reply, name) is not None}
    return _frame(KIND_REPLY, header, tensors)


def decode_reply(body: bytes, content_type: str = BINARY) -> ScoreReply:
    if content_type.startswith(JSON):
        try:
            return ScoreReply.model_validate_json(body)
        except ValidationError as e:
            raise from_validation_error(e) from None
    header, tensors = _unframe(body, KIND_REPLY)
    n, k = sum(header.get("lengths", [])), int(header.get("top_k", 0))
    has_full = header.pop("has_full_logprobs", False)
    header["topk_ids"] = _tensor(tensors, "topk_ids", 2, "iu", (n, k) if n * k == 0 else None)
    header["topk_logprobs"] = _tensor(tensors, "topk_logprobs", 2, "f", (n, k) if n * k == 0 else None)
    for name in ("tail_logprob", "entropy", "sampled_logprob"):
        header[name] = _tensor(tensors, name, 1, "f", (0,) if n == 0 else None)
    header["full_logprobs"] = _tensor(tensors, "full_logprobs", 2, "f") if has_full else None
    return _validate(ScoreReply, header)
