"""Everything that crosses the wire: schemas, the binary frame, the tokenizer fingerprint, the clients.

Importable without torch (numpy, pydantic, httpx and safetensors; zenoh only for zenoh: addresses).
"""

from protocol.errors import ErrorCode, ErrorInfo, SopdError
from protocol.schema import (
    PROTOCOL_VERSION,
    ImageBlob,
    ImagePart,
    Message,
    ScoreReply,
    ScoreRequest,
    TeacherInfo,
    TextPart,
)

__all__ = [
    "PROTOCOL_VERSION",
    "ErrorCode",
    "ErrorInfo",
    "ImageBlob",
    "ImagePart",
    "Message",
    "ScoreReply",
    "ScoreRequest",
    "SopdError",
    "TeacherInfo",
    "TextPart",
]
