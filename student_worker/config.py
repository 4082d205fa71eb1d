"""The student trainer's one typed config: defaults < checkpoint < preset < YAML file < flags, validated.

Every field is a flag (`lr` -> `--lr`, `max_steps` -> `--max-steps`, booleans as
`--flag/--no-flag`) and a YAML key of the same name. The whole config is written into every
checkpoint (`config.yaml`, with the launch command in its header), and `--resume DIR` starts from
the checkpoint's config, so a resumed run is the same run unless a flag says otherwise.

Optimisation defaults are the paper's (lr 1e-5, cosine schedule, warm-up 0.1 of the steps,
lambda 2.0, 5 epochs); the `sopd` method's selection and anchors are this project's, chosen by
measurement (docs/RESULTS.md): tau is automatic (`student_worker/loss/tau.py`), the positions left out
count at weight 0.1, and labelled records add an SFT term. `--preset paper` is the paper's exact
loss (tau 1.5 nats, nothing else counts, no SFT term).

Precedence, lowest first (`from_args`): defaults < the checkpoint's config (on `--resume`) < a
preset named in the YAML file or the flags < the YAML file < the flags. A resumed run's
checkpoint config already holds what its own preset gave, so only a preset named again applies.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import shlex
import sys
import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from student_worker.loss.divergences import DIVERGENCES
from student_worker.loss.methods import METHODS
from student_worker.loss.objective import NORMALIZE
from student_worker.loss.selection import SELECTIONS as RULES

SELECTIONS = ("auto", *RULES)  # auto: the method's own rule
SELF_TEACHER = "self"  # --teacher self: the student is its own teacher (opsd), in the trainer's process
SCHEDULES = ("cosine", "linear", "constant")
PARALLEL = ("ddp", "fsdp")
EVAL_ANSWERS = ("auto", "reference", "sampled")
ANSWER_FORMATS = ("none", "navigation")
COLLAPSE_GUARD = ("warn", "stop", "off")
REPORT_TO = ("none", "tensorboard", "wandb", "trackio")  # student_worker/tracking.py
ROLLOUT_ENGINES = ("hf", "vllm", "auto")  # student_worker/rollout_engine.py

PRESETS: dict[str, dict] = {
    # The paper's setting exactly: fixed tau on the tempered teacher entropy, only selected
    # positions count, no SFT term; its optimiser (lr 1e-5, cosine, warm-up 0.1, 5 epochs).
    "paper": {"method": "sopd", "temperature": 2.0, "tau": "1.5", "unselected_weight": 0.0, "sft_weight": 0.0,
              "reference_divergence": "jsd", "lr": 1e-5, "schedule": "cosine", "warmup": 0.1, "epochs": 5},
}
"""Named bundles of config values, applied under the YAML file and the flags (`--preset NAME`)."""


DEPRECATED = {
    "allow_tokenizer_superset": "a teacher tokenizer that is a superset of the student's is accepted by default "
                                "now; --strict-tokenizer refuses it",
}
"""Keys (and flags) that are read and ignored, so old config files and checkpoints still load."""


class ConfigError(ValueError):
    """A config value is wrong; the message names the field and says what is allowed."""


def _f(default, help: str = "", **kw):
    """A field with its help text (shown by `--help`); mutable defaults via default_factory."""
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata={"help": help, **kw})
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class TrainConfig:
    # ---- what to train, against whom, on what -------------------------------------------------
    model: str | None = _f(None, "student model folder (Hugging Face format)", metavar="DIR")
    teacher: str | None = _f(None, "teacher address (http://host:port or zenoh:ENDPOINT), or a comma-separated list of them; or local:DIR to load the teacher model folder DIR into this process (no server; each rank its own copy); or self (opsd: the student itself, given the reference answer). Not needed for sft", metavar="ADDR")
    data: str | None = _f(None, "training data: a JSONL file or a folder of JSONL files", metavar="DATA")
    out: str | None = _f(None, "output folder: checkpoints, metrics.jsonl, curves.png", metavar="DIR")
    eval_data: str | None = _f(None, "held-out JSONL: the training divergence on fixed answers to it is logged as eval_loss", metavar="DATA")
    eval_answers: str = _f("auto", "held-out answers: reference | sampled (drawn once from the student at the first eval) | auto (sampled for on-policy methods)", choices=EVAL_ANSWERS)
    eval_every: int = _f(0, "evaluate every N optimizer steps (0 = only before the first and after the last step)")
    eval_max_records: int = _f(64, "at most this many held-out records are evaluated")
    answer_format: str = _f("none", "the task's answer format: navigation (the five-part social-navigation answer) logs action accuracy, macro-F1, Per-cos, Rea-cos and unparseable answers of greedy answers to --eval-data at every evaluation, and lets the collapse guard watch the rollouts' parse rate", choices=ANSWER_FORMATS)

    # ---- method ---------------------------------------------------------------------------------
    method: str = _f("sopd", " | ".join(METHODS), choices=tuple(METHODS))
    temperature: float = _f(2.0, "lambda: both distributions are softmax(z / lambda) inside the divergence")
    preset: str | None = _f(None, "start from a named setting: paper (the paper's exact loss and optimiser); YAML and flags override it", choices=tuple(PRESETS), metavar="NAME")
    tau: str = _f("auto", "entropy threshold for selection=entropy: nats on the tempered teacher, or auto (the split between the teacher's near-deterministic and informative positions, an EMA over micro-batches; logged every step)")
    unselected_weight: float | None = _f(None, "w: weight of the positions the selection leaves out, counted with the same weight in the normaliser (0 = the paper's loss; default: the method's, 0.1 for sopd)")
    sft_weight: float | None = _f(None, "on-policy methods: weight of a cross-entropy term on the reference answers of records that have one (unlabelled records never get it; default: the method's, 1.0 for sopd)")
    collapse_guard: str = _f("warn", "watch the rollouts (repetition, truncation, student NLL): warn when a collapse starts | stop with a checkpoint (exit 4) | off", choices=COLLAPSE_GUARD)
    selection: str = _f("auto", "token selection: auto (the method's own) | all | entropy (H > tau) | quantile (top rho of H) | entropy_or_disagree (H > tau, or the student's top-1 is not the teacher's)", choices=SELECTIONS)
    rho: float = _f(0.5, "fraction of a batch's positions kept by selection=quantile (highest teacher entropy)")
    reference_divergence: str = _f("auto", "the divergence on reference answers in an on-policy batch (--on-policy-fraction < 1): auto (the method's own: forward_kl for sopd, else the method's divergence) | " + " | ".join(DIVERGENCES), choices=("auto", *DIVERGENCES))
    beta: float = _f(0.5, "gkd: beta*KL(T||M) + (1-beta)*KL(S||M), M = beta*T + (1-beta)*S")
    normalize: str = _f("selected", "loss normaliser over the global batch: selected tokens | all answer tokens | sum", choices=NORMALIZE)
    distill_prefix: float = _f(1.0, "the share of each answer, from its start, where the selection may keep positions; later ones count like unselected ones, at w (1 = the whole answer)")
    top_k: int = _f(20, "teacher top-k entries per position (the rest is one tail bucket)")
    full_logprobs: bool = _f(False, "ask the teacher for full log-probs (exact divergence; small vocabularies only)")

    # ---- rollouts -------------------------------------------------------------------------------
    on_policy_fraction: float = _f(1.0, "on-policy methods: the share of records with a reference answer (a label or a teacher's answer) that get the student's own samples; the others are trained on their reference, scored by the teacher (GKD's lmbda, drawn as --on-policy-draw says); unlabelled prompts are always sampled")
    on_policy_draw: str = _f("batch", "how --on-policy-fraction is drawn: batch (each micro-batch, each epoch: its records with a reference all get the student's samples or none do, as TRL's GKD draws lmbda per step; the steps that sample generate their whole batch at once, the others nothing) | record (each record, each epoch: nearly every step generates a few answers)", choices=("batch", "record"))
    samples_per_prompt: int = _f(1, "n: answers sampled per prompt (sent in one teacher request)")
    sample_temperature: float = _f(1.0, "sampling temperature of the student's rollouts")
    top_p: float = _f(1.0, "nucleus sampling of the rollouts (1 = off)")
    max_new_tokens: int = _f(256, "longest sampled answer, in tokens (EOS included)")
    skd_top_k: int = _f(25, "skd: K; a drafted token outside the teacher's top-K at its prefix is replaced by a sample from that top-K (1 = the teacher's greedy answer, vocabulary size = plain on-policy)")
    skd_draft: int = _f(5, "skd: tokens the student drafts between two teacher checks")
    async_rollouts: int = _f(0, "0 | 1: steps the rollouts may run ahead of the weights. 1: the next step's rollouts are generated during this step, with its weights (before its update): one step off-policy, as verl's async mode; a step then costs about max(rollouts, the rest) instead of their sum (in line under FSDP, dropout and skd)")
    rollout_engine: str = _f("hf", "what generates the rollouts: hf (the trainer's model, sopd's decode loop) | vllm (a vLLM engine in this process, one per rank on its device, the trainer's weights pushed into it after optimizer steps; needs vllm: pip install 'sopd[vllm]') | auto (vllm on a CUDA device when vllm is installed and the method is not skd, else hf). The default stays hf until the vllm engine has been measured on a GPU: see docs/DECISIONS.md", choices=ROLLOUT_ENGINES)
    vllm_sync_every: int = _f(1, "vllm: push the trainer's weights into the engine every N optimizer steps (1 = exactly on-policy; N > 1 samples from weights up to N-1 steps old)")
    vllm_gpu_memory_utilization: float = _f(0.3, "vllm: the share of the device's memory the engine takes for its weights and KV cache (on the CPU: of RAM); the trainer needs the rest")
    vllm_max_model_len: int = _f(4096, "vllm: the longest prompt + answer in tokens the engine accepts (sizes its KV cache)")
    vllm_max_num_seqs: int = _f(256, "vllm: sequences the engine decodes at once")
    vllm_dtype: str = _f("auto", "vllm: the engine's dtype: auto (bfloat16 on GPU with --autocast-bf16, else float32, the trainer's forward precision) | float32 | bfloat16 | float16", choices=("auto", "float32", "bfloat16", "float16"))
    rollout_is_cap: float = _f(0.0, "vllm: truncated importance weights on the sampled tokens, min(p_trainer / p_vllm, CAP), as TRL and verl correct for the engine's numerics (bf16); 0 = off")
    pipeline: bool = _f(True, "generate micro-batch i+1's rollouts on a worker thread while micro-batch i is scored by the teacher and trained on (same weights, same samples, same losses; off with --no-pipeline; in line under FSDP, dropout and skd)")

    # ---- optimisation ---------------------------------------------------------------------------
    epochs: int = _f(5, "passes over the training data (ignored when max_steps is set)")
    max_steps: int | None = _f(None, "stop after this many optimizer steps (overrides epochs)")
    batch_size: int = _f(4, "prompts per rank per micro-batch")
    grad_accum: int = _f(1, "micro-batches per optimizer step")
    lr: float = _f(1e-5, "peak learning rate (AdamW)")
    schedule: str = _f("cosine", "learning-rate schedule after warm-up: cosine | linear | constant", choices=SCHEDULES)
    warmup: float = _f(0.1, "warm-up as a fraction of all optimizer steps")
    min_lr_ratio: float = _f(0.0, "floor of the decay, as a fraction of lr")
    weight_decay: float = _f(0.0, "AdamW weight decay")
    adam_betas: list = _f([0.9, 0.999], "AdamW betas")
    adam_eps: float = _f(1e-8, "AdamW epsilon")
    max_grad_norm: float = _f(1.0, "clip the global gradient norm to this (0 = no clipping)")
    seed: int = _f(0, "seed of data order, rollouts and initialisation")

    # ---- model and precision --------------------------------------------------------------------
    device: str = _f("auto", "auto | cpu | cuda (auto = cuda:LOCAL_RANK when available)")
    cpu_threads: int = _f(0, "torch intra-op threads per rank on the CPU (0 = $OMP_NUM_THREADS if set, else the cores split between the local ranks, halved when the teacher is served on this machine (a loopback address), whose `sopd teacher serve` takes the other half, and halved again with --async-rollouts 1, whose rollout thread computes beside the main one)")
    autocast_bf16: bool = _f(True, "bf16 autocast for forward passes on GPU (weights and optimizer stay fp32)")
    gradient_checkpointing: bool = _f(False, "recompute activations in backward (less memory, ~30% slower)")
    freeze_vision: bool = _f(False, "train the language model only; the vision tower stays fixed")
    lora: bool = _f(False, "train LoRA adapters (peft) instead of all weights")
    lora_r: int = _f(16, "LoRA rank")
    lora_alpha: int = _f(32, "LoRA alpha")
    lora_dropout: float = _f(0.0, "LoRA dropout")
    lora_targets: list = _f(["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"], "module names that get LoRA adapters")
    parallel: str = _f("ddp", "multi-process strategy under torchrun: ddp | fsdp (FSDP2 fully_shard, for large students)", choices=PARALLEL)

    # ---- teacher --------------------------------------------------------------------------------
    teacher_timeout: float = _f(60.0, "seconds one try of a teacher request may take, over HTTP or zenoh (a slow try is retried until --teacher-deadline)")
    teacher_deadline: float = _f(300.0, "seconds to keep retrying an unreachable/overloaded teacher before stopping with a checkpoint")
    strict_tokenizer: bool = _f(False, "refuse a teacher tokenizer that is a superset of the student's (by default it is accepted, and the teacher-only ids are never sampled)")
    teacher_token_file: str | None = _f(None, "file holding the teacher's bearer token (HTTP); default $SOPD_TEACHER_TOKEN_FILE, else the token in $SOPD_TEACHER_TOKEN (the file's path is saved in the config, never the token)", metavar="FILE")
    ca_cert: str | None = _f(None, "PEM file of the CA (or self-signed certificate) that an https:// teacher is verified with; default $SSL_CERT_FILE, else the system store", metavar="PEM")
    allow_insecure: bool = _f(False, "send the teacher's bearer token over plain http:// to a host that is not loopback (a trusted network only; prefer https://)")
    teacher_workers: int = _f(8, "concurrent teacher requests per rank (one request per prompt)")
    teacher_store: str | None = _f(None, "a store of the teacher's replies to reference answers (sopd teacher score-store, or sopd teacher label --store-distributions) at this run's temperature and top_k: a reference it holds is trained on without asking the teacher, the live teacher scores the rest (the student's own samples); without --teacher, a method that trains on references only (kd, or --on-policy-fraction 0 on labelled data) needs no teacher at all. A store of another teacher, tokenizer, temperature or k is refused", metavar="DIR")

    # ---- checkpoints and logs -------------------------------------------------------------------
    save_every: int = _f(0, "checkpoint every N optimizer steps (0 = only at the end and on SIGTERM)")
    keep_last: int = _f(2, "checkpoints kept (older ones are deleted; 0 = keep all)")
    resume: str | None = _f(None, "resume from a checkpoint folder, or a run folder (its latest checkpoint that passes its manifest); auto: the run in --out if it has a checkpoint, else start it (what a launcher that restarts jobs passes)", metavar="DIR|auto")
    log_every: int = _f(1, "write a metrics line every N optimizer steps")
    progress: bool = _f(True, "tqdm progress bar on rank 0")
    report_to: list = _f(["none"], "also send every metrics.jsonl row to these trackers (rank 0): none | tensorboard (OUT/tensorboard/RUN_NAME) | wandb | trackio; comma-separated or repeated", choices=REPORT_TO)
    run_name: str | None = _f(None, "the run's name in the trackers; None: the output folder's name", metavar="NAME")

    # ---- checks -----------------------------------------------------------------------------

    def validate(self) -> "TrainConfig":
        """Raise ConfigError naming the first wrong field; returns self."""
        for name in ("model", "data", "out"):
            if not getattr(self, name):
                raise ConfigError(f"{name}: required (--{_flag(name)} or `{name}:` in the YAML file)")
        if self.needs_teacher and not self.teacher and not self.teacher_store:
            raise ConfigError(f"teacher: required for method {self.method!r} (--teacher ADDRESS[,ADDRESS...] or local:DIR, or "
                              "--teacher-store DIR for references scored before); only sft trains without one")
        if self.teacher_store:
            self._check_store()
        if self.teacher == SELF_TEACHER and not (self.method in METHODS and METHODS[self.method].privileged):
            raise ConfigError(f"teacher: self is the student given the reference answer, for --method opsd; with {self.method!r} "
                              "it would see what the student sees and every divergence would be zero")
        if self.teacher == SELF_TEACHER and self.parallel == "fsdp":
            raise ConfigError("teacher: self scores with the student's whole weights; FSDP shards them (use --parallel ddp)")
        for name, spec in _fields().items():
            choices, value = spec.metadata.get("choices"), getattr(self, name)
            for v in (value if isinstance(value, list) else [value]) if choices else ():  # a list field: each entry
                if v not in choices and not (v is None and spec.default is None):
                    raise ConfigError(f"{name}: {v!r} is not one of {' | '.join(choices)}")
        if "none" in self.report_to and len(self.report_to) > 1:
            raise ConfigError(f"report_to: none with trackers ({','.join(self.report_to)}); give either none or trackers")
        if self.run_name is not None and (not self.run_name.strip() or self.run_name in (".", "..") or any(c in self.run_name for c in "/\\")):
            raise ConfigError(f"run_name: {self.run_name!r} must be a non-empty name without / or \\ (it names a folder)")
        positive = ("temperature", "sample_temperature", "lr", "batch_size", "grad_accum", "samples_per_prompt", "max_new_tokens", "epochs", "teacher_timeout", "teacher_deadline", "teacher_workers", "log_every", "skd_top_k", "skd_draft")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.tau_nats is not None and not self.tau_nats >= 0:
            raise ConfigError(f"tau: must be >= 0 nats or auto, got {self.tau!r}")
        for name in ("unselected_weight", "sft_weight"):
            value = getattr(self, name)
            if value is not None and not 0 <= value <= (1 if name == "unselected_weight" else 100):
                raise ConfigError(f"{name}: must be in [0, {1 if name == 'unselected_weight' else 100}], got {value}")
        non_negative = ("top_k", "weight_decay", "max_grad_norm", "save_every", "keep_last", "eval_every", "eval_max_records", "min_lr_ratio")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps <= 0:
            raise ConfigError(f"max_steps: must be > 0, got {self.max_steps}")
        for name in ("rho", "top_p", "distill_prefix"):
            if not 0 < getattr(self, name) <= 1:
                raise ConfigError(f"{name}: must be in (0, 1], got {getattr(self, name)}")
        for name in ("beta", "warmup", "min_lr_ratio", "on_policy_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"{name}: must be in [0, 1], got {getattr(self, name)}")
        if self.rollout_engine == "vllm":
            if self.method == "skd":
                raise ConfigError("rollout_engine: vllm cannot draft skd's answers (the teacher vets them draft by draft, in the "
                                  "trainer's own decode loop); use --rollout-engine hf")
            if self.vllm_sync_every < 1 or self.vllm_max_model_len < 1 or self.vllm_max_num_seqs < 1:
                raise ConfigError("vllm_sync_every, vllm_max_model_len and vllm_max_num_seqs: must be >= 1")
            if not 0 < self.vllm_gpu_memory_utilization <= 1:
                raise ConfigError(f"vllm_gpu_memory_utilization: must be in (0, 1], got {self.vllm_gpu_memory_utilization}")
        if self.rollout_is_cap < 0 or (self.rollout_is_cap and self.rollout_engine == "hf"):
            raise ConfigError(f"rollout_is_cap: {self.rollout_is_cap} must be >= 0, and is for --rollout-engine vllm "
                              "(the hf engine samples from the very weights and numerics the trainer computes with)")
        if self.async_rollouts not in (0, 1):
            raise ConfigError(f"async_rollouts: {self.async_rollouts} is not 0 (on-policy) or 1 (one step ahead)")
        if len(self.adam_betas) != 2 or not all(0 <= b < 1 for b in self.adam_betas):
            raise ConfigError(f"adam_betas: two numbers in [0, 1), got {self.adam_betas}")
        if self.top_k == 0 and not self.full_logprobs and self.needs_teacher:
            raise ConfigError("top_k: 0 gives no distribution to distil from; set top_k > 0 or --full-logprobs")
        if self.lora and self.lora_r <= 0:
            raise ConfigError(f"lora_r: must be > 0 with --lora, got {self.lora_r}")
        if not self.needs_teacher and self.selection not in ("auto", "all"):
            raise ConfigError(f"selection: {self.selection!r} needs teacher entropies; {self.method} has no teacher (use auto)")
        return self

    def _check_store(self) -> None:
        """What --teacher-store can stand in for: the teacher's replies to reference answers, top-k."""
        if not self.needs_teacher:
            raise ConfigError(f"teacher_store: {self.method} has no teacher to stand in for")
        if self.teacher == SELF_TEACHER:
            raise ConfigError("teacher_store: --teacher self scores with the student's current weights, which change every step")
        if self.full_logprobs:
            raise ConfigError("teacher_store: a store holds top-k replies; --full-logprobs asks for the full distribution")
        if not self.teacher and self.on_policy and (self.on_policy_fraction > 0 or self.method == "skd"):
            raise ConfigError("teacher: the student's own samples need a live teacher (--teacher); the store holds replies to "
                              "reference answers only (without --teacher: --on-policy-fraction 0, or --method kd)")

    @property
    def tau_nats(self) -> float | None:
        """tau as a number, None for auto; ConfigError when it is neither."""
        if str(self.tau).strip().lower() == "auto":
            return None
        try:
            return float(self.tau)
        except ValueError:
            raise ConfigError(f"tau: {self.tau!r} is neither a number of nats nor auto") from None

    @property
    def effective_unselected_weight(self) -> float:
        """w, the unselected weight in force: `unselected_weight` when given, else the method's."""
        return self.unselected_weight if self.unselected_weight is not None else METHODS[self.method].unselected_weight

    @property
    def effective_reference_divergence(self) -> str | None:
        """The divergence on reference answers in force (None: the method's divergence)."""
        if self.reference_divergence != "auto":
            return self.reference_divergence
        return METHODS[self.method].reference_divergence if self.needs_teacher else None

    @property
    def effective_sft_weight(self) -> float:
        """The SFT-term weight in force (on-policy methods only): `sft_weight` when given, else the method's."""
        if not self.on_policy:
            return 0.0
        return self.sft_weight if self.sft_weight is not None else METHODS[self.method].sft_weight

    @property
    def effective_run_name(self) -> str:
        """The run's name in the trackers: `run_name` when given, else the output folder's name."""
        return self.run_name or Path(self.out).resolve().name

    @property
    def trackers(self) -> list[str]:
        """`report_to` without none and repeats, in the order given."""
        return [t for t in dict.fromkeys(self.report_to) if t != "none"]

    @property
    def needs_teacher(self) -> bool:
        return METHODS[self.method].needs_teacher if self.method in METHODS else True

    @property
    def on_policy(self) -> bool:
        return METHODS[self.method].on_policy

    # ---- YAML -------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_yaml(self, command: list[str] | None = None) -> str:
        """YAML of every field; the launch command goes into the header as a comment."""
        header = "# sopd student train config\n"
        if command:
            header += "# launched with: " + shlex.join(command) + "\n"
        return header + yaml.safe_dump(self.to_dict(), sort_keys=False)

    def save(self, path: str | Path, command: list[str] | None = None) -> None:
        Path(path).write_text(self.to_yaml(command))

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "config") -> "TrainConfig":
        """Keys as in the YAML file; a `preset` key's values go under the others."""
        data = _coerce_all(data, source)
        return cls(**{**_preset(data.get("preset"), source), **data})

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        return cls.from_dict(_read_yaml(path), source=str(path))


