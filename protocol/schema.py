"""Request, reply and info models shared by the teacher server and every client.

All validation that needs no model lives here (bounds, shapes, hashes); checks that need the
model (vocabulary size, sequence length, server limits) are the engine's. The binary frame
(`protocol.codec`) and JSON carry these same models.
"""

from __future__ import annotations

import hashlib
import math
import uuid
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from protocol.errors import FieldError
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    WithJsonSchema,
    field_validator,
    model_validator,
)

PROTOCOL_VERSION = 1
SHA256_PATTERN = r"^[0-9a-f]{64}$"


def sha256_hex(data: bytes) -> str:
    """An image's digest, defined once: the sha256 of its file bytes, as messages refer to it."""
    return hashlib.sha256(data).hexdigest()


# ---------------------------------------------------------------------------------------------
# Chat content
# ---------------------------------------------------------------------------------------------


class TextPart(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["text"] = "text"
    text: str


class ImagePart(BaseModel):
    """An image by content hash (sha256 of the file bytes); the bytes travel in `images`."""

    model_config = ConfigDict(extra="forbid")
    type: Literal["image"] = "image"
    sha256: str = Field(pattern=SHA256_PATTERN)


ContentPart = Annotated[TextPart | ImagePart, Field(discriminator="type")]


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid")
    role: Literal["system", "user", "assistant"]
    content: str | list[ContentPart]

    def image_hashes(self) -> list[str]:
        if isinstance(self.content, str):
            return []
        return [p.sha256 for p in self.content if isinstance(p, ImagePart)]


class ImageBlob(BaseModel):
    """Image file bytes (PNG, JPEG, ...); base64 in JSON, raw uint8 in the binary frame."""

    model_config = ConfigDict(extra="forbid", ser_json_bytes="base64", val_json_bytes="base64")
    sha256: str = Field(pattern=SHA256_PATTERN)
    data: bytes = Field(min_length=1)

    @model_validator(mode="after")
    def _hash_matches(self) -> "ImageBlob":
        if sha256_hex(self.data) != self.sha256:
            raise ValueError("sha256 does not match the sha256 of data (corrupted in transit?)")
        return self

    @classmethod
    def from_bytes(cls, data: bytes) -> "ImageBlob":
        return cls(sha256=sha256_hex(data), data=data)


class PromptRequest(BaseModel):
    """What score and generate requests share: the version, an id, a prompt and images, one set
    of rules: the prompt ends before the assistant's turn, and every image sent is referenced
    by a message, once."""

    model_config = ConfigDict(extra="forbid", ser_json_bytes="base64", val_json_bytes="base64")
    after_prompt: ClassVar[str]  # what follows the generation prompt, for the error message

    version: int = PROTOCOL_VERSION
    request_id: str = Field(default_factory=lambda: uuid.uuid4().hex, min_length=1, max_length=128)
    messages: list[Message] = Field(min_length=1)
    images: list[ImageBlob] = Field(default_factory=list, description="bytes of images the teacher may not hold yet")

    @field_validator("version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != PROTOCOL_VERSION:
            raise ValueError(f"unsupported protocol version {v}; this side speaks {PROTOCOL_VERSION}")
        return v

    @model_validator(mode="after")
    def _prompt_consistent(self) -> "PromptRequest":
        if self.messages[-1].role == "assistant":
            raise FieldError(f"messages[{len(self.messages) - 1}]", f"the last message is an assistant turn; {self.after_prompt}, so drop it")
        sent = [b.sha256 for b in self.images]
        if len(set(sent)) != len(sent):
            raise FieldError("images", "the same sha256 is sent twice")
        referenced = {h for m in self.messages for h in m.image_hashes()}
        for i, h in enumerate(sent):
            if h not in referenced:
                raise FieldError(f"images[{i}]", f"sha256 {h[:12]}... is not referenced by any message")
        return self

    def image_hashes(self) -> list[str]:
        """Hashes in the order the images appear in the chat (duplicates kept)."""
        return [h for m in self.messages for h in m.image_hashes()]


# ---------------------------------------------------------------------------------------------
# Score
# ---------------------------------------------------------------------------------------------


class ScoreGroup(BaseModel):
    """Score requests sent together (a trainer's micro-batch, one request per prompt), which the
    teacher's batcher keeps in one forward: it waits up to its `limits.max_group_wait_ms` for the
    `size` members of `id` (docs/WIRE.md, "Groups")."""

    model_config = ConfigDict(extra="forbid")
    id: str = Field(min_length=1, max_length=128)
    size: int = Field(ge=1, le=4096, description="requests in the group, this one included")


class ScoreRequest(PromptRequest):
    """One context and one or more answers (n samples of the same prompt) to score.

    `answers` are token ids in the student's tokenizer, which must be compatible with the
    teacher's (checked by fingerprint at attach time). The teacher renders `messages` with its
    own processor and chat template (`add_generation_prompt=True`) and appends each answer.
    """

    after_prompt: ClassVar[str] = "answers are appended after the generation prompt"

    answers: list[Annotated[list[int], Field(min_length=1)]] = Field(min_length=1)
    temperature: float = Field(default=1.0, description="tempering of the teacher logits, > 0")
    top_k: int = Field(default=20, ge=0, description="top-k entries per position; 0 = none (entropy, tail, sampled only)")
    return_full_logprobs: bool = Field(default=False, description="also the full tempered log-probs [N, V]")
    logprobs_dtype: Literal["float16", "float32"] = Field(default="float16", description="dtype of top-k/full log-probs")
    group: ScoreGroup | None = Field(default=None, description="batch with the rest of this group; sent only to a teacher "
                                     "whose limits have max_group_wait_ms (an older one refuses the field), left out when None")

    @field_validator("temperature")
    @classmethod
    def _finite_positive(cls, v: float) -> float:
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"must be a finite number > 0, got {v}")
        return v

    @field_validator("answers")
    @classmethod
    def _non_negative_ids(cls, answers: list[list[int]]) -> list[list[int]]:
        for i, ans in enumerate(answers):
            if min(ans) < 0:
                j = next(j for j, t in enumerate(ans) if t < 0)
                raise FieldError(f"answers[{i}][{j}]", f"token id {ans[j]} is negative")
        return answers

    @property
    def n_answer_tokens(self) -> int:
        return sum(len(a) for a in self.answers)


def _array(dtype: str | None, ndim: int):
    """A numpy array field: lists (JSON) or arrays in, lists out in JSON, arrays in Python."""

    def coerce(v: Any) -> np.ndarray:
        arr = np.asarray(v) if dtype is None or isinstance(v, np.ndarray) else np.asarray(v, dtype=dtype)
        if arr.dtype == np.float64:  # JSON numbers; the wire never carries float64
            arr = arr.astype(np.float32)
        if isinstance(v, np.ndarray) and dtype is not None and arr.dtype.kind != np.dtype(dtype).kind:
            arr = arr.astype(dtype)
        if arr.size == 0 and arr.ndim != ndim:
            arr = arr.reshape((0,) * ndim) if ndim == 1 else arr.reshape((0, 0))
        if arr.ndim != ndim:
            raise ValueError(f"expected a {ndim}-d array, got shape {arr.shape}")
        return arr

    return Annotated[
        np.ndarray,
        BeforeValidator(coerce),
        PlainSerializer(lambda a: a.tolist(), when_used="json"),
        WithJsonSchema({"type": "array", "items": {"type": "array" if ndim == 2 else "number"}}),
    ]


@dataclass(frozen=True)
class AnswerScores:
    """The reply rows of one answer: L positions, each predicting one answer token."""

    topk_ids: np.ndarray  # [L, k] int32
    topk_logprobs: np.ndarray  # [L, k]
    tail_logprob: np.ndarray  # [L] log(1 - sum exp(topk_logprobs)); -inf when the top-k hold all mass
    entropy: np.ndarray  # [L] exact entropy of the full tempered distribution, nats
    sampled_logprob: np.ndarray  # [L] tempered log-prob of the answer token itself
    full_logprobs: np.ndarray | None  # [L, V] or None


class ScoreReply(BaseModel):
    """Per answer position, concatenated over answers (N = sum(lengths)).

    All log-probs are of the tempered teacher distribution log_softmax(z / temperature) at the
    position that predicts the answer token.
    """

    model_config = ConfigDict(arbitrary_types_allowed=True, protected_namespaces=())

    version: int = PROTOCOL_VERSION
    request_id: str
    model: str
    temperature: float
    top_k: int
    lengths: list[int]
    topk_ids: _array("int32", 2)
    topk_logprobs: _array(None, 2)
    tail_logprob: _array("float32", 1)
    entropy: _array("float32", 1)
    sampled_logprob: _array("float32", 1)
    full_logprobs: _array(None, 2) | None = None
    queue_ms: float = 0.0
    compute_ms: float = 0.0

    @model_validator(mode="after")
    def _shapes(self) -> "ScoreReply":
        n = sum(self.lengths)
        if self.topk_logprobs.dtype.kind != "f":
            self.topk_logprobs = self.topk_logprobs.astype(np.float32)
        checks = {
            "topk_ids": (self.topk_ids.shape, (n, self.top_k)),
            "topk_logprobs": (self.topk_logprobs.shape, (n, self.top_k)),
            "tail_logprob": (self.tail_logprob.shape, (n,)),
            "entropy": (self.entropy.shape, (n,)),
            "sampled_logprob": (self.sampled_logprob.shape, (n,)),
        }
        for name, (got, want) in checks.items():
            if tuple(got) != want:
                raise ValueError(f"{name}: shape {tuple(got)} does not match lengths/top_k {want}")
        if self.full_logprobs is not None and self.full_logprobs.shape[0] != n:
            raise ValueError(f"full_logprobs: {self.full_logprobs.shape[0]} rows for {n} positions")
        return self

    @property
    def n_answers(self) -> int:
        return len(self.lengths)

    def answer(self, i: int) -> AnswerScores:
        start = sum(self.lengths[:i])
        s = slice(start, start + self.lengths[i])
        return AnswerScores(
            topk_ids=self.topk_ids[s],
            topk_logprobs=self.topk_logprobs[s],
            tail_logprob=self.tail_logprob[s],
            entropy=self.entropy[s],
            sampled_logprob=self.sampled_logprob[s],
            full_logprobs=None if self.full_logprobs is None else self.full_logprobs[s],
        )


# ---------------------------------------------------------------------------------------------
# Generate
# ---------------------------------------------------------------------------------------------


class GenerateRequest(PromptRequest):
    """A prompt for the teacher to answer in its own words (labels for sequence-level KD).

    The teacher renders `messages` as for scoring (its own processor and chat template) and
    decodes: greedily at temperature 0 (the default), else n samples of softmax(z / temperature),
    sample j drawn from a generator seeded by (seed, j). Vision placeholders and `<|im_start|>`
    are never generated (models/special_tokens.py).
    """

    after_prompt: ClassVar[str] = "the teacher answers after the generation prompt"

    max_new_tokens: int | None = Field(default=None, ge=1, description="longest answer; default the server's limit (info limits.max_new_tokens)")
    temperature: float = Field(default=0.0, description="0 = greedy; > 0: sample softmax(z / temperature)")
    seed: int = Field(default=0, ge=0, description="the samples' seed (temperature > 0)")
    n: int = Field(default=1, ge=1, description="answers to return; at most the server's max_answers")

    @field_validator("temperature")
    @classmethod
    def _finite_non_negative(cls, v: float) -> float:
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"must be a finite number >= 0 (0 = greedy), got {v}")
        return v



