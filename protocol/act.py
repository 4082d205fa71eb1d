"""The student server's request and reply (`POST /v1/act`, `sopd student serve`), shared by the
server and its callers (a robot, `benchmarks/student_fps.py`).

One camera frame in, one decision out: the student's five-part answer as text, its parts, and the
action parsed from it (one of task.answer.ACTIONS, or None with the parser's reasons). Validation
that needs no model lives here; the image's size and decoding are the server's checks (its limits),
each error naming the field (`image`, `text`) as protocol/errors.py does for the teacher.
"""

from __future__ import annotations

import uuid

from pydantic import Base64Bytes, BaseModel, ConfigDict, Field


class ActRequest(BaseModel):
    """One image (the file's bytes, base64 in JSON) and, optionally, the question to ask about it."""

    model_config = ConfigDict(extra="forbid")

    request_id: str = Field(default_factory=lambda: uuid.uuid4().hex, min_length=1, max_length=128)
    image: Base64Bytes = Field(description="the image file (PNG, JPEG, ...), base64")
    text: str | None = Field(default=None, min_length=1, max_length=4096,
                             description="the question; default: the task's (task.answer.QUESTION), as the student was trained")


class ActReply(BaseModel):
    """The student's answer to one request and how it was served."""

    request_id: str
    text: str  # the greedy answer as the student wrote it
    parts: dict[str, str]  # part name (perception, ..., explanation) -> its text; only the parts found
    action: str | None  # the parsed action (task.answer.ACTIONS), None when the answer names none
    problems: list[str]  # what the parser could not find (empty for a complete answer)
    answer_tokens: int  # tokens generated, EOS included
    batch_size: int = Field(ge=1)  # requests that shared this request's `generate` call
    queue_ms: float  # from the request's arrival on the device queue to its batch's start
    compute_ms: float  # its batch's generation
