"""Task metrics on hand-made examples (values worked out here), and cosine with the real encoder."""

import numpy as np
import pytest

from task import metrics

MF, MFL, MFR, STOP, TL, TR = "Move Forward", "Move Forward Left", "Move Forward Right", "Stop", "Turn Left", "Turn Right"
# Six examples: three right (0, 1, 3), one unparsed (4); Move Forward Left and both turns absent.
GOLD = [MF, MF, MF, MFR, MFR, STOP]
PRED = [MF, MF, MFR, MFR, None, MF]


def test_accuracy_counts_unparsed_as_wrong():
    assert metrics.accuracy(GOLD, PRED) == pytest.approx(3 / 6)


def test_macro_f1_leaves_out_classes_absent_from_gold_and_predictions():
    f1 = metrics.f1_per_class(GOLD, PRED)
    # MF: tp 2, fp 1 (the Stop), fn 1 -> 4/6; MFR: tp 1, fp 1, fn 1 (the unparsed) -> 2/4; Stop: tp 0, fn 1 -> 0
    assert f1[MF] == pytest.approx(4 / 6)
    assert f1[MFR] == pytest.approx(2 / 4)
    assert f1[STOP] == 0.0
    assert f1[MFL] is None and f1[TL] is None and f1[TR] is None
    assert metrics.macro_f1(GOLD, PRED) == pytest.approx((4 / 6 + 2 / 4 + 0) / 3)


def test_a_class_only_predicted_enters_macro_f1_with_zero():
    # gold has no Turn Left, but the model predicts it once: TL's F1 is 0 (tp 0, fp 1) and counts
    f1 = metrics.f1_per_class([MF, MF], [MF, TL])
    assert f1[TL] == 0.0 and f1[MF] == pytest.approx(2 / 3)
    assert metrics.macro_f1([MF, MF], [MF, TL]) == pytest.approx((2 / 3 + 0) / 2)


def test_per_action_accuracy_and_confusion_matrix():
    per = metrics.per_action_accuracy(GOLD, PRED)
    assert per == {MF: pytest.approx(2 / 3), MFL: None, MFR: 0.5, STOP: 0.0, TL: None, TR: None}
    m = metrics.confusion_matrix(GOLD, PRED)
    assert m.shape == (6, 7) and m.sum() == 6
    assert m[0].tolist() == [2, 0, 1, 0, 0, 0, 0]  # MF row: 2 right, 1 read as MFR
    assert m[2].tolist() == [0, 0, 1, 0, 0, 0, 1]  # MFR row: 1 right, 1 unparsed
    assert m[3].tolist() == [1, 0, 0, 0, 0, 0, 0]  # Stop row: read as MF
    table = metrics.confusion_table(m).splitlines()
    assert table[0].split()[-7:] == ["MF", "MFL", "MFR", "Stop", "TL", "TR", "unparsed"]
    assert table[1].split() == ["MF", "2", "0", "1", "0", "0", "0", "0"]


def test_confusion_png_is_written(tmp_path):
    metrics.save_confusion_png(metrics.confusion_matrix(GOLD, PRED), tmp_path / "c.png")
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="2 gold labels but 1 predictions"):
        metrics.accuracy([MF, MF], [MF])
    with pytest.raises(ValueError, match="unknown actions \\['Jump'\\]"):
        metrics.accuracy(["Jump"], [MF])


def test_cosine_by_hand():
    a = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    b = np.array([[2.0, 0.0], [-1.0, 1.0], [1.0, 0.0]])
    assert metrics.cosine(a, b).tolist() == pytest.approx([1.0, 0.0, 0.0])  # parallel, orthogonal, zero row
    assert metrics.cosine([3.0, 4.0], [4.0, 3.0]).tolist() == pytest.approx([24 / 25])


def test_cosine_with_the_real_sentence_encoder(sentence_encoder):
    ref = "Two people stand on the left, talking to each other."
    emb = sentence_encoder.encode([ref, ref, "Two persons are chatting on the left side.",
                                   "The quarterly tax return is due in April."])
    assert emb.shape == (4, 384)
    assert np.linalg.norm(emb, axis=1) == pytest.approx(np.ones(4), abs=1e-5)
    same, related, unrelated = (metrics.cosine(emb[0], emb[i])[0] for i in (1, 2, 3))
    assert same == pytest.approx(1.0, abs=1e-5)
    assert unrelated < 0.2 < 0.5 < related