# ---------------------------------------------------------------------------------------------
# Fields, coercion, CLI
# ---------------------------------------------------------------------------------------------


def _fields() -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(TrainConfig)}


def _flag(name: str) -> str:
    return name.replace("_", "-")


def _base_type(name: str):
    """The non-None type of a field annotation: 'int | None' -> int."""
    hint = typing.get_type_hints(TrainConfig)[name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args else hint


def _coerce(name: str, value, source: str):
    """A YAML/CLI value into the field's type, or ConfigError naming the field and the source."""
    typ = _base_type(name)
    if value is None:
        if _fields()[name].default is None:
            return None
        raise ConfigError(f"{source}: {name}: may not be empty")
    try:
        if typ is bool:
            if isinstance(value, bool):
                return value
            if str(value).lower() in ("true", "yes", "1", "on"):
                return True
            if str(value).lower() in ("false", "no", "0", "off"):
                return False
            raise ValueError(value)
        if typ is list:
            if isinstance(value, str):
                value = [value]
            if not isinstance(value, (list, tuple)):
                raise ValueError(value)
            # a repeated flag gives a list of strings, each of them may be comma-separated
            value = [v for item in value for v in (item.split(",") if isinstance(item, str) else [item]) if v != ""]
            default = _fields()[name].default_factory()
            elem = type(default[0]) if default else str
            return [elem(v) for v in value]
        if typ is int and isinstance(value, float) and not value.is_integer():
            raise ValueError(value)
        if typ in (int, float) and isinstance(value, bool):
            raise ValueError(value)
        if typ is float and isinstance(value, str):
            return float(value)  # YAML reads 1e-5 (no dot) as a string
        return typ(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: {name}: expected {typ.__name__}, got {value!r}") from None


def _coerce_all(data: dict, source: str) -> dict:
    known = _fields()
    out = {}
    for key, value in data.items():
        if key in DEPRECATED:
            warnings.warn(f"{source}: {key} is deprecated and has no effect: {DEPRECATED[key]}", stacklevel=2)
            continue
        if key not in known:
            near = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(f"{source}: unknown key {key!r}{hint}")
        out[key] = _coerce(key, value, source)
    return out


def _read_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
    return data


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`--config FILE.yaml` plus one flag per field. Flags default to None (= not given), so
    that only flags actually typed override the YAML file and the checkpoint's config."""
    parser.add_argument("--config", type=Path, help="YAML file of config keys (flags override it)")
    for name, why in DEPRECATED.items():
        parser.add_argument("--" + _flag(name), dest=name, action="store_const", const=True, default=None,
                            help=f"deprecated, no effect: {why}")
    for name, spec in _fields().items():
        typ = _base_type(name)
        default = spec.default if spec.default is not dataclasses.MISSING else spec.default_factory()
        # argparse %-formats help text: a literal % (like "~30% slower") must be doubled
        help_text = f"{spec.metadata['help'].replace('%', '%%')} (default: {default})"
        flag = "--" + _flag(name)
        if typ is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif typ is list:  # repeated, the values add up: --report-to tensorboard --report-to wandb
            parser.add_argument(flag, dest=name, action="append", default=None, metavar="A,B,...", help=help_text)
        else:
            choices = spec.metadata.get("choices")
            metavar = spec.metadata.get("metavar") or (None if choices else typ.__name__.upper())
            parser.add_argument(flag, dest=name, default=None, metavar=metavar, help=help_text, choices=choices)


def from_args(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """Build the config: `base` (a checkpoint's) or defaults, then a named preset, then --config, then flags."""
    data = base.to_dict() if base is not None else {}
    yaml_data = _coerce_all(_read_yaml(args.config), str(args.config)) if getattr(args, "config", None) else {}
    flags = {name: getattr(args, name) for name in [*DEPRECATED, *_fields()] if getattr(args, name, None) is not None}
    flags = _coerce_all(flags, "command line")
    # A preset named now goes under the YAML file and the flags; a resumed run's checkpoint config
    # already holds the values its preset gave (and the flags that overrode them).
    preset = flags.get("preset") or yaml_data.get("preset")
    data.update(_preset(preset, "preset"))
    data.update(yaml_data)
    data.update(flags)
    return TrainConfig(**data)


def _preset(name: str | None, source: str) -> dict:
    if name is None:
        return {}
    if name not in PRESETS:
        raise ConfigError(f"{source}: preset {name!r} is not one of {' | '.join(PRESETS)}")
    return _coerce_all(PRESETS[name], f"preset {name}")


def launch_command() -> list[str]:
    return [Path(sys.argv[0]).name, *sys.argv[1:]]
