"""The scoring engine: a frozen teacher turned into a pure function from ScoreRequest to ScoreReply.

Knows nothing of HTTP or zenoh. Two steps, so a batcher can sit between them:

1. `prepare(request)` (any thread, CPU; `prepare_generation` for a generate request): check the
   request against the model, render the chat with the teacher's own processor and chat
   template, resolve images by hash (raising IMAGE_NOT_FOUND for a hash it no longer holds), and
   count the tokens the request will cost.
2. `score(batch)` (one thread, the device): a forward over every answer of every request (either
   one row per prompt+answer, or, when it saves enough tokens, each prompt once with its KV cache
   repeated for its n answers), hidden states kept only at answer positions, the output head
   applied in chunks of positions, and each chunk reduced to top-k, tail mass, exact entropy and
   the sampled token's log-prob, so memory stays bounded with a 151,936-token vocabulary.
   `generate(batch)` (the same thread) answers prompts (`models.decode.decode`), all that decode alike
   in one left-padded call; `run(batch)`, the batcher's call, takes both kinds, so generation and
   scoring share the device one at a time.

Position i of an answer is the distribution that predicts answer token i, i.e. the logits at
sequence position prompt_len + i - 1. Everything returned is of log_softmax(z / temperature).
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from transformers import DynamicCache

from protocol.errors import ErrorCode, SopdError
from protocol.fingerprint import fingerprint, tokenizer_vocab
from protocol.schema import (
    GeneratedAnswer,
    GenerateReply,
    GenerateRequest,
    Limits,
    Message,
    ScoreReply,
    ScoreRequest,
    TeacherInfo,
    TokenizerFingerprint,
)
from models import distributions
from models.chat import template_chat
from models.distributions import tempered_logprobs
from models.loading import load_model, load_processor, resolve_device
from models.decode import cache_kwarg, decode
from models.sampling import RowSampler, cut_at_eos, eos_ids, left_padded, row_generators
from models.special_tokens import forbidden_answer_ids
from teacher_server.images import ImageCache, ProcessedImage, decode_image

log = logging.getLogger(__name__)


@dataclass
class EngineConfig:
    """Everything that shapes the engine; the CLI flags of `sopd teacher serve` map onto it."""

    model: str
    served_model_name: str | None = None  # the name in /v1/info and the pool's identity; default: the folder's name or the hub id
    dtype: str = "auto"  # auto = bfloat16 on CUDA, float32 on CPU
    device: str = "auto"  # auto = cuda if available
    revision: str | None = None
    max_seq_len: int | None = None  # default: the model's max_position_embeddings, capped at 32768
    max_top_k: int = 256
    max_answers: int = 64
    max_images: int = 16
    max_image_pixels: int = 16_777_216  # decoded pixels per image, checked before decoding
    max_batch_tokens: int = 16_384  # the batcher's token budget; also a single request's ceiling
    chunk_positions: int = 256  # positions per head+reduction chunk: [chunk, V] fp32 at a time
    image_cache_bytes: int = 2 << 30
    feature_cache_entries: int = 256  # vision-tower outputs kept on device, by sha256
    share_prompt: str = "auto"  # auto | always | never: one prompt pass + KV cache for n answers
    max_new_tokens: int = 512  # longest /v1/generate answer
    # batch-invariant replies: each request computed alone, in a shape that depends on it only, so
    # which requests shared its batch changes no bit of its reply (reproducible runs; costs the batching)
    deterministic: bool = False


@dataclass
class Prepared:
    """A validated, rendered request waiting for the device."""

    request: ScoreRequest
    prompt_ids: list[int]
    images: list[ProcessedImage]  # in prompt order, duplicates kept
    received_at: float = field(default_factory=time.perf_counter)

    @property
    def n_tokens(self) -> int:
        return sum(len(self.prompt_ids) + len(a) for a in self.request.answers)


@dataclass
class PreparedGeneration:
    """A validated, rendered generate request waiting for the device, with its model inputs
    (`models.sampling.PromptInputs`, what `left_padded` batches)."""

    request: GenerateRequest
    prompt_ids: list[int]
    images: list[ProcessedImage]
    max_new_tokens: int
    input_ids: torch.Tensor  # [P] the prompt_ids
    mm_token_type_ids: torch.Tensor | None  # [P] 1 at image tokens; a vision teacher's, with or without images
    pixel_values: torch.Tensor | None  # the images' patches, in prompt order
    image_grid_thw: torch.Tensor | None  # [n_images, 3]
    received_at: float = field(default_factory=time.perf_counter)

    @property
    def n_tokens(self) -> int:
        """Its cost in the batcher's token budget: the rows it decodes, each at its longest."""
        return self.request.n * (len(self.prompt_ids) + self.max_new_tokens)


