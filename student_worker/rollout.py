"""Rollouts: render a record for the student, sample n answers from the current student, lay the
answers out for the student's own forward pass, and build the teacher's request.

Contracts:

- Prompts are rendered with the student's **own** processor and chat template (the teacher renders
  the same chat with its own; only answer token ids are shared, see docs/WIRE.md).
- An answer is the sampled tokens up to and including the first EOS: the EOS stays as the last
  answer token, so the student is taught where to stop (and the teacher scores that decision). An
  answer that hits `max_new_tokens` has no EOS.
- Sampling is seeded per prompt from (seed, epoch, record index) in a forked RNG, so the answers
  of a prompt depend only on the current weights and those three numbers: not on the number of
  ranks, on which other prompts share the batch, or on whether the run was resumed. The global
  RNG streams are left untouched. (This is why prompts are generated one at a time, each with its
  n answers in one batch: batching prompts together would couple their random streams and needs
  left padding.)
- Answer position i is predicted by the logits at sequence position prompt_len + i - 1.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from protocol.schema import ImagePart, Message, TextPart
from student_worker.data import DataError, Record


@dataclass
class StudentPrompt:
    """A record rendered for the student: prompt token ids and its image inputs."""

    index: int  # the record's dataset index
    input_ids: torch.Tensor  # [P] int64, image placeholders already expanded
    mm_token_type_ids: torch.Tensor | None  # [P] 1 at image tokens (Qwen-VL mrope needs it)
    pixel_values: torch.Tensor | None  # [patches, D] the student's image processor output
    image_grid_thw: torch.Tensor | None  # [n_images, 3]
    image_bytes: tuple[bytes, ...] = ()  # the files as read for this rendering, reused for the teacher

    @property
    def length(self) -> int:
        return int(self.input_ids.shape[0])


def is_vision_processor(processor) -> bool:
    return getattr(processor, "image_processor", None) is not None


def tokenizer_of(processor):
    return getattr(processor, "tokenizer", processor)


def load_image(data: bytes) -> Image.Image:
    with Image.open(io.BytesIO(data)) as img:
        return img.convert("RGB")


def render_prompt(record: Record, processor) -> StudentPrompt:
    """Apply the student's chat template (with the generation prompt) and its image processor."""
    if is_vision_processor(processor):
        text = processor.apply_chat_template(record.prompt, add_generation_prompt=True, tokenize=False)
        data = tuple(p.read_bytes() for p in record.images)  # read once: the teacher gets these bytes too
        enc = processor(text=[text], images=[load_image(d) for d in data] or None, return_tensors="pt")
        return StudentPrompt(
            index=record.index,
            input_ids=enc["input_ids"][0],
            mm_token_type_ids=enc["mm_token_type_ids"][0] if "mm_token_type_ids" in enc else None,
            pixel_values=enc.get("pixel_values"),
            image_grid_thw=enc.get("image_grid_thw"),
            image_bytes=data,
        )
    if record.images:
        raise DataError(f"{record.source}: the record has images but the student is a text-only model")
    chat = [{"role": m["role"], "content": "".join(p["text"] for p in m["content"])} for m in record.prompt]
    text = processor.apply_chat_template(chat, add_generation_prompt=True, tokenize=False)
    ids = processor(text, add_special_tokens=False, return_tensors="pt")["input_ids"][0]
    return StudentPrompt(record.index, ids, None, None, None)


def reference_answer(record: Record, tokenizer, eos_id: int) -> list[int]:
    """The reference answer's token ids followed by EOS (what sft and kd train on)."""
    return tokenizer(record.reference, add_special_tokens=False)["input_ids"] + [eos_id]


def rollout_seed(seed: int, epoch: int, index: int) -> int:
    """A well-mixed 63-bit seed for one prompt's sampling."""
    return int(np.random.SeedSequence([seed, epoch, index]).generate_state(2, np.uint64)[0] >> np.uint64(1))


@dataclass(frozen=True)
class SamplingConfig:
    n: int = 1
    temperature: float = 1.0
    top_p: float = 1.0
    max_new_tokens: int = 256
    eos_ids: tuple[int, ...] = ()
    pad_id: int = 0
    suppress_ids: tuple[int, ...] = ()  # never sampled (ids outside the vocabulary both sides share)
    synced_gpus: bool = False  # FSDP: every rank runs forward until all ranks are done


@torch.no_grad()
def sample_answers(model, prompt: StudentPrompt, sampling: SamplingConfig, seed: int) -> list[list[int]]:
    """n answers for one prompt from `model` (an unwrapped HF model), each cut after its first EOS."""
    device = next(model.parameters()).device
    inputs = {"input_ids": prompt.input_ids[None].to(device)}
    inputs["attention_mask"] = torch.ones_like(inputs["input_ids"])
    if prompt.pixel_values is not None:
        inputs["pixel_values"] = prompt.pixel_values.to(device)
        inputs["image_grid_thw"] = prompt.image_grid_thw.to(device)
    if prompt.mm_token_type_ids is not None:
        inputs["mm_token_type_ids"] = prompt.mm_token_type_ids[None].to(device)
    was_training = model.training
    model.eval()  # no dropout while sampling
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        out = model.generate(
            **inputs,
            do_sample=True,
            temperature=sampling.temperature,
            top_p=sampling.top_p,
            top_k=0,  # HF's default top_k=50 would silently truncate the student's distribution
            max_new_tokens=sampling.max_new_tokens,
            num_return_sequences=sampling.n,
            eos_token_id=list(sampling.eos_ids),
            pad_token_id=sampling.pad_id,
            suppress_tokens=list(sampling.suppress_ids) or None,
            synced_gpus=sampling.synced_gpus,
        )
    model.train(was_training)
    return [cut_at_eos(row, sampling.eos_ids) for row in out[:, prompt.length :].tolist()]


