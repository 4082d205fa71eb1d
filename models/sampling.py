"""The decoding rule both sides share: the student's rollouts and the teacher's `/v1/generate`.

One definition, so the teacher's greedy answer to a prompt is the one the student path computes on
the same weights, token for token, and a seeded sample is the same draw on both sides:

- `RowSampler`: forbidden ids suppressed, then greedy, or an exact seeded sample per row;
- `row_generators`: the generators of a prompt's n samples, seeded by (seed, j);
- `eos_ids` and `cut_at_eos`: where an answer ends (the EOS kept as its last token);
- `left_padded`: many prompts (images included) as one batch for one decode call.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
from transformers import LogitsProcessor, TopPLogitsWarper


def mix_seed(*words: int) -> int:
    """A well-mixed 63-bit seed from a tuple of integers."""
    return int(np.random.SeedSequence(list(words)).generate_state(2, np.uint64)[0] >> np.uint64(1))


def row_generators(seed: int, n: int, device) -> list[torch.Generator]:
    """Sample j of a prompt with seed `seed` draws from a generator seeded by (seed, j)."""
    return [torch.Generator(device=device).manual_seed(mix_seed(seed, j)) for j in range(n)]


class RowSampler(LogitsProcessor):
    """The whole sampling rule, one row at a time, as a logits processor for greedy `generate`.

    Suppressed ids get -inf; then (sampling) the scores are tempered, nucleus-filtered (`top_p`)
    and each row adds its own noise -log(E), E ~ Exp(1), drawn from its own generator. The argmax
    that greedy decoding takes is then an exact sample of softmax(z / T) on the nucleus (the
    exponential race, i.e. the Gumbel-max trick). Why not `do_sample=True`: HF draws every row from
    one shared stream, so a prompt's samples would depend on which prompts share its batch; here
    row r's draws depend only on its own seed, so batching changes nothing (DDP ranks, resumes and
    micro-batch sizes all see the same samples of a prompt). Without generators: greedy decoding
    (temperature and top-p do not move the argmax).
    """

    def __init__(self, suppress_ids: Sequence[int], temperature: float = 1.0, top_p: float = 1.0,
                 generators: list[torch.Generator] | None = None):
        self.suppress = torch.tensor(sorted(set(suppress_ids)), dtype=torch.long) if suppress_ids else None
        self.temperature, self.generators = temperature, generators
        self.top_p = TopPLogitsWarper(top_p) if top_p < 1.0 else None

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        if self.suppress is not None:
            scores = scores.index_fill(-1, self.suppress.to(scores.device), float("-inf"))
        if self.generators is None:
            return scores
        scores = scores / self.temperature
        if self.top_p is not None:
            scores = self.top_p(input_ids, scores)
        noise = torch.stack([torch.empty(scores.shape[-1], device=scores.device).exponential_(generator=g)
                             for g in self.generators])
        return scores - noise.log()


def processed_logprobs(logits: torch.Tensor, targets: torch.Tensor, suppress_ids: Sequence[int], temperature: float,
                       top_p: float = 1.0) -> torch.Tensor:
    """[N] log-probs of `targets` under the distribution `RowSampler` samples from (suppressed ids
    removed, tempered, nucleus-filtered), from raw logits [N, V]: what vLLM's processed log-probs
    report, so the two engines' numbers compare (the on-policy gap)."""
    scores = RowSampler(suppress_ids)(None, logits.float()) / temperature
    if top_p < 1.0:
        scores = TopPLogitsWarper(top_p)(None, scores)
    return torch.log_softmax(scores, dim=-1).gather(-1, targets[:, None])[:, 0]


def eos_ids(model, tokenizer) -> tuple[int, ...]:
    """The generation config's EOS ids (Qwen: <|im_end|>, <|endoftext|>) with the tokenizer's
    first; () when neither names one."""
    ids = getattr(model.generation_config, "eos_token_id", None)
    ids = [ids] if isinstance(ids, int) else list(ids or [])
    first = tokenizer.eos_token_id
    if first is not None:
        ids = [first] + [i for i in ids if i != first]
    return tuple(ids)


def cut_at_eos(tokens: list[int], eos_ids) -> list[int]:
    """Tokens up to and including the first EOS (the padding after it dropped)."""
    eos = set(eos_ids)
    for i, t in enumerate(tokens):
        if t in eos:
            return tokens[: i + 1]
    return tokens


class PromptInputs(Protocol):
    """One rendered prompt as the model takes it: the student's `StudentPrompt`, the teacher's
    `PreparedGeneration`."""

    input_ids: torch.Tensor  # [P] int64, image placeholders already expanded
    mm_token_type_ids: torch.Tensor | None  # [P] 1 at image tokens (Qwen-VL's M-RoPE needs it)
    pixel_values: torch.Tensor | None  # [patches, D] the prompt's images, in prompt order
    image_grid_thw: torch.Tensor | None  # [n_images, 3]


def left_padded(prompts: Sequence[PromptInputs], pad_id: int, device) -> dict[str, torch.Tensor]:
    """The prompts left-padded into one batch, with all their images, for `decode` (or `model.generate`).

    Left padding puts every prompt's last token in the last column, where generation appends.
    The attention mask keeps the padding out of attention, and Qwen-VL's M-RoPE (`get_rope_index`)
    numbers only the attended tokens, so a prompt's positions are those it has alone.
    """
    width = max(int(p.input_ids.shape[0]) for p in prompts)
    input_ids = torch.full((len(prompts), width), pad_id, dtype=torch.long)
    attention_mask = torch.zeros((len(prompts), width), dtype=torch.long)
    for b, p in enumerate(prompts):
        input_ids[b, width - p.input_ids.shape[0] :] = p.input_ids
        attention_mask[b, width - p.input_ids.shape[0] :] = 1
    inputs = {"input_ids": input_ids, "attention_mask": attention_mask}
    if prompts[0].mm_token_type_ids is not None:
        mm = torch.zeros((len(prompts), width), dtype=prompts[0].mm_token_type_ids.dtype)
        for b, p in enumerate(prompts):
            mm[b, width - p.input_ids.shape[0] :] = p.mm_token_type_ids
        inputs["mm_token_type_ids"] = mm
    with_images = [p for p in prompts if p.pixel_values is not None]
    if with_images:  # in prompt order, as the image placeholders appear row by row
        inputs["pixel_values"] = torch.cat([p.pixel_values for p in with_images])
        inputs["image_grid_thw"] = torch.cat([p.image_grid_thw for p in with_images])
    return {k: v.to(device) for k, v in inputs.items()}
