"""Rollouts: render a record for the student, generate answers from the current student, lay the
answers out for the student's own forward pass, and build the teacher's request.

Contracts:

- Prompts are rendered with the student's **own** processor and chat template from the very
  messages the teacher gets (`teacher_messages`, converted by `models.chat.template_chat`, as the
  teacher does); the teacher expands images with its own processor, so only answer token ids are
  shared (docs/WIRE.md).
- All prompts of a micro-batch and their n samples come from ONE decode call (`generate`, with
  `models.decode.decode`: HF `generate`'s answers without its per-step overhead), left-padded,
  images included.
- An answer is the generated tokens up to and including the first EOS: the EOS stays as the last
  answer token, so the student is taught where to stop (and the teacher scores that decision). An
  answer that hits `max_new_tokens` has no EOS.
- Sampling is seeded per prompt from (seed, epoch, record index), and each of its n samples has
  its own generator (`RowSampler`), so the answers of a prompt depend only on the current weights
  and those numbers: not on the number of ranks, on which other prompts share the batch, or on
  whether the run was resumed. The global RNG streams are left untouched.
- Suppressed ids (`SamplingConfig.suppress_ids`) are never generated, whatever the weights say.
- Answer position i is predicted by the logits at sequence position prompt_len + i - 1.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import torch
from PIL import Image

from protocol.schema import ImagePart, Message, TextPart, sha256_hex
from models.chat import template_chat
from models.decode import decode
from models.sampling import RowSampler, cut_at_eos, left_padded, mix_seed, row_generators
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


def _decoded(record: Record, j: int, data: bytes) -> Image.Image:
    """Image j of the record, or a DataError naming the record and the file (PIL's own message
    names neither)."""
    try:
        return load_image(data)
    except (OSError, ValueError) as e:  # PIL's UnidentifiedImageError is an OSError
        where = record.images[j] if j < len(record.images) else f"image {j} of the request"
        raise DataError(f"{record.source}: {where} is not an image PIL can read ({type(e).__name__})") from e


def render_prompt(record: Record, processor, image_bytes: Sequence[bytes] | None = None) -> StudentPrompt:
    """Apply the student's chat template (with the generation prompt) and its image processor.
    image_bytes: the images of the record's image parts, when they are not files (the student's
    server gets them in a request); default: read from `record.images`."""
    vision = is_vision_processor(processor)
    # read once: the teacher gets these bytes too
    data = tuple(image_bytes) if image_bytes is not None else tuple(p.read_bytes() for p in record.images)
    if data and not vision:
        raise DataError(f"{record.source}: the record has images but the student is a text-only model")
    messages, _ = teacher_messages(record, data)
    text = processor.apply_chat_template(template_chat(messages, vision), add_generation_prompt=True, tokenize=False)
    if not vision:
        ids = processor(text, add_special_tokens=False, return_tensors="pt")["input_ids"][0]
        return StudentPrompt(record.index, ids, None, None, None)
    enc = processor(text=[text], images=[_decoded(record, j, d) for j, d in enumerate(data)] or None, return_tensors="pt")
    return StudentPrompt(
        index=record.index,
        input_ids=enc["input_ids"][0],
        mm_token_type_ids=enc["mm_token_type_ids"][0] if "mm_token_type_ids" in enc else None,
        pixel_values=enc.get("pixel_values"),
        image_grid_thw=enc.get("image_grid_thw"),
        image_bytes=data,
    )


class PromptPrefetch:
    """Prompts of a stream of batches (the trainer's, the evaluation's chunks), each batch's
    rendered on a thread of its own while the batch before it generates (and trains), as a
    DataLoader worker collates ahead. Rendering (chat template, image decoding and the image
    processor: ~9 ms a prompt for the tiny students, ~15% of a rollout of 32 tokens) then leaves
    the step's critical path wherever a core has slack. It reads no weights and no RNG, so a
    prefetched prompt is the one `render_prompt` gives in line; at most one batch is held ahead
    (pixel values of a large dataset would not fit in memory, so nothing is cached), and a batch
    that was not prefetched (the first, one after a rewind) renders in line."""

    def __init__(self, records: Sequence[Record], processor):
        self.records, self.processor = records, processor
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="sopd-render")
        self.pending: dict = {}  # record index -> Future[StudentPrompt]

    def take(self, indices: Sequence[int], then: Sequence[int] = ()) -> list[StudentPrompt]:
        """The prompts of `indices` (an error of one is raised here, as in line); then starts
        rendering `then`, the next batch's."""
        futures = [self.pending.pop(i, None) for i in indices]
        prompts = [f.result() if f is not None else render_prompt(self.records[i], self.processor)
                   for i, f in zip(indices, futures)]
        for f in self.pending.values():  # rendered for a batch that did not come (a rewind)
            f.cancel()
        self.pending = {i: self.pool.submit(render_prompt, self.records[i], self.processor) for i in dict.fromkeys(then)}
        return prompts

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def reference_answer(record: Record, tokenizer, eos_id: int) -> list[int]:
    """The reference answer's token ids followed by EOS (what sft and kd train on)."""
    return tokenizer(record.reference, add_special_tokens=False)["input_ids"] + [eos_id]


def rollout_seed(seed: int, epoch: int, index: int) -> int:
    """A well-mixed 63-bit seed for one prompt's sampling."""
    return mix_seed(seed, epoch, index)


