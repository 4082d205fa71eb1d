"""Rank helpers: start from torchrun's environment (or run as one process), print on rank 0,
all-reduce sums and counts.

Under plain `python` nothing is initialised and every helper degrades to the one-process answer,
so the training loop has no rank branches. Under `torchrun` the backend is nccl on GPU and gloo on
CPU.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1


_INFO = DistInfo()


def init(device: str = "auto", timeout_s: float = 1800.0) -> DistInfo:
    """Read RANK/WORLD_SIZE/LOCAL_RANK (set by torchrun) and start the process group.

    device: auto = cuda:LOCAL_RANK when CUDA is available, else cpu. The timeout bounds how long a
    rank waits for the others in a collective: it must exceed the teacher deadline, since a rank
    whose teacher is away keeps the others waiting at the next all-reduce.
    """
    global _INFO
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(f"cuda:{local}") if device == "cuda" else torch.device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend, timeout=timedelta(seconds=timeout_s),
                                device_id=dev if dev.type == "cuda" else None)
    _INFO = DistInfo(rank=rank, world_size=world, local_rank=local, device=dev)
    return _INFO


def info() -> DistInfo:
    return _INFO


def print0(*args, **kwargs) -> None:
    if _INFO.is_main:
        print(*args, **kwargs, flush=True)


def barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


def all_reduce(values: list[float], op: str = "sum") -> list[float]:
    """Element-wise sum (or max) of a list of numbers over all ranks, in float64.

    One collective for the whole list: every step sends its counts, sums and stop flags together.
    (.tolist() is a device sync; it happens once per step.)
    """
    if not dist.is_initialized():
        return [float(v) for v in values]
    dev = _INFO.device if dist.get_backend() == "nccl" else torch.device("cpu")
    t = torch.tensor(values, dtype=torch.float64, device=dev)
    dist.all_reduce(t, op=dist.ReduceOp.MAX if op == "max" else dist.ReduceOp.SUM)
    return t.tolist()


def all_gather_object(obj) -> list:
    if not dist.is_initialized():
        return [obj]
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def cleanup() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()
