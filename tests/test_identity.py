"""Identity checks of the distillation path: a model distilled into a served copy of itself.

Both tiny architectures (the Qwen2.5-VL student and the Qwen3-VL teacher) are served over HTTP and
trained as students against themselves: the first step's loss (before any update) must be ~0 and
its gradient ~0, off-policy (kd, the reference answers) and on-policy (jsd, the model's own
samples), with the top-k + tail reply the trainer uses by default. Anything that differs between
the two sides (image preprocessing, chat template, padding/EOS, positions, eval vs train mode, the
tempering) shows up as a loss of the order of the one against the other model, which each test
measures beside it on the same data: the identity must be a thousandth of it.
"""

from __future__ import annotations

import pytest
from student_fixtures import data_dir, make_config, start_teacher, train_records  # noqa: F401 (fixtures)

from student_worker.train import train


@pytest.fixture(scope="module")
def served(tiny_student, tiny_teacher):
    servers = {"student": start_teacher(tiny_student), "teacher": start_teacher(tiny_teacher)}
    yield servers
    for s in servers.values():
        s.stop()


def _first_step(model, url, data_dir, out, method, full):
    cfg = make_config(model, url, data_dir, out, method=method, max_steps=1, log_every=1, full_logprobs=full,
                      sft_weight=0.0, lr=1e-3)
    assert train(cfg) == 0
    (row,) = train_records(out)
    return row["loss"], row["grad_norm"]


# The gradient's floor: fp16 top-k log-probs (the default wire, 6 bytes an entry) round each bin
# by ~5e-4 of its log-prob, which leaves a gradient of ~1% of a real one (measured: 0.0025 against
# 0.20 on the random Qwen3-VL); fp32 full log-probs leave ~1e-5 of it.
GRAD_FLOOR = {False: 5e-2, True: 1e-3}


_REFERENCE: dict = {}  # (method, full) -> the student's first step against the other model


@pytest.mark.parametrize("role,method,full", [
    ("student", "kd", False), ("student", "jsd", False), ("teacher", "kd", False), ("teacher", "jsd", False),
    ("teacher", "jsd", True),
], ids=["qwen2.5-vl-kd", "qwen2.5-vl-jsd", "qwen3-vl-kd", "qwen3-vl-jsd", "qwen3-vl-jsd-full-fp32"])
def test_a_model_distilled_into_itself_has_no_loss_and_no_gradient(role, method, full, served, tiny_student, tiny_teacher,
                                                                   data_dir, tmp_path):
    model = tiny_student if role == "student" else tiny_teacher
    # the reference: the student against the other model, on the same data (a Qwen2.5-VL teacher
    # cannot score the Qwen3-VL's superset vocabulary, so it is always this direction)
    if (method, full) not in _REFERENCE:
        _REFERENCE[method, full] = _first_step(tiny_student, served["teacher"].url, data_dir, tmp_path / "other", method, full)
    ref_loss, ref_grad = _REFERENCE[method, full]
    loss, grad = _first_step(model, served[role].url, data_dir, tmp_path / "self", method, full)
    assert ref_loss > 1e-3 and ref_grad > 1e-3  # the two models differ: a real loss to compare with
    assert abs(loss) < 1e-3 * ref_loss, (loss, ref_loss)
    assert grad < GRAD_FLOOR[full] * ref_grad, (grad, ref_grad)
