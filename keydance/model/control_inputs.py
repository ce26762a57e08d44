"""The controls a network reads, per window: the given ones at inference, a random draw of
their forms in training (``ControlDropConfig``: conditioning dropout, as classifier-free guidance
trains one diffusion model for every condition). Forms and levels: ``keydance.model.controls``."""

from __future__ import annotations

import math

import torch

from keydance.model.controls import ControlDropConfig


def straight_path(root: torch.Tensor) -> torch.Tensor:
    """(B, L, 3) -> the frame-uniform straight line between its first and last frames."""
    a = torch.linspace(0.0, 1.0, root.shape[1], device=root.device, dtype=root.dtype)
    return root[:, :1] + (root[:, -1:] - root[:, :1]) * a[None, :, None]


def smooth_path(root: torch.Tensor, terms: int = 2) -> torch.Tensor:
    """(B, L, 3) -> the straight line plus the path's first ``terms`` sine modes about it: the
    recorded path as a person would sketch it (its bends kept, its steps gone), ends exact."""
    L = root.shape[1]
    N = L - 1
    line = straight_path(root)
    t = torch.arange(L, device=root.device, dtype=root.dtype)
    k = torch.arange(1, terms + 1, device=root.device, dtype=root.dtype)
    basis = torch.sin(math.pi * t[:, None] * k[None] / N)  # (L, K), orthogonal on the grid
    coef = torch.einsum("blc,lk->bkc", root - line, basis) * (2.0 / N)
    return line + torch.einsum("bkc,lk->blc", coef, basis)


def control_inputs(batch: dict, training: bool, generator: torch.Generator | None,
                   drop: ControlDropConfig) -> dict:
    """The batch with the controls the network reads: ``path_mode`` and ``vfac_mode`` (B,) long
    (indices of ``PATH_MODES`` / ``FACTOR_MODES``), ``ctrl_root`` and ``ctrl_vfac``.

    Given modes (a request's, ``keydance.synthesis.inference``), or none in eval mode (the
    recorded level), mean that ``root`` and ``vfac`` are the controls as given. A training batch
    (no modes) gets each window's forms drawn by ``drop``'s shares from ``generator``; its
    ``root`` and ``vfac`` stay the recording's, the losses' targets."""
    out = dict(batch)
    root, vfac = batch["root"], batch["vfac"]
    B = root.shape[0]
    if "path_mode" in batch or not training:
        full = torch.full((B,), 2, dtype=torch.long, device=root.device)
        out["path_mode"] = batch["path_mode"].long() if "path_mode" in batch else full
        out["vfac_mode"] = batch["vfac_mode"].long() if "vfac_mode" in batch else full
        return out
    u = torch.rand(B, 3, generator=generator, device=root.device)
    path = torch.where(u[:, 0] < drop.path_none, 0, torch.where(u[:, 0] < drop.path_none + drop.path_rough, 1, 2))
    fac = torch.where(u[:, 1] < drop.vfac_none, 0, torch.where(u[:, 1] < drop.vfac_none + drop.vfac_segment, 1, 2))
    if "gt_weight" in batch:  # scaled factors on the recorded path: no recorded motion to fall back on
        aug = batch["gt_weight"] == 0
        path = torch.where(aug, 2, path)
        fac = torch.where(aug & (fac == 0), 2, fac)
    line = straight_path(root)
    rough = torch.where((u[:, 2] < drop.rough_smooth)[:, None, None], smooth_path(root), line)
    p = path[:, None, None]
    out["ctrl_root"] = torch.where(p == 2, root, torch.where(p == 1, rough, line))
    mean = vfac[:, 1:].mean(1, keepdim=True).expand_as(vfac)
    f = fac[:, None, None]
    out["ctrl_vfac"] = torch.where(f == 2, vfac, torch.where(f == 1, mean, torch.zeros_like(vfac)))
    out["path_mode"], out["vfac_mode"] = path, fac
    return out
