"""The rollouts' generation engine (`--rollout-engine`): `hf`, the trainer's own model through
models/decode.py, or `vllm`, a vLLM engine in the trainer's process (one per rank, on the rank's
device: TRL's colocate mode) whose weights are the trainer's, pushed in after optimizer steps.

With vllm the answers are exactly on-policy only when the engine holds the weights the trainer
holds; `sync` pushes them after every `--vllm-sync-every` optimizer steps (and once at start, so a
resumed run or a LoRA student samples from the weights it trains). What the trainer checks every
step is the gap between vLLM's log-prob of each sampled token and its own recomputation from the
training forward (`rollout_logprob_gap`): ~1e-6 in fp32 on the CPU right after a sync, and not
zero in bf16 on a GPU, which `--rollout-is-cap` corrects for.

Weights pushed: the unwrapped Hugging Face model's state dict under its own names. LoRA: each
base weight plus its adapter's update (B A scaled), under the base names; the trainer's own
weights are never merged and unmerged (that would leave float drift in frozen weights). FSDP: each
tensor gathered in turn (every rank gathers, each pushes into its own engine). A frozen vision
tower is pushed once, at start, and then left alone.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch

from models import vllm_engine
from models.sampling import mix_seed, processed_logprobs
from student_worker.rollout import MicroBatch, SamplingConfig, StudentPrompt, generate, load_image
from student_worker.student import hf_weights

@dataclass
class Rollouts:
    """Answers per prompt (token lists), and the engine's log-prob of each answer token (vllm only)."""

    answers: list[list[list[int]]]
    logprobs: list[list[list[float]]] | None = None


class HFEngine:
    """The trainer's model generates its own rollouts: nothing to sync, always on-policy."""

    name = "hf"

    def generate(self, hf, prompts: Sequence[StudentPrompt], sampling: SamplingConfig, seeds: Sequence[int]) -> Rollouts:
        return Rollouts(generate(hf, prompts, sampling, seeds))

    def sync(self, hf, step: int) -> float | None:
        return None

    def close(self) -> None:
        pass


def sample_seed(seed: int, j: int) -> int:
    """The vLLM request seed of sample j of the prompt whose rollout seed is `seed`."""
    return mix_seed(seed, j, 0x766C6C6D) % (2**63)


class VllmEngine:
    """A vLLM engine on the student's starting folder, its weights following the trainer's."""

    name = "vllm"

    def __init__(self, model_dir: str, settings: vllm_engine.VllmSettings, *, hf, processor, sampling: SamplingConfig,
                 seed: int, device: torch.device, sync_every: int = 1, frozen_vision: bool = False):
        tokenizer = getattr(processor, "tokenizer", processor)
        self.image_processor = getattr(processor, "image_processor", None)  # vLLM resizes differently: resize first
        self.image_token_id = tokenizer.convert_tokens_to_ids("<|image_pad|>") if self.image_processor is not None else None
        rows = hf.get_output_embeddings().weight.shape[0]
        self.allowed = vllm_engine.allowed_ids(rows, sampling.suppress_ids)
        self.sync_every, self.frozen_vision = sync_every, frozen_vision
        self.llm = vllm_engine.load_llm(model_dir, settings, seed=seed, max_images=4 if self.image_token_id is not None else 0,
                                        device=device)
        self.synced_ms: float | None = None
        self._push(hf, skip_frozen_vision=False)  # the weights it starts from: a checkpoint's on resume, LoRA's merged

    def generate(self, hf, prompts: Sequence[StudentPrompt], sampling: SamplingConfig, seeds: Sequence[int]) -> Rollouts:
        requests, params = [], []
        for prompt, seed in zip(prompts, seeds):
            images = [load_image(b) for b in prompt.image_bytes]
            request = vllm_engine.vllm_prompt(prompt.input_ids.tolist(), images, self.image_token_id, self.image_processor)
            for j in range(sampling.n):
                requests.append(request)
                params.append(vllm_engine.sampling_params(
                    seed=sample_seed(seed, j), temperature=sampling.temperature, top_p=sampling.top_p,
                    max_tokens=sampling.max_new_tokens, eos_ids=sampling.eos_ids, allowed_ids=self.allowed))
        samples = vllm_engine.generate(self.llm, requests, params)
        answers, logprobs = [], []
        for b, prompt in enumerate(prompts):
            mine = samples[b * sampling.n : (b + 1) * sampling.n]
            expected = prompt.input_ids.tolist()
            for s in mine:
                if s.prompt_ids != expected:
                    raise vllm_engine.PromptMismatch(
                        f"record {prompt.index}: vLLM expanded the prompt to {len(s.prompt_ids)} tokens, the student's "
                        f"processor to {len(expected)}: the trainer would train on a prompt vLLM did not see")
            answers.append([s.token_ids for s in mine])
            logprobs.append([s.logprobs for s in mine])
        return Rollouts(answers, logprobs)

    def sync(self, hf, step: int) -> float | None:
        """After optimizer step `step` (1-based): push the weights when it is a sync step; the
        push's milliseconds, else None."""
        if step % self.sync_every:
            return None
        return self._push(hf, skip_frozen_vision=self.frozen_vision)

    def _push(self, hf, *, skip_frozen_vision: bool) -> float:
        t0 = time.perf_counter()
        with torch.no_grad():
            vllm_engine.sync_weights(self.llm, hf_weights(hf, skip_frozen_vision=skip_frozen_vision))
        self.synced_ms = (time.perf_counter() - t0) * 1e3
        return self.synced_ms

    def close(self) -> None:
        """Free the engine now (its memory, its KV cache): vLLM's memory check counts this whole
        process, so a second engine here would not fit beside it."""
        import gc

        self.llm = None
        gc.collect()


