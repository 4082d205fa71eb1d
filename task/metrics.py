"""The task metrics (pure numpy): Action accuracy, macro-F1, per-action accuracy, the confusion
matrix (text and PNG), and the cosine of embedding vectors (Per-cos, Rea-cos).

Predictions are action names or None (an answer whose action could not be parsed). None is
always wrong: it is a miss for the gold class and a prediction of no class, and the confusion
matrix gives it its own column ("unparsed").

Macro-F1 averages the per-class F1 over the classes that occur in the gold labels or in the
predictions. A class absent from both has no F1 (0/0) and is left out of the average rather than
counted as 0 or 1: a test set without a single Turn Left neither rewards nor punishes a model for
Turn Left. (This is scikit-learn's `f1_score(average="macro")` without `labels=`.)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from task.answer import ACTIONS

UNPARSED = "unparsed"


def _check(gold: Sequence[str], pred: Sequence[str | None]) -> None:
    if len(gold) != len(pred):
        raise ValueError(f"{len(gold)} gold labels but {len(pred)} predictions")
    if not gold:
        raise ValueError("no examples")
    unknown = {g for g in gold if g not in ACTIONS} | {p for p in pred if p is not None and p not in ACTIONS}
    if unknown:
        raise ValueError(f"unknown actions {sorted(unknown)}: expected one of {ACTIONS} (or None for unparsed)")


def confusion_matrix(gold: Sequence[str], pred: Sequence[str | None]) -> np.ndarray:
    """[6, 7] counts: rows the gold action (ACTIONS order), columns the predicted one, then unparsed."""
    _check(gold, pred)
    cols = list(ACTIONS) + [UNPARSED]
    m = np.zeros((len(ACTIONS), len(cols)), dtype=np.int64)
    for g, p in zip(gold, pred):
        m[ACTIONS.index(g), cols.index(p if p is not None else UNPARSED)] += 1
    return m


# Every figure is a function of the confusion matrix, so matrices summed over ranks or batches
# give the figures of the whole set. The (gold, pred) forms below build the matrix first.


def accuracy_of(m: np.ndarray) -> float:
    """Exact-match accuracy; an unparsed prediction counts as wrong."""
    return float(np.trace(m[:, : len(ACTIONS)]) / m.sum())


def f1_of(m: np.ndarray) -> dict[str, float | None]:
    """{action: F1}, None for an action absent from both gold and predictions."""
    out = {}
    for i, a in enumerate(ACTIONS):
        tp = int(m[i, i])
        fp, fn = int(m[:, i].sum()) - tp, int(m[i].sum()) - tp
        out[a] = None if tp + fp + fn == 0 else 2 * tp / (2 * tp + fp + fn)
    return out


def macro_f1_of(m: np.ndarray) -> float:
    """Mean F1 over the actions present in the gold labels or the predictions (see the module doc)."""
    return float(np.mean([f for f in f1_of(m).values() if f is not None]))


def per_action_accuracy_of(m: np.ndarray) -> dict[str, float | None]:
    """{action: fraction of its gold examples predicted right} (recall), None when absent from gold."""
    return {a: float(m[i, i] / m[i].sum()) if m[i].sum() else None for i, a in enumerate(ACTIONS)}


def accuracy(gold: Sequence[str], pred: Sequence[str | None]) -> float:
    return accuracy_of(confusion_matrix(gold, pred))


def f1_per_class(gold: Sequence[str], pred: Sequence[str | None]) -> dict[str, float | None]:
    return f1_of(confusion_matrix(gold, pred))


def macro_f1(gold: Sequence[str], pred: Sequence[str | None]) -> float:
    return macro_f1_of(confusion_matrix(gold, pred))


def per_action_accuracy(gold: Sequence[str], pred: Sequence[str | None]) -> dict[str, float | None]:
    return per_action_accuracy_of(confusion_matrix(gold, pred))


def _short(action: str) -> str:
    return "".join(w[0] for w in action.split()) if action not in ("Stop", UNPARSED) else action


def confusion_table(matrix: np.ndarray) -> str:
    """The matrix as aligned text, short names (MF, MFL, ...), gold in rows."""
    cols = [_short(a) for a in list(ACTIONS) + [UNPARSED]]
    width = max(8, *(len(c) for c in cols)) + 1
    lines = ["gold \\ pred".ljust(12) + "".join(c.rjust(width) for c in cols)]
    for a, row in zip(ACTIONS, matrix):
        lines.append(_short(a).ljust(12) + "".join(str(int(v)).rjust(width) for v in row))
    return "\n".join(lines)


def save_confusion_png(matrix: np.ndarray, path, title: str = "Action confusion") -> None:
    """The matrix as a heat map with counts (matplotlib, headless)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [_short(a) for a in list(ACTIONS) + [UNPARSED]]
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    ax.imshow(matrix, cmap="Blues")
    ax.set_xticks(range(len(cols)), cols)
    ax.set_yticks(range(len(ACTIONS)), [_short(a) for a in ACTIONS])
    ax.set_xlabel("predicted")
    ax.set_ylabel("gold")
    ax.set_title(title)
    top = matrix.max() or 1
    for (r, c), v in np.ndenumerate(matrix):
        ax.text(c, r, str(int(v)), ha="center", va="center", color="white" if v > top / 2 else "black")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N] cosine similarity of each row of a [N, D] with the same row of b [N, D] (0 for a zero row)."""
    a, b = np.atleast_2d(np.asarray(a, dtype=np.float64)), np.atleast_2d(np.asarray(b, dtype=np.float64))
    if a.shape != b.shape:
        raise ValueError(f"embedding shapes differ: {a.shape} vs {b.shape}")
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    dots = np.einsum("nd,nd->n", a, b)
    return np.divide(dots, norms, out=np.zeros_like(dots), where=norms > 0)
