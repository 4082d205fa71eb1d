"""The `--vllm-*` flags of the commands that run a vLLM engine on their own (`sopd teacher label
--engine vllm`, `sopd student serve --engine vllm`), read into `models.vllm_engine.VllmSettings`.

The engine has the process to itself there (the trainer's flags, student_worker/config.py, leave
room for the trainer), so the memory share defaults to vLLM's own 0.9 on a GPU; on the CPU it is
the share of RAM, and vLLM refuses 0.9 of a machine's RAM, so 0.2.
"""

from __future__ import annotations

import argparse

from models.vllm_engine import VllmSettings

DTYPES = ("auto", "float32", "bfloat16", "float16")


def add_flags(parser: argparse.ArgumentParser) -> None:
    defaults = VllmSettings()
    g = parser.add_argument_group("vLLM engine (--engine vllm)")
    g.add_argument("--vllm-gpu-memory-utilization", type=float, default=None, metavar="SHARE",
                   help="share of the device's memory for the engine's weights and KV cache (default 0.9 on a GPU; on the CPU "
                        "the share of RAM, default 0.2)")
    g.add_argument("--vllm-max-model-len", type=int, default=defaults.max_model_len, metavar="TOKENS",
                   help=f"longest prompt + answer the engine accepts (sizes its KV cache; default {defaults.max_model_len})")
    g.add_argument("--vllm-max-num-seqs", type=int, default=defaults.max_num_seqs, metavar="N",
                   help=f"sequences the engine decodes at once (default {defaults.max_num_seqs})")
    g.add_argument("--vllm-dtype", default=defaults.dtype, choices=DTYPES, help="the engine's dtype (default auto: the checkpoint's)")


def settings_from(args: argparse.Namespace) -> VllmSettings:
    """The flags as settings; ValueError naming the flag when one is out of range."""
    import torch

    share = args.vllm_gpu_memory_utilization
    if share is None:
        share = 0.9 if torch.cuda.is_available() else 0.2
    if not 0 < share <= 1:
        raise ValueError(f"--vllm-gpu-memory-utilization: must be in (0, 1], got {share}")
    if args.vllm_max_model_len < 1 or args.vllm_max_num_seqs < 1:
        raise ValueError("--vllm-max-model-len and --vllm-max-num-seqs: must be at least 1")
    return VllmSettings(gpu_memory_utilization=share, max_model_len=args.vllm_max_model_len, max_num_seqs=args.vllm_max_num_seqs,
                        dtype=args.vllm_dtype)
