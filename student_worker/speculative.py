"""Speculative KD rollouts (`--method skd`, Xu et al. 2024, arXiv 2410.11325): the student drafts,
the teacher vets.

The student samples `draft` tokens past its current prefix; the teacher scores prefix + draft
(the ordinary score request, top-K at temperature 1); the first drafted token outside the
teacher's top-K at its position is replaced by a sample from the teacher's top-K (renormalised)
and the rest of the draft is dropped; the student continues from there. So the answer stays on
the student's own path wherever the teacher finds it plausible, and is pulled back onto the
teacher's support where it is not, which is what keeps a weak student's prefixes meaningful to
the teacher. K = 1 makes every answer the teacher's greedy continuation (each token is the
teacher's top-1 given the prefix); K = vocabulary size replaces nothing: plain on-policy samples,
the very answers `rollout.generate` draws (each sample keeps one generator over all rounds, and
every drafted token costs one draw, as in one long `generate` call).

This module knows nothing of the wire: `vet(prompt_ids, answers)` is given by the caller (the
trainer sends one score request per prompt with its answers).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
import torch

from student_worker.rollout import SamplingConfig, StudentPrompt, generate, sample_generators, teacher_sample_seed

# vet([prompt index], [[answer tokens] per sample] per prompt) -> per prompt, per answer, the
# teacher's (top-K ids [L, K], top-K log-probs [L, K]) at every position of that answer
Vet = Callable[[Sequence[int], list[list[list[int]]]], list[list[tuple[np.ndarray, np.ndarray]]]]


@dataclasses.dataclass
class SpeculativeStats:
    """What the teacher changed: replaced tokens, drafted tokens, teacher calls (rounds x prompts)."""

    replaced: int = 0
    drafted: int = 0
    teacher_calls: int = 0


def _continue(prompt: StudentPrompt, prefix: list[int]) -> StudentPrompt:
    """The prompt with the answer so far appended (what the next draft continues)."""
    if not prefix:
        return prompt
    ids = torch.cat([prompt.input_ids, torch.tensor(prefix, dtype=torch.long)])
    mm = prompt.mm_token_type_ids
    if mm is not None:
        mm = torch.cat([mm, torch.zeros(len(prefix), dtype=mm.dtype)])
    return dataclasses.replace(prompt, input_ids=ids, mm_token_type_ids=mm)


def speculative_generate(model, prompts: Sequence[StudentPrompt], sampling: SamplingConfig, seeds: Sequence[int],
                         vet: Vet, *, k: int, draft: int = 5) -> tuple[list[list[list[int]]], SpeculativeStats]:
    """`sampling.n` answers per prompt, drafted by `model` and vetted by the teacher (`vet`).

    Returns the answers in `generate`'s nesting (each cut after its first EOS) and the counts.
    """
    if k < 1 or draft < 1:
        raise ValueError(f"skd needs k >= 1 and draft >= 1, got k={k}, draft={draft}")
    n, eos = sampling.n, set(sampling.eos_ids)
    device = next(model.parameters()).device
    # one generator per sample for the student's draws (as `generate` seeds them), one for the teacher's
    drafting = sample_generators(seeds, n, device)
    teaching = [np.random.default_rng(teacher_sample_seed(s, j)) for s in seeds for j in range(n)]
    suppress = np.asarray(sorted(sampling.suppress_ids), dtype=np.int64)
    answers: list[list[int]] = [[] for _ in range(len(prompts) * n)]
    done = [False] * len(answers)
    stats = SpeculativeStats()
    step = dataclasses.replace(sampling, n=1)
    while not all(done):
        live = [r for r in range(len(answers)) if not done[r]]
        budget = min(draft, min(sampling.max_new_tokens - len(answers[r]) for r in live))
        rows = [_continue(prompts[r // n], answers[r]) for r in live]
        drafts = generate(model, rows, dataclasses.replace(step, max_new_tokens=budget), seeds=None,
                          generators=[drafting[r] for r in live])
        proposed = {r: answers[r] + d[0] for r, d in zip(live, drafts)}
        # one teacher call per prompt with its live samples, the others' answers left out
        by_prompt: dict[int, list[int]] = {}
        for r in live:
            by_prompt.setdefault(r // n, []).append(r)
        order = sorted(by_prompt)
        verdicts = vet(order, [[proposed[r] for r in by_prompt[p]] for p in order])
        stats.teacher_calls += len(order)
        for p, replies in zip(order, verdicts):
            for r, (ids, logprobs) in zip(by_prompt[p], replies):
                start, new = len(answers[r]), proposed[r]
                stats.drafted += len(new) - start
                for i in range(start, len(new)):
                    top, lp = ids[i, :k], logprobs[i, :k].astype(np.float64)
                    allowed = ~np.isin(top, suppress)  # never a token the student may not emit
                    if new[i] not in top[allowed] and allowed.any():
                        top, lp = top[allowed], lp[allowed]
                        prob = np.exp(lp - lp.max())
                        new = new[:i] + [int(top[teaching[r].choice(len(top), p=prob / prob.sum())])]
                        stats.replaced += 1
                        break
                answers[r] = new
                if (new and new[-1] in eos) or len(new) >= sampling.max_new_tokens:
                    done[r] = True
    return [answers[b * n : (b + 1) * n] for b in range(len(prompts))], stats