def _resolve_dtype(dtype: str, device: torch.device) -> torch.dtype:
    if dtype == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    try:
        return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[dtype]
    except KeyError:
        raise ValueError(f"dtype must be auto, float32, bfloat16 or float16, got {dtype!r}") from None


def reduce_logits(
    logits: torch.Tensor, targets: torch.Tensor, temperature: float, top_k: int, want_full: bool
) -> dict[str, torch.Tensor]:
    """logits [n, V] (any dtype), targets [n] -> the per-position reply fields, fp32.

    The tail is the exact log-mass outside the top-k (logsumexp over the rest), not log1p(-sum),
    which loses all precision when the top-k hold nearly everything.
    """
    logp = tempered_logprobs(logits, temperature)
    entropy = distributions.entropy(logp)
    sampled = logp.gather(-1, targets[:, None]).squeeze(-1)
    out = {"entropy": entropy, "sampled_logprob": sampled}
    if top_k > 0:
        vals, ids = logp.topk(top_k, dim=-1)
        rest = logp.scatter(-1, ids, float("-inf"))
        out.update(topk_ids=ids, topk_logprobs=vals, tail_logprob=torch.logsumexp(rest, dim=-1))
    else:
        out["tail_logprob"] = torch.zeros_like(entropy)  # all mass is in the tail: log 1
    if want_full:
        out["full_logprobs"] = logp
    return out


