"""TrainConfig: the paper's defaults, YAML round trip, flag precedence, validation, LR schedule."""

from __future__ import annotations

import argparse

import pytest

from student_worker.config import ConfigError, TrainConfig, add_arguments, from_args
from student_worker.teacher import parse_teacher_address
from student_worker.student import lr_factor

REQUIRED = dict(model="m", teacher="http://t:8000", data="d.jsonl", out="o")


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_are_the_papers_optimiser_with_the_measured_sopd_anchors():
    c = TrainConfig(**REQUIRED).validate()
    assert (c.lr, c.schedule, c.warmup, c.temperature, c.epochs, c.method) == (1e-5, "cosine", 0.1, 2.0, 5, "sopd")
    assert c.normalize == "selected" and c.on_policy
    # the selection and anchors chosen on the corridor probe (docs/RESULTS.md)
    assert (c.tau_nats, c.effective_unselected_weight, c.effective_sft_weight, c.collapse_guard) == (None, 0.1, 1.0, "warn")
    # the baselines stay pure: no anchor unless asked for
    jsd = TrainConfig(**REQUIRED, method="jsd").validate()
    assert (jsd.effective_unselected_weight, jsd.effective_sft_weight) == (0.0, 0.0)
    assert TrainConfig(**REQUIRED, method="kd", sft_weight=1.0).effective_sft_weight == 0.0  # off-policy: no anchor


def test_preset_paper_is_the_papers_exact_loss_under_yaml_and_flags(tmp_path):
    c = from_args(_parse([*_required_flags(), "--preset", "paper"])).validate()
    assert (c.tau_nats, c.effective_unselected_weight, c.effective_sft_weight, c.lr, c.warmup, c.epochs) == (1.5, 0.0, 0.0, 1e-5, 0.1, 5)
    (tmp_path / "c.yaml").write_text("preset: paper\nlr: 1e-3\n")
    c = from_args(_parse([*_required_flags(), "--config", str(tmp_path / "c.yaml"), "--tau", "0.7"])).validate()
    assert (c.tau_nats, c.lr, c.effective_unselected_weight) == (0.7, 1e-3, 0.0)
    with pytest.raises(SystemExit):  # argparse names the choices
        _parse([*_required_flags(), "--preset", "papr"])
    with pytest.raises(ConfigError, match="preset 'nope'"):
        TrainConfig.from_dict({**REQUIRED, "preset": "nope"})


def test_a_resumed_run_keeps_the_flags_its_preset_was_overridden_with():
    first = from_args(_parse([*_required_flags(), "--preset", "paper", "--lr", "1e-3"])).validate()
    again = from_args(_parse([]), base=first).validate()
    assert (again.lr, again.tau_nats) == (1e-3, 1.5)


@pytest.mark.parametrize("tau,error", [("bad", "neither a number"), ("-1", ">= 0")])
def test_tau_is_nats_or_auto(tau, error):
    with pytest.raises(ConfigError, match=error):
        TrainConfig(**REQUIRED, tau=tau).validate()
    assert TrainConfig(**REQUIRED, tau="AUTO").validate().tau_nats is None


def _required_flags() -> list[str]:
    return ["--model", "m", "--teacher", "http://t:8000", "--data", "d.jsonl", "--out", "o"]


def test_yaml_round_trip_with_launch_command(tmp_path):
    c = TrainConfig(**REQUIRED, method="gkd", beta=0.9, lora=True, lora_targets=["q_proj"], max_steps=7, adam_betas=[0.8, 0.95])
    path = tmp_path / "c.yaml"
    c.save(path, command=["sopd", "student", "train", "--method", "gkd"])
    text = path.read_text()
    assert text.startswith("# sopd student train config\n# launched with: sopd student train --method gkd\n")
    assert TrainConfig.load(path) == c


def test_flags_override_yaml_override_defaults(tmp_path):
    (tmp_path / "c.yaml").write_text("model: from-yaml\nlr: 1e-4\nbatch_size: 3\nlora: true\nteacher: http://a:1,http://b:2\n")
    args = _parse(["--config", str(tmp_path / "c.yaml"), "--lr", "3e-4", "--no-lora", "--data", "x.jsonl", "--out", "o",
                   "--lora-targets", "q_proj,v_proj"])
    c = from_args(args).validate()
    assert c.model == "from-yaml" and c.batch_size == 3  # YAML over defaults
    assert c.lr == 3e-4 and c.lora is False  # flags over YAML
    assert c.lora_targets == ["q_proj", "v_proj"]
    assert parse_teacher_address(c.teacher) == ("client", ["http://a:1", "http://b:2"])  # the one address parser
    assert c.epochs == 5  # untouched default


