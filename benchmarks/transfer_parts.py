"""Where the teacher's knowledge sits in a five-part answer, and what each selection rule keeps.

Both models score the same answer tokens, each through its own processor and chat template (the
student path that trained them: `render_prompt` + `answer_logits`), so this measures the models,
not the service; the identity checks in `diagnose_transfer.py` measure the service against it.

For each kind of answer (the reference, the student's greedy answer, one student sample at
temperature 1) and each answer part (Perception ... Explanation) it reports: how often each model's
top-1 is the answer's token, both models' entropies at lambda 1 and 2, which share of the part each
selection rule keeps, and the part's share of the JSD loss and of its gradient norm. Then the
question the transfer hangs on: given the student's own greedy text up to "Action:", which action
does the teacher pick, and is it right more often than the student's own?
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from models.distributions import entropy, tempered_logprobs
from student_worker.data import Record
from student_worker.rollout import (SamplingConfig, answer_logits, build_answer_batch, generate, render_prompt,
                                    rollout_seed, tokenizer_of)
from student_worker.loss import jsd, split_threshold
from student_worker.student import eos_and_pad
from task.answer import ACTIONS, PARTS, parse_answer

HEADERS = {p: p.capitalize() + ":" for p in PARTS}


def token_parts(tokenizer, ids: list[int]) -> list[str]:
    """The answer part each position belongs to (the last header that has started by that token;
    "preamble" before the first, "eos" for the end token)."""
    out, special = [], set(tokenizer.all_special_ids)
    for i, t in enumerate(ids):
        if t in special:
            out.append("eos")
            continue
        text = tokenizer.decode(ids[: i + 1], skip_special_tokens=True)
        starts = {p: text.rfind(h) for p, h in HEADERS.items()}
        found = max(starts.items(), key=lambda kv: kv[1])
        out.append(found[0] if found[1] >= 0 else "preamble")
    return out


@torch.no_grad()
def score(model, processor, records: list[Record], answers: list[list[int]], batch_size: int = 8) -> list[torch.Tensor]:
    """[len(answer), V] raw logits predicting each answer token, one tensor per record."""
    pad = eos_and_pad(model, tokenizer_of(processor))[1]
    out: list[torch.Tensor] = []
    for s in range(0, len(records), batch_size):
        prompts = [render_prompt(r, processor) for r in records[s : s + batch_size]]
        batch = build_answer_batch(prompts, [[a] for a in answers[s : s + batch_size]], pad, "cpu")
        logits = answer_logits(model, batch).float()
        out += list(torch.split(logits, batch.lengths))
    return out


def answers_of(model, processor, records: list[Record], *, sample: bool, max_new_tokens: int, seed: int = 0,
               batch_size: int = 8) -> list[list[int]]:
    """The model's greedy answer (sample False) or one sample at temperature 1 per record."""
    from models.special_tokens import forbidden_answer_ids

    tok = tokenizer_of(processor)
    eos, pad = eos_and_pad(model, tok)
    sampling = SamplingConfig(max_new_tokens=max_new_tokens, eos_ids=eos, pad_id=pad,
                              suppress_ids=tuple(sorted(forbidden_answer_ids(tok))))
    out = []
    for s in range(0, len(records), batch_size):
        chunk = records[s : s + batch_size]
        prompts = [render_prompt(r, processor) for r in chunk]
        seeds = [rollout_seed(seed, 0, r.index) for r in chunk] if sample else None
        out += [a[0] for a in generate(model, prompts, sampling, seeds)]
    return out


@dataclass
class Positions:
    """Every scored position of one kind of answer, flat."""

    part: np.ndarray  # [N] str
    token: np.ndarray  # [N] the answer token
    t_top1: np.ndarray
    s_top1: np.ndarray
    h_t1: np.ndarray  # teacher entropy at lambda 1
    h_t2: np.ndarray  # ... at lambda 2 (what the mask reads)
    h_s1: np.ndarray
    jsd2: np.ndarray  # the temperature JSD at lambda 2, full vocabulary
    p_t_token: np.ndarray  # teacher probability of the answer token (lambda 1)


