"""Augmented copies of training clips: the left/right mirror image and other tempos."""

from __future__ import annotations

import numpy as np

from keydance.errors import KeydanceError
from keydance.features import Features, compute_features, positions_from_features
from keydance.skeleton import Skeleton


def retime_features(f: Features, skeleton: Skeleton, speed: float) -> Features:
    """The clip played ``speed`` times as fast (tempo augmentation): global positions resampled
    by linear interpolation at frame times 0, speed, 2 speed, ..., features recomputed (so
    velocities and velocity factors scale with the tempo)."""
    if not speed > 0:
        raise KeydanceError(f"train.tempo values must be positive, got {speed}")
    pos = positions_from_features(f.root_position, f.facing_angle, f.local_positions, skeleton.root_index)
    t = np.arange(0.0, f.num_frames - 1 + 1e-9, speed)
    i0 = np.minimum(np.floor(t).astype(int), f.num_frames - 2)
    a = (t - i0)[:, None, None]
    return compute_features((1 - a) * pos[i0] + a * pos[i0 + 1], skeleton)


def mirror_features(f: Features, skeleton: Skeleton) -> Features:
    """Left/right mirror image of a clip (x -> -x, left and right joints swapped)."""
    pos = positions_from_features(f.root_position.astype(np.float64), f.facing_angle.astype(np.float64),
                                  f.local_positions.astype(np.float64), skeleton.root_index)
    pos = pos[:, skeleton.mirror_indices()] * np.array([-1.0, 1.0, 1.0])
    m = compute_features(pos, skeleton)
    return Features(**{k: v.astype(np.float32) for k, v in m.as_dict().items()})
