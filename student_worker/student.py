"""The student model: load it for training (fp32, frozen parts, checkpointing, LoRA), wrap it for
DDP or FSDP2, its optimizer and LR schedule, the calls a step makes on them (no_sync, clip), and
its weights under their Hugging Face names (what vLLM gets, what a merged export holds)."""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from pathlib import Path

import torch

from models.sampling import eos_ids
from student_worker.config import ConfigError, TrainConfig
from student_worker.distributed import DistInfo


LOOPBACK = ("127.0.0.1", "localhost", "::1")


def set_cpu_threads(cfg: TrainConfig) -> int:
    """Set the trainer's torch intra-op threads on the CPU (`--cpu-threads`, `models.loading.cpu_threads`);
    returns the count before. The local ranks (torchrun's LOCAL_WORLD_SIZE) split the cores; with
    the teacher served on this machine a rank keeps half (two OpenMP teams as wide as the machine
    ran 2-3x slower), and with --async-rollouts 1 half again, for the rollout thread that computes
    beside the main one (on 2 cores, 2 threads each made vs_trl's async step 0.58 s against 0.52)."""
    from urllib.parse import urlsplit

    from models.loading import cpu_threads

    served_here = any(urlsplit(a.strip()).hostname in LOOPBACK for a in (cfg.teacher or "").split(",") if a.strip().startswith("http"))
    before = torch.get_num_threads()
    share = int(os.environ.get("LOCAL_WORLD_SIZE", 1)) * (2 if served_here else 1) * (2 if cfg.async_rollouts else 1)
    torch.set_num_threads(cpu_threads(cfg.cpu_threads, share=share))
    return before


def load_student(cfg: TrainConfig, ckpt: Path | None, device: torch.device):
    """The student in train mode: from `cfg.model`, or the checkpoint's weights when resuming
    (a LoRA run loads the base from `cfg.model` and the adapter from the checkpoint)."""
    from models.loading import load_model

    weights = ckpt / "model" if (ckpt is not None and not cfg.lora) else cfg.model
    model = load_model(str(weights), dtype="float32", device=str(device))  # fp32 master weights
    if cfg.freeze_vision:
        for name, p in model.named_parameters():
            if ".visual." in f".{name}":
                p.requires_grad_(False)
    if cfg.gradient_checkpointing:
        # Non-reentrant: works with DDP, frozen inputs and LoRA without enable_input_require_grads.
        kwargs = {"use_reentrant": False}
        if hasattr(model, "activation_checkpointing_enable"):  # transformers >= 5.2x
            model.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs)
        else:
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs)
    if cfg.lora:
        from peft import LoraConfig, PeftModel, get_peft_model

        if ckpt is not None:
            model = PeftModel.from_pretrained(model, str(ckpt / "model"), is_trainable=True)
        else:
            model = get_peft_model(model, LoraConfig(r=cfg.lora_r, lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout,
                                                     target_modules=list(cfg.lora_targets)))
    return model.train()


def wrap_student(model, cfg: TrainConfig, dist: DistInfo, *, fsdp: bool, has_text_only_records: bool):
    """DDP (or FSDP2, in place) around the student; the plain model in one process."""
    if not dist.is_distributed:
        return model
    if fsdp:
        from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

        mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) \
            if dist.device.type == "cuda" and cfg.autocast_bf16 else MixedPrecisionPolicy()
        # One FSDP unit per transformer block (text and vision), then the root for the rest
        # (embeddings, tied head, norms): a block's weights are gathered only while it runs.
        for name, module in model.named_modules():
            if name.endswith(("layers", "blocks")) and isinstance(module, torch.nn.ModuleList):
                for block in module:
                    fully_shard(block, mp_policy=mp)
        fully_shard(model, mp_policy=mp)
        # FSDP picks its root at the first forward; generation calls the vision blocks before
        # any forward of the root (get_image_features), so fix the root now.
        model._get_fsdp_state()._lazy_init()
        return model
    from torch.nn.parallel import DistributedDataParallel as DDP

    # A batch without images leaves the vision tower without gradients: DDP must look for that.
    has_vision = any(p.requires_grad for n, p in model.named_parameters() if "visual" in n)
    unused = has_vision and has_text_only_records
    ids = [dist.device.index] if dist.device.type == "cuda" else None
    return DDP(model, device_ids=ids, find_unused_parameters=unused)