def test_report_to_comma_separated_or_repeated_from_flags_yaml_and_a_checkpoint(tmp_path):
    c = TrainConfig(**{**REQUIRED, "out": "runs/exp7/"}).validate()
    assert (c.report_to, c.trackers, c.effective_run_name) == (["none"], [], "exp7")  # the output folder's name
    c = from_args(_parse([*_required_flags(), "--report-to", "tensorboard,wandb", "--report-to", "trackio",
                          "--run-name", "lr-sweep-3"])).validate()
    assert (c.trackers, c.effective_run_name) == (["tensorboard", "wandb", "trackio"], "lr-sweep-3")
    again = from_args(_parse([]), base=TrainConfig.from_dict(c.to_dict())).validate()  # what --resume starts from
    assert (again.report_to, again.run_name) == (["tensorboard", "wandb", "trackio"], "lr-sweep-3")
    (tmp_path / "c.yaml").write_text("report_to: tensorboard\n")
    assert from_args(_parse([*_required_flags(), "--config", str(tmp_path / "c.yaml")])).validate().trackers == ["tensorboard"]
    # every list flag adds up when repeated
    assert from_args(_parse([*_required_flags(), "--lora-targets", "q_proj", "--lora-targets", "v_proj,o_proj"])).lora_targets == ["q_proj", "v_proj", "o_proj"]


def test_flags_override_a_base_config():
    base = TrainConfig(**REQUIRED, max_steps=10, seed=3)
    c = from_args(_parse(["--max-steps", "20"]), base)
    assert (c.max_steps, c.seed, c.model) == (20, 3, "m")


@pytest.mark.parametrize(
    "yaml_text, message",
    [
        ("lerning_rate: 1\n", "unknown key 'lerning_rate'"),
        ("tua: 2.0\n", "did you mean 'tau'"),
        ("batch_size: two\n", "batch_size: expected int, got 'two'"),
        ("batch_size: 2.5\n", "batch_size: expected int"),
        ("lora: maybe\n", "lora: expected bool"),
        ("- a\n- b\n", "expected a mapping"),
        ("a: [\n", "not valid YAML"),
    ],
)
def test_bad_yaml(tmp_path, yaml_text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml_text)
    with pytest.raises(ConfigError, match=message):
        TrainConfig.load(path)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(model=None), "model: required"),
        (dict(teacher=None), "teacher: required for method 'sopd'"),
        (dict(method="ppo"), "method: 'ppo' is not one of"),
        (dict(rho=0.0), r"rho: must be in \(0, 1\]"),
        (dict(top_p=1.5), "top_p"),
        (dict(beta=1.5), r"beta: must be in \[0, 1\]"),
        (dict(lr=0.0), "lr: must be > 0"),
        (dict(batch_size=0), "batch_size: must be > 0"),
        (dict(max_steps=0), "max_steps: must be > 0"),
        (dict(tau=-1.0), "tau: must be >= 0"),
        (dict(top_k=0), "top_k: 0 gives no distribution"),
        (dict(adam_betas=[0.9]), "adam_betas"),
        (dict(method="sft", teacher=None, selection="entropy"), "sft has no teacher"),
        (dict(report_to=["tensorboard", "mlflow"]), "report_to: 'mlflow' is not one of none | tensorboard | wandb | trackio"),
        (dict(report_to=["none", "wandb"]), "report_to: none with trackers"),
        (dict(run_name="a/b"), "run_name: 'a/b' must be a non-empty name"),
        (dict(run_name=" "), "run_name: ' ' must be a non-empty name"),
        (dict(async_rollouts=2), r"async_rollouts: 2 is not 0 \(on-policy\) or 1"),
    ],
)
def test_validation_names_the_field(overrides, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**{**REQUIRED, **overrides}).validate()


def test_sft_needs_no_teacher():
    TrainConfig(**{**REQUIRED, "teacher": None, "method": "sft"}).validate()


def test_lr_schedule_warmup_then_cosine():
    total = 100
    f = [lr_factor(s, total, 0.1, "cosine", 0.0) for s in range(total)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)  # 10 warm-up steps, none at lr 0
    assert f[10] == pytest.approx(1.0)
    assert f[55] == pytest.approx(0.5)  # half-way through the decay
    assert all(a >= b for a, b in zip(f[10:], f[11:])) and f[-1] < 0.001
    assert lr_factor(99, total, 0.1, "cosine", 0.1) == pytest.approx(0.1, abs=1e-3)  # floor
    assert lr_factor(55, total, 0.1, "linear", 0.0) == pytest.approx(0.5)
    assert lr_factor(90, total, 0.1, "constant", 0.0) == 1.0
    assert lr_factor(0, 10, 0.0, "cosine", 0.0) == 1.0  # no warm-up


