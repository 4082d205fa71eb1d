"""The decode loop both sides run: the model's own forward and KV cache, one `RowSampler` step at a time.

`decode` is what `model.generate` does for the one decoding mode sopd uses (greedy on the scores
of a logits processor, which is how `RowSampler` samples; models/sampling.py) and nothing else:
prefill with the prompts' positions as `generate` computes them (Qwen-VL's M-RoPE included),
then per step: the last position's float32 logits, the sampler, argmax, padding after EOS, one
forward of the new tokens on the cache. It returns the same tokens and raw logits as
`generate` with the same inputs, sampler and limits (tests/test_decode.py holds it to that on
Qwen2.5-VL, Qwen3-VL and a text-only LM, greedy and sampled, rows ending at different steps).

Why not `generate` itself: outside the model's forward, its loop (input preparation, kwargs
updates, stopping criteria, output bookkeeping) took a third of each call on the benchmarks' tiny
students (39 of 117 ms for 4 x 32 tokens on one CPU thread), and that loop is the rollout of every
training step. This one takes 88 ms for the same call, with the same answers. The forward also
runs in inference mode (no version counters or views tracked), except under FSDP.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence

import torch
import torch.distributed as dist
from transformers import DynamicCache


def cache_kwarg() -> str:
    """The keyword a model's forward takes its KV cache by in this transformers: `cache` (recent
    5.x) or `past_key_values` (earlier 5.x, e.g. the 5.19 that vLLM 0.32 pins). The wrong one is
    swallowed by the forward's **kwargs, and every step then decodes without its context."""
    from transformers import LlamaModel

    return "cache" if "cache" in inspect.signature(LlamaModel.forward).parameters else "past_key_values"


def _any_unfinished(unfinished: torch.Tensor, synced: bool) -> bool:
    """Whether any row, on any rank when `synced` (FSDP: every rank runs forward until all are done,
    since each forward gathers the sharded weights collectively), still decodes."""
    if not synced:
        return bool(unfinished.any())
    flag = unfinished.any().to(torch.float32).reshape(1)
    dist.all_reduce(flag)
    return bool(flag.item() > 0)


def prompt_positions(model, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
    """The prompts' position ids as `generate` numbers them: the attended tokens 0, 1, ... (left
    padding at 0); for a Qwen-VL model also its three M-RoPE rows (`get_rope_index`, images laid
    out on their grid) under the text row, [4, rows, P]. Unlike `generate`, the module's cached
    `rope_deltas` are not written: the positions go to the forward, so nothing reads them, and a
    rollout thread leaves the state of the model it shares with a training forward alone."""
    mask = inputs["attention_mask"]
    text = (mask.long().cumsum(-1) - 1).masked_fill(mask == 0, 0)
    inner = getattr(model, "model", None)
    if not hasattr(inner, "get_rope_index"):
        return text  # a text-only LM
    if inputs.get("mm_token_type_ids") is not None and inputs.get("image_grid_thw") is not None:
        mrope, _ = inner.get_rope_index(inputs["input_ids"], mm_token_type_ids=inputs["mm_token_type_ids"],
                                        image_grid_thw=inputs["image_grid_thw"], attention_mask=mask)
    else:  # no image: the three rows are the text positions
        mrope = text[None].expand(3, -1, -1)
    return torch.cat([text[None], mrope], dim=0)


@torch.no_grad()
def decode(model, inputs: dict[str, torch.Tensor], sampler, *, max_new_tokens: int, eos_ids: Sequence[int],
           pad_id: int, output_logits: bool = False, synced_gpus: bool = False) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
    """Up to `max_new_tokens` new tokens for each row of `inputs` (left-padded: `left_padded`).

    Returns the new tokens [rows, steps] (`pad_id` after a row's EOS; steps stops early once every
    row has ended) and, with `output_logits`, each step's raw float32 logits [rows, V].
    `sampler(None, logits)` gives the scores whose argmax is the next token (`RowSampler`).
    synced_gpus: the model is FSDP-sharded; every rank decodes until all have ended.
    """
    if max_new_tokens < 1:
        raise ValueError(f"decode: max_new_tokens must be >= 1, got {max_new_tokens}")
    ids, mask = inputs["input_ids"], inputs["attention_mask"]
    rows = ids.shape[0]
    position_ids = prompt_positions(model, inputs)  # each new token's: the last ones + 1
    cache = {cache_kwarg(): DynamicCache(config=model.config.get_text_config(decoder=True))}
    # only the last position's logits: the prompts' full [rows, P, V] is never needed
    keep = {"logits_to_keep": 1} if "logits_to_keep" in inspect.signature(model.forward).parameters else {}
    eos = torch.tensor(list(eos_ids), dtype=torch.long, device=ids.device)
    pad = torch.tensor(pad_id, dtype=torch.long, device=ids.device)
    unfinished = torch.ones(rows, dtype=torch.bool, device=ids.device)
    tokens: list[torch.Tensor] = []
    logits_out: list[torch.Tensor] | None = [] if output_logits else None
    # Not under FSDP (synced_gpus): its forward all-gathers the weights into buffers it keeps for
    # the training forward, and buffers made in inference mode can never be written again.
    with torch.inference_mode(not synced_gpus):
        out = model(**inputs, position_ids=position_ids, **cache, use_cache=True, **keep)
        for step in range(max_new_tokens):
            logits = out.logits[:, -1].to(copy=True, dtype=torch.float32)
            del out  # the prefill's logits are not kept alive through the loop
            if logits_out is not None:
                logits_out.append(logits)
            new = torch.where(unfinished, sampler(None, logits).argmax(-1), pad)
            tokens.append(new)
            if len(eos):
                unfinished = unfinished & ~torch.isin(new, eos)
            if step + 1 == max_new_tokens or not _any_unfinished(unfinished, synced_gpus):
                break
            position_ids = position_ids[..., -1:] + 1
            mask = torch.cat([mask, mask.new_ones((rows, 1))], dim=-1)
            out = model(input_ids=new[:, None], attention_mask=mask, position_ids=position_ids, **cache,
                        use_cache=True, **keep)
    return torch.stack(tokens, dim=1), logits_out