def sample_generators(seeds: Sequence[int], n: int, device) -> list[torch.Generator]:
    """Sample j of the prompt with seed s draws from a generator seeded by (s, j): `generate`'s streams."""
    return [g for seed in seeds for g in row_generators(seed, n, device)]


def teacher_sample_seed(seed: int, j: int) -> int:
    """The seed of the teacher-side draws for sample j of a prompt (speculative KD's replacements)."""
    return mix_seed(seed, j, 1)


@dataclass(frozen=True)
class SamplingConfig:
    n: int = 1
    temperature: float = 1.0
    top_p: float = 1.0
    max_new_tokens: int = 256
    eos_ids: tuple[int, ...] = ()
    pad_id: int = 0
    # never sampled, whatever the weights say: ids outside the vocabulary both sides share, and the
    # ids no answer may hold (vision placeholders, `<|im_start|>`: models/special_tokens.py)
    suppress_ids: tuple[int, ...] = ()
    synced_gpus: bool = False  # FSDP: every rank runs forward until all ranks are done


@torch.no_grad()
def generate(model, prompts: Sequence[StudentPrompt], sampling: SamplingConfig, seeds: Sequence[int] | None, *,
             return_logits: bool = False, generators: list[torch.Generator] | None = None):
    """Answers for every prompt in ONE `decode` call (left-padded, images included; models/decode.py).

    Returns per prompt a list of answers (token ids, each cut after its first EOS): `sampling.n`
    samples when `seeds` (one per prompt, e.g. `rollout_seed`) is given, else one greedy answer
    (evaluation). Sample j of a prompt is drawn from a generator seeded by (its seed, j), so the
    answers of a prompt depend only on the weights and its seed, not on the batch (see RowSampler).
    `model` is the unwrapped HF model; it samples in eval mode (no dropout) and the global RNG
    streams are left untouched. return_logits: also the raw logits [len, V] that
    predicted each answer token, in the same nesting (for checks and diagnostics).
    generators: instead of seeds, one generator per prompt (one sample each), whose streams go on
    where the last call left them (speculative KD drafts an answer in rounds: `sample_generators`).
    """
    if seeds is not None and len(seeds) != len(prompts):
        raise ValueError(f"generate: {len(seeds)} seeds for {len(prompts)} prompts")
    device = next(model.parameters()).device
    n = sampling.n if seeds is not None else 1
    if generators is not None:
        if seeds is not None or len(generators) != len(prompts):
            raise ValueError(f"generate: {len(generators)} generators for {len(prompts)} prompts (and no seeds)")
    elif seeds is not None:
        generators = sample_generators(seeds, n, device)
    # Eval mode (no dropout) only where it changes something: switching a HF model's mode walks
    # every module and cost ~10 ms each way on the tiny students, a few % of a step.
    switch = model.training and has_dropout(model)
    if switch:
        model.eval()
    # Each prompt n times as its own row (every row has its own generator); the
    # vision tower then runs once per row, as in the student's own forward (build_answer_batch).
    inputs = left_padded([p for p in prompts for _ in range(n)], sampling.pad_id, device)
    try:
        new, step_logits = decode(model, inputs, RowSampler(sampling.suppress_ids, sampling.temperature, sampling.top_p, generators),
                                  max_new_tokens=sampling.max_new_tokens, eos_ids=sampling.eos_ids, pad_id=sampling.pad_id,
                                  output_logits=return_logits, synced_gpus=sampling.synced_gpus)
    finally:
        if switch:
            model.train()
    rows = [cut_at_eos(row, sampling.eos_ids) for row in new.tolist()]
    answers = [rows[b * n : (b + 1) * n] for b in range(len(prompts))]
    if not return_logits:
        return answers
    logits = torch.stack(step_logits, dim=1)  # [B * n, new tokens, V]
    return answers, [[logits[b * n + j, : len(a)] for j, a in enumerate(answers[b])] for b in range(len(prompts))]


def has_dropout(model) -> bool:
    """Whether train mode would drop anything: a Dropout with p > 0 (LoRA's included) or attention dropout."""
    return any((isinstance(m, torch.nn.Dropout) and m.p > 0) or (getattr(m, "attention_dropout", 0) or 0) > 0
               for m in model.modules())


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
                digest = sha256_hex(data)
                blobs[digest] = data
                parts.append(ImagePart(sha256=digest))
            else:
                parts.append(TextPart(text=p["text"]))
        messages.append(Message(role=m["role"], content=parts))
    return messages, blobs


@dataclass
class MicroBatch:
    """What one micro-batch hands from rollout to loss: prompts, answers, the teacher's futures."""

    prompts: list[StudentPrompt]
    answers: list[list[list[int]]]
    sampled: list[bool] = field(default_factory=list)  # per prompt: the student's own samples (else its reference)
    futures: list = field(default_factory=list)
    # the SFT anchor: labelled records' prompts and reference answers (extra rows of the forward)
    ref_prompts: list[StudentPrompt] = field(default_factory=list)
    refs: list[list[list[int]]] = field(default_factory=list)
    # per prompt: the rollout engine's log-prob of each sampled token, per answer (vllm); None for
    # a reference answer and under the hf engine, which samples from the trainer's own forward
    engine_logprobs: list[list[list[float]] | None] = field(default_factory=list)
