"""The parts of the vLLM rollout engine that need no vLLM: the weights it is given (names and
values of a LoRA student, merged), and the trainer's on-policy check with its truncated
importance weights (student_worker/rollout_engine.py, `onpolicy_gap`)."""

from __future__ import annotations

import math

import pytest
import torch

from models.loading import load_model
from models.sampling import processed_logprobs
from student_worker.metrics import StepTotals
from student_worker.rollout import MicroBatch, SamplingConfig
from student_worker.rollout_engine import onpolicy_gap
from student_worker.student import hf_weights


def test_lora_weights_are_pushed_merged_under_the_base_names(tiny_student):
    from peft import LoraConfig, get_peft_model

    base = load_model(str(tiny_student))
    names = set(base.state_dict())
    model = get_peft_model(load_model(str(tiny_student)), LoraConfig(r=2, lora_alpha=4, target_modules=["q_proj", "v_proj"]))
    with torch.no_grad():
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.5)  # B starts at 0: a merge would change nothing
    pushed = dict(hf_weights(model))
    assert set(pushed) == names
    q = next(n for n in names if n.endswith("q_proj.weight"))
    k = next(n for n in names if n.endswith("k_proj.weight"))
    layer = model.base_model.model.get_submodule(q.removesuffix(".weight"))
    assert torch.allclose(pushed[q], base.state_dict()[q] + layer.get_delta_weight("default"))
    assert not torch.allclose(pushed[q], base.state_dict()[q])  # the adapter's update is in
    assert torch.equal(pushed[k], base.state_dict()[k])  # no adapter there
    assert torch.equal(layer.base_layer.weight, base.state_dict()[q])  # the trainer's base weight untouched


def test_frozen_vision_is_left_out_when_asked(tiny_student):
    model = load_model(str(tiny_student))
    every = [n for n, _ in hf_weights(model)]
    text = [n for n, _ in hf_weights(model, skip_frozen_vision=True)]
    assert any(".visual." in f".{n}" for n in every)
    assert not any(".visual." in f".{n}" for n in text) and len(text) < len(every)


@pytest.mark.parametrize("cap", [0.0, 2.0])
def test_gap_and_truncated_importance_weights(cap):
    """Two prompts: one sampled (engine log-probs off by known amounts), one a reference (no
    engine log-probs, weight 1). The gap is the mean |difference| over the sampled tokens; with a
    cap each sampled token's gradient is scaled by min(q_trainer / q_engine, cap)."""
    torch.manual_seed(0)
    sampling = SamplingConfig(temperature=0.7, suppress_ids=(3,))
    logits = torch.randn(5, 11, requires_grad=True)
    targets = torch.tensor([1, 4, 7, 2, 5])
    mine = processed_logprobs(logits.detach(), targets, sampling.suppress_ids, sampling.temperature)
    offsets = [math.log(4.0), -math.log(4.0), 0.0]  # engine = mine + offset: ratio 1/4, 4 (capped), 1
    engine = [float(mine[i]) + o for i, o in enumerate(offsets)]
    mb = MicroBatch(prompts=[None, None], answers=[[[1, 4, 7]], [[2, 5]]], engine_logprobs=[[engine], None])
    totals = StepTotals()
    onpolicy_gap(mb, logits, targets, sampling, totals, is_cap=cap)
    assert totals.gap_tokens == 3
    assert totals.gap_sum / totals.gap_tokens == pytest.approx(2 * math.log(4.0) / 3, abs=1e-5)
    (logits * torch.arange(1, 56, dtype=torch.float32).reshape(5, 11)).sum().backward()
    scale = logits.grad / torch.arange(1, 56, dtype=torch.float32).reshape(5, 11)
    expected = [0.25, 2.0, 1.0, 1.0, 1.0] if cap else [1.0] * 5
    assert scale[:, 0].tolist() == pytest.approx(expected, rel=1e-5)


def test_engine_choice_and_what_the_config_refuses(tiny_student, tmp_path):
    from student_worker.config import ConfigError, TrainConfig
    from student_worker.rollout_engine import engine_choice

    base = dict(model=str(tiny_student), teacher="http://127.0.0.1:1", data="d.jsonl", out=str(tmp_path))
    cpu = torch.device("cpu")
    assert engine_choice(TrainConfig(**base, rollout_engine="auto").validate(), cpu) == "hf"  # never vllm on the CPU
    assert engine_choice(TrainConfig(**base, rollout_engine="vllm").validate(), cpu) == "vllm"
    assert engine_choice(TrainConfig(**base).validate(), cpu) == "hf"  # the default
    with pytest.raises(ConfigError, match="skd"):
        TrainConfig(**base, method="skd", rollout_engine="vllm").validate()
    with pytest.raises(ConfigError, match="rollout_is_cap"):
        TrainConfig(**base, rollout_is_cap=2.0).validate()
    with pytest.raises(ConfigError, match="vllm_sync_every"):
        TrainConfig(**base, rollout_engine="vllm", vllm_sync_every=0).validate()