def test_the_old_superset_flag_and_key_are_accepted_and_ignored(tmp_path):
    """A superset is accepted by default now: `--allow-tokenizer-superset` and the key in old
    config files and checkpoints still load, with a deprecation warning, and change nothing."""
    with pytest.warns(UserWarning, match="allow_tokenizer_superset is deprecated"):
        c = from_args(_parse(["--allow-tokenizer-superset"]), TrainConfig(**REQUIRED))
    assert c == TrainConfig(**REQUIRED) and not c.strict_tokenizer
    (tmp_path / "old.yaml").write_text("model: m\nallow_tokenizer_superset: true\n")
    with pytest.warns(UserWarning, match="--strict-tokenizer refuses it"):
        assert TrainConfig.load(tmp_path / "old.yaml") == TrainConfig(model="m")
    assert from_args(_parse(["--strict-tokenizer"]), TrainConfig(**REQUIRED)).strict_tokenizer



def test_every_flag_help_renders_as_written():
    """argparse %-formats help: a literal % in a field's help must reach the screen as written
    (once it printed the whole argparse action instead of "~30% slower")."""
    parser = argparse.ArgumentParser(prog="t")
    add_arguments(parser)
    shown = parser.format_help()
    assert "option_strings" not in shown and "~30% slower" in " ".join(shown.split())


def test_cpu_threads_split_the_cores_with_local_ranks_and_a_teacher_served_here(monkeypatch):
    """The trainer's default thread count: all the cores, halved for a teacher on a loopback
    address (`sopd teacher serve` takes the other half), split between torchrun's local ranks;
    --cpu-threads and OMP_NUM_THREADS win; the count before is handed back for cleanup."""
    import os

    import torch

    from models.loading import cpu_threads
    from student_worker.student import set_cpu_threads

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert [cpu_threads(0), cpu_threads(0, share=2), cpu_threads(3, share=2), cpu_threads(0, share=16)] == [8, 4, 3, 1]
    start = torch.get_num_threads()
    try:
        got = {}
        for name, teacher, ranks, ahead in [("remote", "http://t:8000", "1", 0), ("here", "http://t:8000,http://127.0.0.1:8001", "1", 0),
                                            ("here-2-ranks", "http://localhost:8000", "2", 0), ("local", "local:/models/t", "1", 0),
                                            ("local-async", "local:/models/t", "1", 1), ("here-async", "http://127.0.0.1:8000", "1", 1)]:
            monkeypatch.setenv("LOCAL_WORLD_SIZE", ranks)
            before = torch.get_num_threads()
            assert set_cpu_threads(TrainConfig(**{**REQUIRED, "teacher": teacher, "async_rollouts": ahead})) == before
            got[name] = torch.get_num_threads()
        # --async-rollouts 1: the rollout thread computes beside the main one, so each gets half
        assert got == {"remote": 8, "here": 4, "here-2-ranks": 2, "local": 8, "local-async": 4, "here-async": 2}
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        set_cpu_threads(TrainConfig(**REQUIRED))
        assert torch.get_num_threads() == 1
        set_cpu_threads(TrainConfig(**REQUIRED, cpu_threads=3))
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(start)


@pytest.mark.parametrize("method, fsdp, said", [("skd", False, "skd's rollouts wait on the teacher"),
                                                ("sopd", True, "FSDP gathers the weights"), ("sopd", False, None)])
def test_async_rollouts_run_in_line_where_they_cannot_run_ahead_and_say_why(method, fsdp, said):
    import torch

    from student_worker.pipeline import RolloutAhead

    told = []
    ahead = RolloutAhead.for_run(TrainConfig(**{**REQUIRED, "method": method, "async_rollouts": 1}), torch.nn.Linear(2, 2),
                                 fsdp=fsdp, say=told.append)
    try:
        assert ahead.async_rollouts is (said is None) and ahead.pipeline is (said is None)
        assert told == ([] if said is None else [told[0]]) and (said is None or told[0].startswith(
            "--pipeline and --async-rollouts 1: the rollouts run in line with the loss: " + said))
    finally:
        ahead.close()