def positions(parts: list[list[str]], answers: list[list[int]], teacher_logits: list[torch.Tensor],
              student_logits: list[torch.Tensor]) -> Positions:
    """parts: `token_parts` of each answer (computed once per answer kind, by `run`)."""
    cols: dict[str, list] = {k: [] for k in Positions.__dataclass_fields__}
    for part, ids, zt, zs in zip(parts, answers, teacher_logits, student_logits):
        v = min(zt.shape[-1], zs.shape[-1])  # the teacher's head may be wider (Qwen3's extra ids)
        zt, zs = zt[:, :v], zs[:, :v]
        lt1, ls1 = tempered_logprobs(zt, 1.0), tempered_logprobs(zs, 1.0)
        lt2, ls2 = tempered_logprobs(zt, 2.0), tempered_logprobs(zs, 2.0)
        tok = torch.tensor(ids)
        cols["part"] += part
        cols["token"] += ids
        cols["t_top1"] += zt.argmax(-1).tolist()
        cols["s_top1"] += zs.argmax(-1).tolist()
        cols["h_t1"] += entropy(lt1).tolist()
        cols["h_t2"] += entropy(lt2).tolist()
        cols["h_s1"] += entropy(ls1).tolist()
        cols["jsd2"] += jsd(ls2, lt2).tolist()
        cols["p_t_token"] += lt1.gather(-1, tok[:, None])[:, 0].exp().tolist()
    return Positions(**{k: np.asarray(v) for k, v in cols.items()})


def part_table(pos: Positions, tau: float) -> list[dict]:
    """One row per part: agreement, entropies, what each rule selects, the share of the loss."""
    rows = []
    entropy_sel = pos.h_t2 > tau
    disagree = pos.t_top1 != pos.s_top1
    total_loss = pos.jsd2.sum()
    for part in ("preamble", *PARTS, "eos"):
        m = pos.part == part
        if not m.any():
            continue
        rows.append({
            "part": part, "positions": int(m.sum()),
            "teacher_top1_is_token": float((pos.t_top1[m] == pos.token[m]).mean()),
            "student_top1_is_token": float((pos.s_top1[m] == pos.token[m]).mean()),
            "top1_agree": float((pos.t_top1[m] == pos.s_top1[m]).mean()),
            "teacher_H_lam1": float(pos.h_t1[m].mean()), "teacher_H_lam2": float(pos.h_t2[m].mean()),
            "student_H_lam1": float(pos.h_s1[m].mean()),
            "kept_entropy_rule": float(entropy_sel[m].mean()),
            "kept_disagree_rule": float(disagree[m].mean()),
            "kept_entropy_or_disagree": float((entropy_sel | disagree)[m].mean()),
            "share_of_jsd": float(pos.jsd2[m].sum() / total_loss) if total_loss > 0 else 0.0,
            "share_of_entropy_rule_loss": float(pos.jsd2[m & entropy_sel].sum() / max(pos.jsd2[entropy_sel].sum(), 1e-12)),
        })
    return rows


def gradient_shares(student, processor, records: list[Record], answers: list[list[int]], parts: list[list[str]],
                    teacher_logits: list[torch.Tensor], tokenizer, batch_size: int = 8) -> dict[str, float]:
    """Each part's share of the squared gradient norm of the summed lambda-2 JSD (all positions),
    accumulated over the records: which part the divergence actually moves the student on."""
    params = [p for p in student.parameters() if p.requires_grad]
    sq: dict[str, float] = {}
    pad = eos_and_pad(student, tokenizer)[1]
    for s in range(0, len(records), batch_size):
        prompts = [render_prompt(r, processor) for r in records[s : s + batch_size]]
        batch = build_answer_batch(prompts, [[a] for a in answers[s : s + batch_size]], pad, "cpu")
        zs = answer_logits(student, batch).float()
        zt = torch.cat(teacher_logits[s : s + batch_size])
        v = min(zt.shape[-1], zs.shape[-1])
        lt2, ls2 = tempered_logprobs(zt[:, :v], 2.0), tempered_logprobs(zs[:, :v], 2.0)
        per_token = jsd(ls2, lt2)
        flat = np.asarray([p for ps in parts[s : s + batch_size] for p in ps])
        for part in np.unique(flat):
            mask = torch.from_numpy(flat == part)
            grads = torch.autograd.grad(per_token[mask].sum(), params, retain_graph=True, allow_unused=True)
            sq[part] = sq.get(part, 0.0) + sum(float((g ** 2).sum()) for g in grads if g is not None)
    total = sum(sq.values())
    return {k: v / total for k, v in sq.items()} if total else {}