class GeneratedAnswer(BaseModel):
    token_ids: list[int] = Field(description="teacher token ids, the EOS kept as the last one when finish_reason is stop")
    text: str = Field(description="the decoded answer, without its EOS")
    finish_reason: Literal["stop", "length"] = Field(description="stop: ended with EOS; length: hit max_new_tokens")
    mean_logprob: float = Field(description="mean log-prob of token_ids under the untempered teacher (temperature 1): its confidence")


class GenerateReply(BaseModel):
    version: int = PROTOCOL_VERSION
    request_id: str
    model: str
    answers: list[GeneratedAnswer]
    queue_ms: float = 0.0
    compute_ms: float = 0.0


# ---------------------------------------------------------------------------------------------
# Info, tokenize
# ---------------------------------------------------------------------------------------------


class TokenizerFingerprint(BaseModel):
    sha256: str = Field(description="hash of the token->id map and the special tokens")
    n_tokens: int
    special_tokens: dict[str, int]


class Limits(BaseModel):
    max_top_k: int
    max_answers: int
    max_images: int
    max_image_pixels: int
    max_body_bytes: int | None = Field(default=None, description="the transport's body limit; None in-process, where there is no transport")
    max_seq_len: int
    max_batch_tokens: int
    max_new_tokens: int | None = Field(default=None, description="longest /v1/generate answer; None: a teacher from before /v1/generate")
    max_queue: int | None = Field(default=None, description="requests queued or on the device before 503 overloaded; None: a teacher from before the bound")
    max_queue_tokens: int | None = Field(default=None, description="tokens queued or on the device before 503 overloaded; None: no token bound")
    max_group_wait_ms: float | None = Field(default=None, description="longest a batch waits for the rest of a request's group; None: a teacher from before groups, which refuses `group`")


class TeacherInfo(BaseModel):
    model_config = ConfigDict(protected_namespaces=())

    version: int = PROTOCOL_VERSION
    model: str
    revision: str | None = None
    model_type: str
    dtype: str
    device: str
    vocab_size: int = Field(description="size of the output distribution; valid ids are 0..vocab_size-1")
    is_vision: bool
    image_patch_size: int | None = None
    tokenizer: TokenizerFingerprint
    limits: Limits


class TokenizeRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    text: str
    add_special_tokens: bool = False


class TokenizeReply(BaseModel):
    ids: list[int]
    tokens: list[str] = Field(description="the decoded text of each id")


class DetokenizeRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    ids: list[int]


class DetokenizeReply(BaseModel):
    text: str
    tokens: list[str]


class VocabReply(BaseModel):
    """The teacher's token->id map, for a client-side compatibility report."""

    vocab: dict[str, int]
    special_tokens: dict[str, int]