def onpolicy_gap(mb: MicroBatch, logits: torch.Tensor, targets: torch.Tensor, sampling: SamplingConfig, totals, *,
                 is_cap: float = 0.0) -> None:
    """The on-policy check of an engine with weights of its own (vllm), on one micro-batch's
    training forward: |log q_engine(y_i) - log q_trainer(y_i)| of every sampled token, under the
    sampling distribution, summed into `totals` (`gap_sum`, `gap_tokens`). is_cap
    (--rollout-is-cap): each sampled token's gradient is weighted by the truncated ratio
    min(q_trainer / q_engine, cap) (the reported loss stays the unweighted one)."""
    sampled, engine = [], []
    start = 0
    for answers, lps in zip(mb.answers, mb.engine_logprobs):
        for j, a in enumerate(answers):
            if lps is not None:
                sampled.append(torch.arange(start, start + len(a)))
                engine.extend(lps[j])
            start += len(a)
    if not sampled:
        return
    rows = torch.cat(sampled).to(logits.device)
    with torch.no_grad():
        mine = processed_logprobs(logits.detach()[rows], targets[rows], sampling.suppress_ids, sampling.temperature, sampling.top_p)
    theirs = torch.tensor(engine, dtype=mine.dtype, device=mine.device)
    totals.gap_sum += float((mine - theirs).abs().sum())
    totals.gap_tokens += int(rows.numel())
    if is_cap and logits.requires_grad:
        weight = torch.ones(logits.shape[0], 1, dtype=logits.dtype, device=logits.device)
        weight[rows, 0] = torch.exp(mine - theirs).clamp(max=is_cap).to(logits.dtype)
        logits.register_hook(lambda grad: grad * weight)


def engine_choice(cfg, device: torch.device) -> str:
    """`--rollout-engine` resolved: auto is vllm on a CUDA device with vllm installed (the method
    not skd, whose drafts the teacher vets in the trainer's own loop), else hf. Not vllm on the
    CPU: at the tiny presets sopd's loop is the faster one, and vLLM's start-up takes 40-80 s."""
    if cfg.rollout_engine != "auto":
        return cfg.rollout_engine
    return "vllm" if device.type == "cuda" and cfg.method != "skd" and vllm_engine.available() else "hf"


def build_engine(cfg, *, hf, processor, sampling: SamplingConfig, device: torch.device):
    """The run's engine (`cfg.rollout_engine`), its vLLM settings from the config's `vllm_*` fields."""
    if engine_choice(cfg, device) == "hf":
        return HFEngine()
    dtype = cfg.vllm_dtype
    if dtype == "auto":  # the precision the trainer's forward computes in
        dtype = "bfloat16" if device.type == "cuda" and cfg.autocast_bf16 else "float32"
    settings = vllm_engine.VllmSettings(gpu_memory_utilization=cfg.vllm_gpu_memory_utilization,
                                        max_model_len=cfg.vllm_max_model_len, max_num_seqs=cfg.vllm_max_num_seqs, dtype=dtype)
    return VllmEngine(cfg.model, settings, hf=hf, processor=processor, sampling=sampling, seed=cfg.seed, device=device,
                      sync_every=cfg.vllm_sync_every, frozen_vision=cfg.freeze_vision and not cfg.lora)