def cut_at_eos(tokens: list[int], eos_ids) -> list[int]:
    """Tokens up to and including the first EOS (the padding after it dropped)."""
    eos = set(eos_ids)
    for i, t in enumerate(tokens):
        if t in eos:
            return tokens[: i + 1]
    return tokens


# ---------------------------------------------------------------------------------------------
# The student's forward on its own prompt + answers
# ---------------------------------------------------------------------------------------------


@dataclass
class AnswerBatch:
    """B prompts x their answers as right-padded rows, and where the answer logits are.

    `logits_to_keep` [K] are the sequence positions whose logits are computed (the span covering
    every row's answer); the answer positions are then (`row`, `col`) [N] into the [R, K, V]
    logits, concatenated answer by answer in the order the answers were given.
    """

    inputs: dict[str, torch.Tensor]
    logits_to_keep: torch.Tensor  # [K]
    row: torch.Tensor  # [N]
    col: torch.Tensor  # [N]
    targets: torch.Tensor  # [N] the answer tokens
    lengths: list[int]  # tokens per answer (R entries)

    @property
    def n_tokens(self) -> int:
        return int(self.targets.shape[0])


def build_answer_batch(prompts: list[StudentPrompt], answers: list[list[list[int]]], pad_id: int, device) -> AnswerBatch:
    """prompts[b] with its answers[b] (a list of token lists) -> one right-padded batch.

    Right padding keeps every real position's attention and position ids unchanged (causal mask).
    Each answer row carries its prompt's images again, so the vision tower runs once per row.
    """
    rows, mm_rows, pixels, grids, prompt_lens, flat = [], [], [], [], [], []
    for prompt, prompt_answers in zip(prompts, answers):
        for ans in prompt_answers:
            ids = torch.cat([prompt.input_ids, torch.tensor(ans, dtype=torch.long)])
            rows.append(ids)
            if prompt.mm_token_type_ids is not None:
                mm_rows.append(torch.cat([prompt.mm_token_type_ids, torch.zeros(len(ans), dtype=prompt.mm_token_type_ids.dtype)]))
            if prompt.pixel_values is not None:
                pixels.append(prompt.pixel_values)
                grids.append(prompt.image_grid_thw)
            prompt_lens.append(prompt.length)
            flat.append(ans)
    width = max(len(r) for r in rows)
    input_ids = torch.full((len(rows), width), pad_id, dtype=torch.long)
    attention_mask = torch.zeros((len(rows), width), dtype=torch.long)
    for b, r in enumerate(rows):
        input_ids[b, : len(r)] = r
        attention_mask[b, : len(r)] = 1
    inputs = {"input_ids": input_ids, "attention_mask": attention_mask}
    if mm_rows:
        mm = torch.zeros((len(rows), width), dtype=mm_rows[0].dtype)
        for b, r in enumerate(mm_rows):
            mm[b, : len(r)] = r
        inputs["mm_token_type_ids"] = mm
    if pixels:
        inputs["pixel_values"] = torch.cat(pixels)
        inputs["image_grid_thw"] = torch.cat(grids)
    starts = [p - 1 for p in prompt_lens]  # logits at p - 1 predict answer token 0
    lo, hi = min(starts), max(s + len(a) for s, a in zip(starts, flat))
    row = torch.cat([torch.full((len(a),), b, dtype=torch.long) for b, a in enumerate(flat)])
    col = torch.cat([torch.arange(len(a)) + s - lo for s, a in zip(starts, flat)])
    targets = torch.tensor([t for a in flat for t in a], dtype=torch.long)
    return AnswerBatch(
        inputs={k: v.to(device) for k, v in inputs.items()},
        logits_to_keep=torch.arange(lo, hi, device=device),
        row=row.to(device),
        col=col.to(device),
        targets=targets.to(device),
        lengths=[len(a) for a in flat],
    )


def answer_logits(model, batch: AnswerBatch) -> torch.Tensor:
    """[N, V] student logits predicting each answer token (raw: the divergence tempers them).

    `model` may be the HF model or its DDP/FSDP wrapper (the wrapper's forward must run for
    gradient sync). Only the answer span's logits are computed (`logits_to_keep`).
    """
    out = model(**batch.inputs, logits_to_keep=batch.logits_to_keep, use_cache=False)
    return out.logits[batch.row, batch.col]


# ---------------------------------------------------------------------------------------------
# The teacher's side of a record
# ---------------------------------------------------------------------------------------------


def teacher_messages(record: Record, image_bytes: Sequence[bytes] = ()) -> tuple[list[Message], dict[str, bytes]]:
    """The prompt as protocol messages, images by sha256, plus the bytes of those images.

    image_bytes: the record's image files already read (`StudentPrompt.image_bytes`); else read here.
    """
    blobs: dict[str, bytes] = {}
    images = iter(image_bytes or [p.read_bytes() for p in record.images])
    messages = []
    for m in record.prompt:
        parts = []
        for p in m["content"]:
            if p["type"] == "image":
                data = next(images)
                digest = hashlib.sha256(data).hexdigest()
                blobs[digest] = data
                parts.append(ImagePart(sha256=digest))
            else:
                parts.append(TextPart(text=p["text"]))
        messages.append(Message(role=m["role"], content=parts))
    return messages, blobs