class TeacherEngine:
    def __init__(self, config: EngineConfig):
        self.config = config
        self.device = torch.device(resolve_device(config.device))
        self.dtype = _resolve_dtype(config.dtype, self.device)
        if config.model.startswith(("/", ".", "~")) and not Path(config.model).expanduser().exists():
            raise FileNotFoundError(f"model folder {config.model} does not exist (build one with `sopd models tiny` or give a hub id)")
        t0 = time.perf_counter()
        self.model = load_model(config.model, dtype=str(self.dtype).removeprefix("torch."), device=str(self.device), revision=config.revision)
        self.processor = load_processor(config.model, revision=config.revision)
        self.tokenizer = getattr(self.processor, "tokenizer", self.processor)
        log.info("loaded %s (%s, %s) in %.1fs", config.model, self.dtype, self.device, time.perf_counter() - t0)
        for p in self.model.parameters():
            p.requires_grad_(False)  # frozen: scoring is a pure function

        mcfg = self.model.config
        text_cfg = getattr(mcfg, "text_config", mcfg)
        self.is_vision = hasattr(mcfg, "vision_config")
        self.vocab_size = self.model.get_output_embeddings().weight.shape[0]
        max_pos = getattr(text_cfg, "max_position_embeddings", 32768)
        self.max_seq_len = config.max_seq_len or min(max_pos, 32768)
        self.image_token_id = getattr(mcfg, "image_token_id", None)
        self.pad_id = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else 0
        self.eos_ids = eos_ids(self.model, self.tokenizer)  # where a generated answer ends, as the student's rollouts
        self.image_processor = getattr(self.processor, "image_processor", None)
        self.merge_size = getattr(self.image_processor, "merge_size", 1)
        self.image_token = getattr(self.processor, "image_token", None)
        self.images = ImageCache(config.image_cache_bytes)
        self._features: OrderedDict[str, tuple] = OrderedDict()  # sha256 -> per-image vision outputs
        self._feature_type = None
        vocab, special = tokenizer_vocab(self.tokenizer)
        self._vocab, self._special = vocab, special
        self.fingerprint: TokenizerFingerprint = fingerprint(vocab, special)
        self.forbidden_answer_ids = forbidden_answer_ids(self.tokenizer)  # {id: token}, refused in answers
        self._forbidden_ids = np.fromiter(self.forbidden_answer_ids, dtype=np.int64)
        # Clients admit a replica into a pool by (name, type, vocabulary, tokenizer): two checkpoints
        # of one teacher share the last three, so only the name keeps them apart.
        self.name = config.served_model_name or (Path(config.model).name if Path(config.model).exists() else config.model)
        self.on_generate: Callable[[int], None] | None = None  # rows of each decode call: the service's metrics

    # ---- info ------------------------------------------------------------------------------

    def info(self) -> TeacherInfo:
        """What the model allows; `limits.max_body_bytes` is left to the transport that owns it."""
        c = self.config
        return TeacherInfo(
            model=self.name,
            revision=c.revision,
            model_type=self.model.config.model_type,
            dtype=str(self.dtype).removeprefix("torch."),
            device=str(self.device),
            vocab_size=self.vocab_size,
            is_vision=self.is_vision,
            image_patch_size=getattr(self.image_processor, "patch_size", None),
            tokenizer=self.fingerprint,
            limits=Limits(
                max_top_k=c.max_top_k,
                max_answers=c.max_answers,
                max_images=c.max_images,
                max_image_pixels=c.max_image_pixels,
                max_seq_len=self.max_seq_len,
                max_batch_tokens=c.max_batch_tokens,
                max_new_tokens=c.max_new_tokens,
            ),
        )

    def vocab(self) -> tuple[dict[str, int], dict[str, int]]:
        return self._vocab, self._special

    def tokenize(self, text: str, add_special_tokens: bool = False) -> tuple[list[int], list[str]]:
        ids = self.tokenizer(text, add_special_tokens=add_special_tokens)["input_ids"]
        return ids, self.token_texts(ids)

    def detokenize(self, ids: list[int]) -> tuple[str, list[str]]:
        bad = [i for i in ids if not 0 <= i < self.vocab_size]
        if bad:
            raise SopdError(ErrorCode.INVALID_REQUEST, f"ids: {bad[0]} is outside the vocabulary (size {self.vocab_size})", "ids")
        return self.tokenizer.decode(ids), self.token_texts(ids)

    def token_texts(self, ids: list[int]) -> list[str]:
        return [self.tokenizer.decode([i]) for i in ids]

    # ---- 1. prepare -------------------------------------------------------------------------

    def prepare(self, req: ScoreRequest) -> Prepared:
        c = self.config
        if req.top_k > min(c.max_top_k, self.vocab_size):
            raise SopdError(ErrorCode.INVALID_REQUEST, f"top_k: {req.top_k} is above this server's limit of {min(c.max_top_k, self.vocab_size)}", "top_k")
        if req.return_full_logprobs and req.n_answer_tokens * self.vocab_size > 64 * 2**20:
            raise SopdError(ErrorCode.INVALID_REQUEST, f"return_full_logprobs: {req.n_answer_tokens} positions x {self.vocab_size} vocabulary is over 64M values; use top_k", "return_full_logprobs")
        if len(req.answers) > c.max_answers:
            raise SopdError(ErrorCode.INVALID_REQUEST, f"answers: {len(req.answers)} answers, over this server's limit of {c.max_answers}", "answers")
        self._check_answer_ids(req.answers)
        images = self._resolve_images(req)
        prompt_ids = self._render(req.messages, images)
        for i, ans in enumerate(req.answers):
            if len(prompt_ids) + len(ans) > self.max_seq_len:
                raise SopdError(ErrorCode.TOO_LONG, f"answers[{i}]: prompt ({len(prompt_ids)} tokens) + answer ({len(ans)}) is over the maximum sequence length {self.max_seq_len}", f"answers[{i}]")
        prepared = Prepared(req, prompt_ids, images)
        if prepared.n_tokens > c.max_batch_tokens:
            raise SopdError(ErrorCode.TOO_LONG, f"answers: the request needs {prepared.n_tokens} tokens (prompt x answers), over the batch budget {c.max_batch_tokens}; send fewer answers per request", "answers")
        return prepared

    def _check_answer_ids(self, answers: list[list[int]]) -> None:
        """Every id inside the vocabulary and none that no answer may hold (models/special_tokens.py):
        a vision placeholder next to an image would fail the whole device batch's forward."""
        for i, ans in enumerate(answers):
            ids = np.asarray(ans)
            j = int(np.argmax(ids >= self.vocab_size))
            if ans[j] >= self.vocab_size:
                raise SopdError(ErrorCode.INVALID_REQUEST, f"answers[{i}][{j}]: token id {ans[j]} is outside the teacher's vocabulary (size {self.vocab_size})", f"answers[{i}][{j}]")
            bad = np.isin(ids, self._forbidden_ids)
            if bad.any():
                j = int(np.argmax(bad))
                token = self.forbidden_answer_ids[ans[j]]
                raise SopdError(ErrorCode.INVALID_ANSWER_TOKEN, f"answers[{i}][{j}]: token id {ans[j]} is {token}, which no answer may hold (vision placeholders and turn markers are prompt structure); never sample it", f"answers[{i}][{j}]")

    def prepare_generation(self, req: GenerateRequest) -> PreparedGeneration:
        """As `prepare`, for a prompt to answer: its bounds against this server's limits, its
        images, its rendering."""
        c = self.config
        max_new = req.max_new_tokens if req.max_new_tokens is not None else c.max_new_tokens
        if max_new > c.max_new_tokens:
            raise SopdError(ErrorCode.INVALID_REQUEST, f"max_new_tokens: {max_new} is above this server's limit of {c.max_new_tokens}", "max_new_tokens")
        if req.n > c.max_answers:
            raise SopdError(ErrorCode.INVALID_REQUEST, f"n: {req.n} answers, over this server's limit of {c.max_answers}", "n")
        images = self._resolve_images(req)
        prompt_ids = self._render(req.messages, images)
        if len(prompt_ids) + max_new > self.max_seq_len:
            raise SopdError(ErrorCode.TOO_LONG, f"max_new_tokens: prompt ({len(prompt_ids)} tokens) + {max_new} new tokens is over the maximum sequence length {self.max_seq_len}", "max_new_tokens")
        ids = torch.tensor(prompt_ids)
        prepared = PreparedGeneration(
            req, prompt_ids, images, max_new, ids,
            mm_token_type_ids=(ids == self.image_token_id).int() if self.is_vision else None,
            pixel_values=torch.cat([im.pixel_values for im in images]) if images else None,
            image_grid_thw=torch.tensor([im.grid_thw for im in images]) if images else None,
        )
        if prepared.n_tokens > c.max_batch_tokens:
            raise SopdError(ErrorCode.TOO_LONG, f"n: {req.n} x (prompt {len(prompt_ids)} + {max_new} new tokens) is over the batch budget {c.max_batch_tokens}; ask for fewer answers or tokens", "n")
        return prepared

    def _resolve_images(self, req: ScoreRequest | GenerateRequest) -> list[ProcessedImage]:
        hashes = req.image_hashes()
        if not hashes:
            return []
        if not self.is_vision:
            raise SopdError(ErrorCode.INVALID_REQUEST, f"messages: this teacher ({self.name}) is text-only and takes no images", "messages")
        if len(hashes) > self.config.max_images:
            raise SopdError(ErrorCode.INVALID_REQUEST, f"messages: {len(hashes)} images, over this server's limit of {self.config.max_images}", "messages")
        # 1. What the cache holds, taken before anything is added: this request's own images may
        #    evict it. 2. The carried images it lacks, decoded into the request. 3. Those cached,
        #    as far as they fit. So a request is scored even when its images exceed the cache.
        found = {h: item for h in dict.fromkeys(hashes) if (item := self.images.get(h)) is not None}
        new = []
        for i, blob in enumerate(req.images):
            if blob.sha256 not in found:
                img = decode_image(blob.data, max_pixels=self.config.max_image_pixels, param=f"images[{i}]")
                found[blob.sha256] = self._process_image(blob.sha256, img, param=f"images[{i}]")
                new.append(found[blob.sha256])
        for item in new:
            self.images.put(item)
        out = []
        for m_i, msg in enumerate(req.messages):
            for p_i, part in enumerate(msg.content if isinstance(msg.content, list) else []):
                if part.type != "image":
                    continue
                if part.sha256 not in found:
                    raise SopdError(ErrorCode.IMAGE_NOT_FOUND, f"messages[{m_i}].content[{p_i}]: image {part.sha256} is not held by this teacher; send its bytes in images", f"messages[{m_i}].content[{p_i}]")
                out.append(found[part.sha256])
        return out

    def _process_image(self, sha256: str, img, param: str) -> ProcessedImage:
        try:
            feats = self.image_processor(images=[img], return_tensors="pt")
        except ValueError as e:  # e.g. aspect ratio over 200, refused by the processor's resize
            raise SopdError(ErrorCode.INVALID_IMAGE, f"{param}: {e}", param) from None
        grid = tuple(int(x) for x in feats["image_grid_thw"][0])
        n_tokens = grid[0] * grid[1] * grid[2] // self.merge_size**2
        return ProcessedImage(sha256, feats["pixel_values"], grid, n_tokens)

    def _render(self, messages: list[Message], images: list[ProcessedImage]) -> list[int]:
        """Render with the teacher's chat template, then expand each image placeholder to the
        number of tokens the teacher's own image processor gives (this is what differs between
        Qwen3-VL and Qwen2.5-VL for the same picture)."""
        chat = template_chat(messages, vision=self.is_vision)
        text = self.processor.apply_chat_template(chat, add_generation_prompt=True, tokenize=False)
        if images:
            pieces = text.split(self.image_token)
            if len(pieces) - 1 != len(images):
                raise SopdError(ErrorCode.INTERNAL, f"chat template produced {len(pieces) - 1} image placeholders for {len(images)} images")
            text = pieces[0] + "".join(self.image_token * img.n_tokens + rest for img, rest in zip(images, pieces[1:]))
        return self.tokenizer(text, add_special_tokens=False)["input_ids"]

    # ---- 2. score ---------------------------------------------------------------------------

    @torch.inference_mode()
    def score(self, batch: list[Prepared]) -> list[ScoreReply]:
        t0 = time.perf_counter()
        answers = [a for p in batch for a in p.request.answers]
        # (a)+(b) hidden states at the answer positions only, [N, H] in request/answer/token order.
        h = self._hidden_shared(batch) if self._share_prompts(batch) else self._hidden_flat(batch)
        targets = torch.tensor([t for a in answers for t in a], device=self.device)

        # (c) chunked head + reduction, one pass per request group (each may ask a different T, k).
        head = self.model.get_output_embeddings()
        replies, start = [], 0
        for p in batch:
            req = p.request
            n = req.n_answer_tokens
            parts: dict[str, list[torch.Tensor]] = {}
            for s in range(start, start + n, self.config.chunk_positions):
                e = min(s + self.config.chunk_positions, start + n)
                red = reduce_logits(head(h[s:e]), targets[s:e], req.temperature, req.top_k, req.return_full_logprobs)
                for k, v in red.items():
                    parts.setdefault(k, []).append(v)
            start += n
            replies.append(self._reply(p, {k: torch.cat(v) for k, v in parts.items()}, t0))
        return replies

    def run(self, batch: list[Prepared | PreparedGeneration]) -> list[ScoreReply | GenerateReply]:
        """The batcher's one call on the device thread: the batch's score requests in one forward,
        then its generations (`generate`), so the two never run at once on the model. With
        `deterministic`, one request at a time: a matmul's rounding may depend on how many rows
        it multiplies (the kernel a library picks by shape), so a reply computed among
        batch-mates can differ in its last bits from the same request alone, and a run through a
        shared teacher would drift from its rerun; alone, a request's shapes are its own."""
        if self.config.deterministic and len(batch) > 1:
            return [reply for p in batch for reply in self._run([p])]
        return self._run(batch)

    def _run(self, batch: list[Prepared | PreparedGeneration]) -> list[ScoreReply | GenerateReply]:
        to_score = [p for p in batch if isinstance(p, Prepared)]
        to_generate = [p for p in batch if isinstance(p, PreparedGeneration)]
        scored = iter(self.score(to_score) if to_score else [])
        generated = iter(self.generate(to_generate) if to_generate else [])
        return [next(scored) if isinstance(p, Prepared) else next(generated) for p in batch]

    def generate(self, batch: list[PreparedGeneration]) -> list[GenerateReply]:
        """Every request's answers, in one decode call per group that decodes alike: the
        same max_new_tokens (one generation config) and temperature (one `RowSampler`). Within a
        call each row's draws come from its own generator, so batch-mates change nothing."""
        groups: dict[tuple[int, float], list[int]] = {}
        for i, p in enumerate(batch):
            groups.setdefault((p.max_new_tokens, p.request.temperature), []).append(i)
        replies: list[GenerateReply | None] = [None] * len(batch)
        for members in groups.values():
            for i, reply in zip(members, self._generate_group([batch[i] for i in members])):
                replies[i] = reply
        return replies

    @torch.inference_mode()
    def _generate_group(self, group: list[PreparedGeneration]) -> list[GenerateReply]:
        """Decoding (models/decode.py) from the teacher's renderings, left-padded into one call as the student's
        rollouts are (models/sampling.py), with their decoding rule: forbidden ids suppressed;
        greedy at temperature 0 (one row per request, copied n times: every greedy answer is the
        same), else a request's n rows, its row j sampled with its (seed, j) generator.
        Each answer's confidence is the mean log-prob of its tokens under the raw logits (T = 1)."""
        t0 = time.perf_counter()
        temperature = group[0].request.temperature
        rows = [p.request.n if temperature > 0 else 1 for p in group]
        inputs = left_padded([p for p, r in zip(group, rows) for _ in range(r)], self.pad_id, self.device)
        if "pixel_values" in inputs:
            inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype)
        generators = [g for p, r in zip(group, rows) for g in row_generators(p.request.seed, r, self.device)] if temperature > 0 else None
        sampler = RowSampler(list(self.forbidden_answer_ids), temperature or 1.0, 1.0, generators)
        new, step_logits = decode(self.model, inputs, sampler, max_new_tokens=group[0].max_new_tokens, eos_ids=self.eos_ids,
                                  pad_id=self.pad_id, output_logits=True)
        if self.on_generate is not None:
            self.on_generate(sum(rows))
        # each generated token's log-prob under the raw logits, a step at a time: [rows, V] at once, never [rows, steps, V]
        logp = torch.stack([tempered_logprobs(step, 1.0).gather(-1, new[:, t, None])[:, 0] for t, step in enumerate(step_logits)], 1)
        del step_logits
        answers = []
        for r, row in enumerate(new.tolist()):
            tokens = cut_at_eos(row, self.eos_ids)
            stop = tokens[-1] in self.eos_ids
            answers.append(GeneratedAnswer(token_ids=tokens, text=self.tokenizer.decode(tokens[:-1] if stop else tokens),
                                           finish_reason="stop" if stop else "length", mean_logprob=float(logp[r, : len(tokens)].mean())))
        compute_ms, replies, start = (time.perf_counter() - t0) * 1e3, [], 0
        for p, r in zip(group, rows):
            replies.append(GenerateReply(request_id=p.request.request_id, model=self.name, answers=answers[start : start + r] * (p.request.n // r),
                                         queue_ms=(t0 - p.received_at) * 1e3, compute_ms=compute_ms))
            start += r
        return replies

    def _pad(self, seqs: list[list[int]]) -> tuple[torch.Tensor, torch.Tensor]:
        """Right padding: causal attention hides it from every real position, and position ids of
        real tokens stay 0..len-1."""
        ids = torch.full((len(seqs), max(len(x) for x in seqs)), self.pad_id, dtype=torch.long)
        mask = torch.zeros_like(ids)
        for b, x in enumerate(seqs):
            ids[b, : len(x)] = torch.tensor(x)
            mask[b, : len(x)] = 1
        return ids, mask

    def _share_prompts(self, batch: list[Prepared]) -> bool:
        """Compute each prompt once for its n answers when that costs fewer padded tokens (two
        forwards instead of one, so only where it clearly pays: long prompts, several answers)."""
        mode = self.config.share_prompt
        if mode != "auto":
            return mode == "always"
        rows = [(len(p.prompt_ids), len(a)) for p in batch for a in p.request.answers]
        flat = len(rows) * max(pl + al for pl, al in rows)
        shared = len(batch) * max(len(p.prompt_ids) for p in batch) + len(rows) * max(al for _, al in rows)
        return shared < 0.8 * flat

    def _hidden_flat(self, batch: list[Prepared]) -> torch.Tensor:
        """One row per answer (prompt + answer), one forward."""
        rows, prompt_lens, answers, row_images = [], [], [], []
        for p in batch:
            for ans in p.request.answers:
                rows.append(p.prompt_ids + ans)
                prompt_lens.append(len(p.prompt_ids))
                answers.append(ans)
                row_images.extend(p.images)
        input_ids, attention_mask = self._pad(rows)
        inputs = {"input_ids": input_ids.to(self.device), "attention_mask": attention_mask.to(self.device)}
        if row_images:
            inputs.update(self._vision_inputs(row_images, input_ids))
        hidden = self.model.model(**inputs).last_hidden_state
        b_idx = torch.cat([torch.full((len(a),), b) for b, a in enumerate(answers)])
        t_idx = torch.cat([torch.arange(len(a)) + pl - 1 for pl, a in zip(prompt_lens, answers)])
        return hidden[b_idx.to(self.device), t_idx.to(self.device)]

    def _hidden_shared(self, batch: list[Prepared]) -> torch.Tensor:
        """Each prompt once (with its images), its KV cache repeated for its n answers.

        The prompt's last hidden state predicts answer token 0; the answer pass gives the rest.
        Answer tokens get explicit position ids: prompt_len + j, plus the multimodal-RoPE offset
        the prompt pass computed (`rope_deltas`), which is what the one-pass forward assigns them.
        """
        body = self.model.model
        prompt_lens = torch.tensor([len(p.prompt_ids) for p in batch])
        ids, mask = self._pad([p.prompt_ids for p in batch])
        inputs = {"input_ids": ids.to(self.device), "attention_mask": mask.to(self.device)}
        images = [im for p in batch for im in p.images]
        if images:
            inputs.update(self._vision_inputs(images, ids))
        cache = DynamicCache(config=self.model.config)
        if hasattr(body, "rope_deltas"):
            body.rope_deltas = None  # model state left by an earlier call; never read a stale one
        out = body(**inputs, **{cache_kwarg(): cache}, use_cache=True)
        last = out.last_hidden_state[torch.arange(len(batch)), prompt_lens - 1]  # [R, H]
        # Without images the model keeps no offsets: text positions are plain 0..len-1.
        deltas = body.rope_deltas if images and getattr(body, "rope_deltas", None) is not None else None
        del out

        row_req = torch.tensor([i for i, p in enumerate(batch) for _ in p.request.answers])
        answers = [a for p in batch for a in p.request.answers]
        a_ids, a_mask = self._pad(answers)
        width = a_ids.shape[1]
        cache.batch_select_indices(row_req.to(self.device))
        pos = prompt_lens[row_req][:, None] + torch.arange(width)[None]
        if deltas is not None:
            pos = (pos + deltas.view(-1).cpu()[row_req][:, None]).unsqueeze(0).expand(3, -1, -1)
        h2 = body(
            input_ids=a_ids.to(self.device),
            attention_mask=torch.cat([mask[row_req], a_mask], 1).to(self.device),
            position_ids=pos.to(self.device),
            **{cache_kwarg(): cache},
            use_cache=True,
        ).last_hidden_state
        # Row b's token 0 comes from `last`, token j >= 1 from h2[b, j - 1].
        idx = []
        for b, (r, a) in enumerate(zip(row_req.tolist(), answers)):
            idx.append(r)
            idx.extend(len(batch) + b * width + j for j in range(len(a) - 1))
        flat = torch.cat([last, h2.reshape(-1, h2.shape[-1])])
        return flat[torch.tensor(idx, device=self.device)]

    def _vision_inputs(self, row_images: list[ProcessedImage], input_ids: torch.Tensor) -> dict:
        """Vision-tower outputs per distinct image, computed once per image and cached by sha256,
        then laid out in prompt order; the model gets them as `mm_encoder_outputs`."""
        missing = [im for im in dict((im.sha256, im) for im in row_images).values() if im.sha256 not in self._features]
        # deterministic: an image's features from a tower pass of its own, whatever it arrived with
        for together in ([[im] for im in missing] if self.config.deterministic else [missing] if missing else []):
            pixels = torch.cat([im.pixel_values for im in together]).to(self.device, self.dtype)
            grids = torch.tensor([im.grid_thw for im in together], device=self.device)
            out = self.model.model.get_image_features(pixels, grids, return_dict=True)
            self._feature_type = type(out)
            deep = getattr(out, "deepstack_features", None)
            for j, im in enumerate(together):
                self._features[im.sha256] = (out.pooler_output[j], [layer[j] for layer in deep] if deep else None)
        for im in row_images:
            self._features.move_to_end(im.sha256)
        feats = [self._features[im.sha256] for im in row_images]
        kwargs = {"pooler_output": tuple(f[0] for f in feats)}
        if feats[0][1] is not None:
            kwargs["deepstack_features"] = [tuple(f[1][layer] for f in feats) for layer in range(len(feats[0][1]))]
        while len(self._features) > self.config.feature_cache_entries:
            self._features.popitem(last=False)
        return {
            "image_grid_thw": torch.tensor([im.grid_thw for im in row_images], device=self.device),
            "mm_token_type_ids": (input_ids == self.image_token_id).int().to(self.device),
            "mm_encoder_outputs": {"image": self._feature_type(**kwargs)},
        }

    def _reply(self, p: Prepared, red: dict[str, torch.Tensor], t0: float) -> ScoreReply:
        req = p.request
        lp_dtype = np.float16 if req.logprobs_dtype == "float16" else np.float32
        n, k = req.n_answer_tokens, req.top_k
        cpu = {k_: v.cpu() for k_, v in red.items()}
        return ScoreReply(
            request_id=req.request_id,
            model=self.name,
            temperature=req.temperature,
            top_k=k,
            lengths=[len(a) for a in req.answers],
            topk_ids=cpu["topk_ids"].numpy().astype(np.int32) if k else np.zeros((n, 0), np.int32),
            topk_logprobs=cpu["topk_logprobs"].numpy().astype(lp_dtype) if k else np.zeros((n, 0), lp_dtype),
            tail_logprob=cpu["tail_logprob"].numpy(),
            entropy=cpu["entropy"].numpy(),
            sampled_logprob=cpu["sampled_logprob"].numpy(),
            full_logprobs=cpu["full_logprobs"].numpy().astype(lp_dtype) if "full_logprobs" in cpu else None,
            queue_ms=(t0 - p.received_at) * 1e3,
            compute_ms=(time.perf_counter() - t0) * 1e3,
        )
