"""Pieces shared by ``KeydanceNet`` and the RMI baseline's ``RMINet``: the FC stack builder, the
normalisation-statistics buffers, the scheduled-sampling blend and the canonical-frame
features -> global positions map (``CanonicalNet`` holds the last two with the skeleton)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from keydance.skeleton import PART_NAMES, Skeleton

#: The statistics both networks normalise poses and offsets with (``keydance.data.windows.window_stats``).
POSE_STATS = ("local_mean", "local_std", "dlocal_std", "root_std", "droot_std", "dfacing_std")
#: ... and those of KeydanceNet's velocity input and controllers.
CONTROL_STATS = ("vel_std", "vfac_mean", "vfac_std", "traj_std")


def stat_shapes(num_joints: int) -> dict[str, tuple[int, ...]]:
    """Shape of every statistic for a skeleton of ``num_joints`` joints."""
    J, P = num_joints, len(PART_NAMES)
    return {"local_mean": (J - 1, 3), "local_std": (J - 1, 3), "dlocal_std": (J - 1, 3), "root_std": (3,),
            "droot_std": (3,), "dfacing_std": (1,), "vel_std": (J, 3), "vfac_mean": (P,), "vfac_std": (P,),
            "traj_std": (3,)}


def mlp(sizes: list[int], final_activation: bool = True,
        activation: Callable[[], nn.Module] = nn.PReLU) -> nn.Sequential:
    """Linear layers of the given sizes, each followed by ``activation()`` (the last one only
    with ``final_activation``)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or final_activation:
            layers.append(activation())
    return nn.Sequential(*layers)


def rotate_y(v: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """(..., K, 3) rotated by (...,) radians about +Y (same convention as keydance.rotations)."""
    c = torch.cos(angle)[..., None]
    s = torch.sin(angle)[..., None]
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([c * x + s * z, y, -s * x + c * z], -1)


def local_to_global(local: torch.Tensor, root: torch.Tensor, facing: torch.Tensor, root_index: int) -> torch.Tensor:
    """(..., J-1, 3) root-relative facing-frame positions, (..., 3) root, (...,) facing -> (..., J, 3)."""
    world = rotate_y(local, facing) + root[..., None, :]
    r = root_index
    return torch.cat([world[..., :r, :], root[..., None, :], world[..., r:, :]], -2)


def register_stats(module: nn.Module, keys, num_joints: int) -> None:
    """Normalisation statistics as buffers (saved in checkpoints): std ones, means zeros."""
    shapes = stat_shapes(num_joints)
    for key in keys:
        shape = shapes[key]
        module.register_buffer(key, torch.ones(shape) if key.endswith("std") else torch.zeros(shape))


def copy_stats(module: nn.Module, stats: dict, keys) -> None:
    """Fill the statistics buffers ``keys`` of ``module`` from arrays (any array type)."""
    for key in keys:
        buf = getattr(module, key)
        buf.copy_(torch.as_tensor(np.asarray(stats[key]), dtype=torch.float32).reshape(buf.shape))


def scheduled_sampling(pred: dict[str, torch.Tensor], truth: dict[str, torch.Tensor], beta: float,
                       generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Per sequence, with probability ``beta``, the ground-truth frame in place of the predicted
    one: every (B, ...) entry of ``pred`` from the same (B,) draw."""
    first = next(iter(pred.values()))
    B = first.shape[0]
    use = torch.rand(B, device=first.device, generator=generator) < beta
    return {k: torch.where(use.reshape((B,) + (1,) * (p.dim() - 1)), truth[k], p) for k, p in pred.items()}


class CanonicalNet(nn.Module):
    """A network on canonical-frame batches (``keydance.data.windows``) of one skeleton, with its
    normalisation statistics as buffers; ``stat_keys`` names them (a subclass sets it)."""

    stat_keys: tuple[str, ...] = POSE_STATS

    def __init__(self, skeleton: Skeleton):
        super().__init__()
        self.J = skeleton.num_joints
        self.root_index = skeleton.root_index

    def register_stats(self) -> None:
        register_stats(self, self.stat_keys, self.J)

    def set_stats(self, stats: dict) -> None:
        copy_stats(self, stats, self.stat_keys)

    def stats(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self.stat_keys}

    def to_global(self, local: torch.Tensor, root: torch.Tensor, facing: torch.Tensor) -> torch.Tensor:
        """(..., J-1, 3), (..., 3), (...,) -> (..., J, 3)."""
        return local_to_global(local, root, facing, self.root_index)
