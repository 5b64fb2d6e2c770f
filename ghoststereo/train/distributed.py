"""The process group of a ``torchrun`` launch: ranks, the sums and means over them, rank 0's buffers."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import List, Sequence

import torch
import torch.distributed as torch_dist

__all__ = ["Dist", "init_distributed", "all_sum", "all_mean", "sync_buffers"]


@dataclass
class Dist:
    """This process's place in the run (one process: rank 0 of 1)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owned: bool = False  # we initialised the process group, so we tear it down

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    """Join the process group ``torchrun``'s environment describes (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    owned = False
    if not torch_dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        torch_dist.init_process_group(backend=backend, init_method="env://")
        owned = True
    return Dist(rank, world, local_rank, owned)


def all_sum(values: Sequence[float], dist: Dist, device) -> List[float]:
    """Element-wise sums over ranks (float64)."""
    if not dist.enabled:
        return [float(v) for v in values]
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=device)
    torch_dist.all_reduce(t)
    return t.tolist()


def all_mean(values: Sequence[float], dist: Dist, device) -> List[float]:
    """Element-wise means over ranks."""
    return [v / dist.world for v in all_sum(values, dist, device)]


def sync_buffers(module: torch.nn.Module, dist: Dist) -> None:
    """Give every rank rank 0's BN statistics (what DDP broadcasts before each forward anyway), so that
    validation shards and the saved weights use one model."""
    if dist.enabled:
        for b in module.buffers():
            torch_dist.broadcast(b, 0)
