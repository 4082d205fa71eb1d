"""The training methods, defined once: which divergence, which tokens, whose answers.

`config.py` takes its `--method` choices from this table and `divergences.DivergenceConfig.for_method`
its divergence and selection, so a new method is one row here (no torch in this module).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """One row of the table.

    divergence: a `divergences.DivergenceConfig.divergence` name; None = cross entropy, no teacher
    select: the tokens it trains on by default, "all" | "entropy" (teacher entropy > tau) | "quantile"
    on_policy: answers are the student's own samples (else the dataset's reference answers)
    unselected_weight: w, the weight of the positions the selection leaves out (0 = none count)
    sft_weight: the weight of a cross-entropy term on the reference answers of labelled records
        (on-policy methods; 0 = none)
    privileged: the teacher's prompt holds the record's reference answer, which the student's does
        not (OPSD; every record needs one)
    reference_divergence: the divergence on reference answers in an on-policy batch
        (`--on-policy-fraction` < 1); None = `divergence`
    """

    divergence: str | None
    select: str
    on_policy: bool
    unselected_weight: float = 0.0
    sft_weight: float = 0.0
    privileged: bool = False
    reference_divergence: str | None = None

    @property
    def needs_teacher(self) -> bool:
        return self.divergence is not None


METHODS: dict[str, Method] = {
    # The paper's method, with the two anchors measured on the corridor probe (docs/RESULTS.md): a
    # selective loss alone lets the unselected positions of a small student's samples drift until
    # it collapses (w = 0: 0/60); w = 0.1 holds the template, and the SFT term where labels exist
    # keeps the action tied to the student's own perception words. `--preset paper` turns both off.
    # On a reference answer (a label or the teacher's own answer: the teacher is in distribution
    # there) forward KL, word-level KD's divergence: JSD is bounded, so it all but ignores the
    # positions where the student is confidently wrong, and on the teacher's answers it transferred
    # less (docs/RESULTS-200-labels.md, the remedies). The student's own samples keep the paper's JSD and mask.
    "sopd": Method("jsd", "entropy", on_policy=True, unselected_weight=0.1, sft_weight=1.0,
                   reference_divergence="forward_kl"),
    "opd": Method("reverse_kl", "all", on_policy=True),  # standard on-policy distillation
    "gkd": Method("generalized_jsd", "all", on_policy=True),  # set --beta
    "fkl": Method("forward_kl", "all", on_policy=True),
    "rkl": Method("reverse_kl", "all", on_policy=True),
    "jsd": Method("jsd", "all", on_policy=True),  # ablation: sopd without its mask
    # speculative KD (student_worker/speculative.py): the student's drafts, vetted by the teacher's
    # top-K (--skd-top-k, --skd-draft), trained on with forward KL as in its paper
    "skd": Method("forward_kl", "all", on_policy=True),
    # on-policy self-distillation: OPD's loss, with the student itself as the teacher, given the
    # reference answer in its prompt (`--teacher self`; or a frozen copy behind `sopd teacher serve`)
    "opsd": Method("reverse_kl", "all", on_policy=True, privileged=True),
    "kd": Method("forward_kl", "all", on_policy=False),  # the teacher scores the reference answers
    "sft": Method(None, "all", on_policy=False),  # cross entropy on the reference answers
}
"""Method name -> Method, in the order `--help` lists them."""