@torch.no_grad()
def action_given_prefix(model, processor, records: list[Record], texts: list[str]) -> list[str | None]:
    """The action `model` puts most probability on after each text's "Action:" (None when the text
    has no Action part): the six action phrases scored as continuations, the sum of their token
    log-probs. Answers the question whether a model reads the action off the text before it."""
    tok = tokenizer_of(processor)
    eos = eos_and_pad(model, tok)[0][0]
    recs, conts, owners = [], [], []
    for i, (r, text) in enumerate(zip(records, texts)):
        cut = text.find("Action:")
        if cut < 0:
            continue
        prefix = tok(text[: cut + len("Action:")], add_special_tokens=False)["input_ids"]
        for a in ACTIONS:
            ids = tok(text[: cut + len("Action:")] + f" {a}.", add_special_tokens=False)["input_ids"]
            recs.append(r)
            conts.append((ids, len(prefix)))
            owners.append((i, a))
    logits = score(model, processor, recs, [ids + [eos] for ids, _ in conts])
    best: dict[int, tuple[float, str]] = {}
    for (i, a), (ids, n_prefix), z in zip(owners, conts, logits):
        lp = torch.log_softmax(z[:, :], -1)
        # the action phrase's tokens and the full stop after it (the EOS row is ignored)
        span = range(n_prefix, len(ids))
        total = float(sum(lp[j, ids[j]] for j in span))
        if i not in best or total > best[i][0]:
            best[i] = (total, a)
    return [best[i][1] if i in best else None for i in range(len(records))]


def action_table(records: list[Record], teacher, t_proc, student, s_proc, student_texts: list[str],
                 teacher_texts: list[str]) -> list[dict]:
    """Accuracy of the action each model picks after a given text, against the record's action."""
    truth = [r.reference and parse_answer(r.reference).action for r in records]
    refs = [r.reference for r in records]

    def acc(picks):
        ok = [p == t for p, t in zip(picks, truth) if p is not None]
        return (float(np.mean(ok)) if ok else float("nan")), len(ok)

    rows = []
    for name, texts in (("reference answer", refs), ("student's greedy answer", student_texts),
                        ("teacher's greedy answer", teacher_texts)):
        for who, model, proc in (("teacher", teacher, t_proc), ("student", student, s_proc)):
            a, n = acc(action_given_prefix(model, proc, records, texts))
            rows.append({"text up to 'Action:'": name, "model picking the action": who, "accuracy": a, "n": n})
    own = [parse_answer(t).action for t in student_texts]
    rows.append({"text up to 'Action:'": "student's greedy answer", "model picking the action": "student, as generated",
                 "accuracy": acc(own)[0], "n": acc(own)[1]})
    return rows


def run(teacher_dir, student_dir, records: list[Record], *, max_new_tokens: int, grad_records: int = 32) -> dict:
    """Every table of this module for one teacher/student pair on `records` (with references)."""
    from models.loading import load_model, load_processor

    torch.manual_seed(0)
    teacher, t_proc = load_model(teacher_dir), load_processor(teacher_dir)
    student, s_proc = load_model(student_dir), load_processor(student_dir)
    tok = tokenizer_of(s_proc)
    eos = eos_and_pad(student, tok)[0][0]
    kinds = {
        "reference": [tok(r.reference, add_special_tokens=False)["input_ids"] + [eos] for r in records],
        "student greedy": answers_of(student, s_proc, records, sample=False, max_new_tokens=max_new_tokens),
        "student sample (T=1)": answers_of(student, s_proc, records, sample=True, max_new_tokens=max_new_tokens),
    }
    teacher_greedy = answers_of(teacher, t_proc, records, sample=False, max_new_tokens=max_new_tokens)
    out: dict = {"parts": {}, "tau": None}
    parts = {kind: [token_parts(tok, a) for a in answers] for kind, answers in kinds.items()}
    scored = {}
    for kind, answers in kinds.items():
        scored[kind] = (score(teacher, t_proc, records, answers), score(student, s_proc, records, answers))
    # tau as the trainer's automatic rule would set it on the student's own samples
    sample = "student sample (T=1)"
    samples = positions(parts[sample], kinds[sample], *scored[sample])
    tau = float(split_threshold(samples.h_t2))
    out["tau"] = tau
    for kind, answers in kinds.items():
        out["parts"][kind] = part_table(positions(parts[kind], answers, *scored[kind]), tau)
    student.train()
    n = min(grad_records, len(records))
    out["gradient_share"] = {kind: gradient_shares(student, s_proc, records[:n], kinds[kind][:n], parts[kind][:n],
                                                   scored[kind][0][:n], tok)
                             for kind in ("reference", "student sample (T=1)")}
    student.eval()
    texts = {k: tok.batch_decode(v, skip_special_tokens=True) for k, v in kinds.items()}
    out["actions"] = action_table(records, teacher, t_proc, student, s_proc, texts["student greedy"],
                                  tok.batch_decode(teacher_greedy, skip_special_tokens=True))
    return out
