"""The optional bearer token of the HTTP transport: where it comes from, and one constant-time check.

The same two environment variables serve both sides, so one Kubernetes / compose secret configures
a replica and its students alike:

- `SOPD_TEACHER_TOKEN_FILE`: a file holding the token (a mounted secret); what
  `--teacher-token-file` defaults to, on `sopd teacher serve` and on its clients alike
  (protocol/flags.py);
- `SOPD_TEACHER_TOKEN`: the token itself, used when no file is named.

A file wins over the variable. Surrounding whitespace (the newline `echo` leaves) is stripped; an
empty token is an error, never "no token". The token is never logged or put in an error message.
Over zenoh the network is guarded by the router's user/password (and TLS) instead.
"""

from __future__ import annotations

import hmac
import os
from pathlib import Path

TOKEN_ENV = "SOPD_TEACHER_TOKEN"
TOKEN_FILE_ENV = "SOPD_TEACHER_TOKEN_FILE"
# The student's server (`sopd student serve`) reads its own pair: a robot that may ask the student
# for actions has no business scoring with the teacher, so the two secrets are kept apart.
STUDENT_TOKEN_ENV = "SOPD_STUDENT_TOKEN"
STUDENT_TOKEN_FILE_ENV = "SOPD_STUDENT_TOKEN_FILE"


class TokenError(ValueError):
    """A token file that cannot be read, or a token that is empty."""


def read_token(token_file: str | Path | None = None, *, env: str = TOKEN_ENV, file_env: str = TOKEN_FILE_ENV) -> str | None:
    """The token from `token_file`, else $`file_env`, else $`env` (default the teacher's pair); None
    if none is set. Raises TokenError naming the file (never the token) when it is unusable."""
    path = token_file or os.environ.get(file_env) or None
    if path is not None:
        try:
            token = Path(path).read_text().strip()
        except OSError as e:
            raise TokenError(f"bearer token file {path}: {e.strerror or e}") from None
        if not token:
            raise TokenError(f"bearer token file {path} is empty")
        return token
    token = os.environ.get(env)
    if token is None:
        return None
    if not token.strip():
        raise TokenError(f"${env} is set but empty")
    return token.strip()


def authorization(token: str) -> str:
    """The `Authorization` header value a client sends."""
    return f"Bearer {token}"


def check(header: str | bytes | None, token: str) -> str | None:
    """None when `header` (the request's Authorization value) carries `token`; else why not, as the
    RFC 6750 error of the `WWW-Authenticate` challenge ("" when no credentials were sent)."""
    if not header:
        return ""
    raw = header.encode("latin-1") if isinstance(header, str) else header
    scheme, _, credentials = raw.partition(b" ")
    if scheme.lower() != b"bearer":
        return ""
    # compare_digest takes time independent of where the two differ (it does reveal the length)
    return None if hmac.compare_digest(credentials.strip(), token.encode()) else "invalid_token"
