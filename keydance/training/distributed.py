"""This process's place in a torchrun job: world size, rank, device and process groups."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from keydance.errors import KeydanceError


@dataclass
class Distributed:
    """This process's place in a torchrun job (world 1, rank 0 without one)."""

    world: int
    rank: int
    device: torch.device
    host_group: object = None  # a gloo group for host-side flags when the main group is nccl

    @property
    def ddp(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str) -> Distributed:
    """Join the torchrun process group if there is one (nccl on GPUs, gloo on CPUs). On GPUs a
    second, gloo group carries the per-step stop flags, so agreeing on a stop is a host-to-host
    exchange and never a device sync."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    host_group = None
    if device == "cuda" and not torch.cuda.is_available():
        raise KeydanceError("--device cuda was asked for but no CUDA GPU is available")
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device == "cuda" else "gloo")
        if device == "cuda":
            torch.cuda.set_device(local)
            host_group = dist.new_group(backend="gloo")
    return Distributed(world, rank, torch.device(device if device != "cuda" else f"cuda:{local}"), host_group)