def eos_and_pad(model, tokenizer) -> tuple[tuple[int, ...], int]:
    """(EOS ids, pad id) of the student's generation: the generation config's EOS ids (Qwen:
    <|im_end|>, <|endoftext|>) with the tokenizer's first; the tokenizer's pad, else the first EOS.
    Rollouts, held-out answers and `sopd eval` all take them from here."""
    ids = eos_ids(model, tokenizer)  # (models/sampling.py: the teacher's generate reads the same)
    if not ids:
        raise ConfigError("model: neither the generation config nor the tokenizer names an EOS token")
    pad = tokenizer.pad_token_id
    return tuple(ids), int(pad if pad is not None else ids[0])


def no_sync(model):
    """No gradient all-reduce in this backward (every micro-batch but the last of a step)."""
    if hasattr(model, "no_sync"):  # DDP
        return model.no_sync()
    if hasattr(model, "set_requires_gradient_sync"):  # FSDP2

        @contextlib.contextmanager
        def ctx():
            model.set_requires_gradient_sync(False)
            try:
                yield
            finally:
                model.set_requires_gradient_sync(True)

        return ctx()
    return contextlib.nullcontext()


def clip_grad_norm(params, max_norm: float) -> float:
    """Clip (when max_norm > 0) and return the global gradient norm before clipping."""
    grads = [p for p in params if p.grad is not None]
    if not grads:
        return 0.0
    norm = torch.nn.utils.clip_grad_norm_(grads, max_norm if max_norm > 0 else float("inf"))
    if hasattr(norm, "full_tensor"):  # FSDP2: a DTensor
        norm = norm.full_tensor()
    return float(norm)


def build_optimizer(params, cfg: TrainConfig, total_steps: int):
    """AdamW over the trainable parameters and its schedule (`lr_factor` per optimizer step)."""
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=tuple(cfg.adam_betas), eps=cfg.adam_eps,
                                  weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total_steps, cfg.warmup, cfg.schedule, cfg.min_lr_ratio))
    return optimizer, scheduler


def lr_factor(step: int, total: int, warmup: float, schedule: str, min_ratio: float) -> float:
    """Multiplier of the peak lr for optimizer step `step` (0-based): linear warm-up over
    ceil(warmup * total) steps (the first step already gets lr / warm-up steps), then decay."""
    n_warm = math.ceil(warmup * total)
    if step < n_warm:
        return (step + 1) / n_warm
    if schedule == "constant":
        return 1.0
    progress = (step - n_warm) / max(1, total - n_warm)
    shape = 0.5 * (1 + math.cos(math.pi * progress)) if schedule == "cosine" else 1 - progress
    return min_ratio + (1 - min_ratio) * shape


@contextlib.contextmanager
def unsharded(model):
    """FSDP2: gather the root's own weights (embeddings, head, vision patch embedding) for
    generation, which calls some of them outside `model.forward` (e.g. `get_image_features`),
    where FSDP's hooks do not reach. The blocks still gather themselves as they run."""
    model.unshard()
    try:
        yield
    finally:
        model.reshard()


def _lora_deltas(hf) -> dict[str, torch.Tensor]:
    """A PEFT model's adapter updates (B A * scale, every active adapter), by the state-dict name
    of the base weight each one adds to. Computed beside the base weights, never merged into them:
    a merge and unmerge per sync would leave float drift in weights that must stay frozen."""
    deltas = {}
    for name, module in hf.named_modules():
        if hasattr(module, "get_delta_weight") and hasattr(module, "base_layer"):
            active = [a for a in module.active_adapters if a in getattr(module, "lora_A", {})]
            if active:
                deltas[f"{name}.base_layer.weight"] = sum(module.get_delta_weight(a) for a in active)
    return deltas


def hf_weights(hf, *, skip_frozen_vision: bool = False) -> Iterator[tuple[str, torch.Tensor]]:
    """The model's weights under the names of its Hugging Face checkpoint, one tensor at a time:
    a PEFT model's base weights with its adapters' updates added, FSDP's shards gathered
    (`full_tensor`). skip_frozen_vision: leave out the vision tower's (they never change)."""
    peft = hasattr(hf, "peft_config")
    deltas = _lora_deltas(hf) if peft else {}
    for name, tensor in hf.state_dict().items():
        if peft:
            if "lora_" in name or ".modules_to_save." in name:
                continue
            if name in deltas:
                tensor = tensor + deltas[name]
            name = name.removeprefix("base_model.model.").replace(".base_layer.", ".")
        if skip_frozen_vision and ".visual." in f".{name}":
            continue
        if hasattr(tensor, "full_tensor"):  # an FSDP2 DTensor shard: every rank gathers it
            tensor = tensor.full_tensor()
        yield name, tensor.detach()
