"""Transition windows cut from clips, in each transition's canonical frame, as torch batches.

Canonical frame: keyframe k1's root moved to x = z = 0 and turned to face +Z; heights stay
absolute. Facing angles are unwrapped along time so offsets never jump by 2 pi.
"""

from __future__ import annotations

import numpy as np
import torch

from keydance.data.augment import mirror_features
from keydance.data.cache import Clip
from keydance.features import Features
from keydance.rotations import rotate_y
from keydance.skeleton import PART_GROUPS, Skeleton


def canonical(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Put (B, L, ...) world-frame windows into each window's canonical frame (frame 0)."""
    o1 = arrays["facing"][:, 0]
    r1 = arrays["root"][:, 0].copy()
    r1[:, 1] = 0.0
    out = dict(arrays)
    out["root"] = rotate_y((arrays["root"] - r1[:, None])[:, :, None], -o1[:, None])[:, :, 0]
    fac = np.unwrap(arrays["facing"], axis=1)
    out["facing"] = fac - fac[:, :1]
    out["vel"] = rotate_y(arrays["vel"], -o1[:, None])
    return out


def gather(clips: list[Features], picks: list[tuple[int, int]], length: int) -> dict[str, np.ndarray]:
    """World-frame arrays of frames k1..k1+length of (clip, k1) picks, stacked (B, length+1, ...)."""
    def stack(key):
        return np.stack([getattr(clips[c], key)[k:k + length + 1] for c, k in picks])

    return {"local": stack("local_positions"), "root": stack("root_position"), "facing": stack("facing_angle"),
            "contacts": stack("contacts"), "vel": stack("velocities"), "vfac": stack("velocity_factors")}


def to_torch(arrays: dict[str, np.ndarray], device="cpu") -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(v, np.float32), device=device) for k, v in arrays.items()}


class WindowSampler:
    """Random transitions of a given length from training clips (weighted by valid starts)."""

    def __init__(self, clips: list[Clip], skeleton: Skeleton, mirror: bool = False):
        self.skeleton = skeleton
        self.features = [c.features for c in clips]
        self.bones = [c.bone_lengths for c in clips]
        if mirror:
            self.features += [mirror_features(c.features, skeleton) for c in clips]
            mi = skeleton.mirror_indices()
            b = skeleton.bones
            # A mirrored bone (child, parent) is the original bone of the mirrored joints.
            lookup = {(int(c), int(p)): k for k, (c, p) in enumerate(b)}
            perm = [lookup.get((int(mi[c]), int(mi[p])), k) for k, (c, p) in enumerate(b)]
            self.bones += [bl[perm] for bl in self.bones[: len(clips)]]
        self.lengths = np.array([f.num_frames for f in self.features])
        self._fast: dict[tuple[int, float, str], tuple[np.ndarray, np.ndarray]] = {}

    def num_windows(self, length: int, stride: int = 1) -> int:
        return int(np.maximum((self.lengths - length - 1) // stride + 1, 0).sum())

    def sample(self, rng: np.random.Generator, batch: int, length: int) -> dict[str, np.ndarray]:
        starts = np.maximum(self.lengths - length, 0)
        if starts.sum() == 0:
            from keydance.errors import KeydanceError

            raise KeydanceError(f"no training clip is longer than {length} frames")
        clip = rng.choice(len(self.features), size=batch, p=starts / starts.sum())
        k1 = (rng.random(batch) * starts[clip]).astype(int)
        return self._windows(clip, k1, length)

    def sample_fast(self, rng: np.random.Generator, batch: int, length: int, top: float,
                    parts: str = "limbs") -> dict[str, np.ndarray]:
        """Like ``sample``, but from the ``top`` share of the windows whose ``parts`` (the four
        limbs, or the trunk) move fastest for their root's travel (``part_ratios``): recorded
        motion with the kind of request a scaled-up control makes, fast parts on a path of the
        same speed."""
        key = (length, top, parts)
        if key not in self._fast:
            scores = [part_ratios(f, length, parts) for f in self.features]
            cut = np.quantile(np.concatenate(scores), 1.0 - top)
            hits = [np.flatnonzero(r >= cut) for r in scores]
            self._fast[key] = np.concatenate([np.full(len(h), c) for c, h in enumerate(hits)]), np.concatenate(hits)
        clips, starts = self._fast[key]
        pick = rng.integers(len(starts), size=batch)
        return self._windows(clips[pick], starts[pick], length)

    def _windows(self, clip: np.ndarray, k1: np.ndarray, length: int) -> dict[str, np.ndarray]:
        picks = list(zip(clip.tolist(), k1.tolist()))
        out = canonical(gather(self.features, picks, length))
        out["bones"] = np.stack([self.bones[c] for c in clip])
        return out


#: root travel (cm/frame) below which a window counts as standing: its limbs' ratio is taken
#: against this speed, so dancing on the spot is not an unbounded ratio
STANDING_SPEED = 0.3


def part_ratios(f: Features, length: int, parts: str = "limbs") -> np.ndarray:
    """For every window start k (the same starts ``sample`` draws), the mean velocity factor of
    ``parts`` (``skeleton.PART_GROUPS``: the four limbs together, or the trunk) over frames k+1..k+length
    divided by the root's mean speed over them (at least STANDING_SPEED): how fast those parts
    move for the path. It is the ratio ``bench_factor_response.py --headroom`` reads, except
    that the benchmark leaves standing windows out where this holds their speed at STANDING_SPEED."""
    part = np.concatenate([[0.0], np.cumsum(f.velocity_factors[1:, PART_GROUPS[parts]].mean(-1))])
    root = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(f.root_position, axis=0), axis=-1))])
    n = max(f.num_frames - length, 0)
    k = np.arange(n)
    speed = np.maximum((root[k + length] - root[k]) / length, STANDING_SPEED)
    return (part[k + length] - part[k]) / length / speed


def window_stats(sampler: WindowSampler, rng: np.random.Generator, half_window: int | None,
                 samples: int = 2048, length: int = 70) -> dict[str, np.ndarray]:
    """Normalisation statistics of canonical windows (stored in the model's buffers).

    ``half_window``: half the trajectory controller's window (``ModelConfig.window // 2``), the
    farthest offset ``traj_std`` measures; None (a model without controllers) leaves it out."""
    length = int(min(length, sampler.lengths.max() - 2))
    w = sampler.sample(rng, samples, length)
    eps = 1e-3
    dl = np.diff(w["local"], axis=1)
    dr = np.diff(w["root"], axis=1)
    df = np.diff(w["facing"], axis=1)
    stats = {
        "local_mean": w["local"].mean((0, 1)), "local_std": w["local"].std((0, 1)) + eps,
        "dlocal_std": dl.std((0, 1)) + eps,
        "root_std": np.sqrt((w["root"] ** 2).mean((0, 1))) + eps,
        "droot_std": dr.std((0, 1)) + eps, "dfacing_std": np.array([df.std() + eps]),
        "vel_std": w["vel"].std((0, 1)) + eps,
        "vfac_mean": w["vfac"].mean((0, 1)), "vfac_std": w["vfac"].std((0, 1)) + eps,
    }
    if half_window is not None:
        traj = []
        for off in range(-half_window, half_window + 1):
            if off:
                i0, i1 = max(0, -off), min(length + 1, length + 1 - off)
                traj.append((w["root"][:, i0 + off:i1 + off] - w["root"][:, i0:i1]).reshape(-1, 3))
        stats["traj_std"] = np.concatenate(traj).std(0) + eps
    return stats
