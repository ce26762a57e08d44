"""The quantities every stage measures on motion, one implementation each: velocities,
velocity factors (paper eq. 1), bone lengths, foot contacts, foot skating, and the
interpolated pose between two keyframes (facing along the shorter arc).

Positions are global cm, Y up, time on axis -3: (..., T, J, 3), so one function serves a clip
(T, J, 3) and a batch of windows (B, T, J, 3). ``speed_factors``, ``shortest_turn`` and
``interpolate_pose`` use operators only, so they take numpy arrays and torch tensors alike (the
network calls them on tensors, differentiably).
"""

from __future__ import annotations

import math

import numpy as np

from keydance.errors import KeydanceError
from keydance.skeleton import Skeleton


def velocities(positions: np.ndarray) -> np.ndarray:
    """(..., T, J, 3) cm -> (..., T, J, 3) cm/frame, v_t = x_t - x_{t-1} and v_0 = v_1."""
    if positions.shape[-3] < 2:
        raise KeydanceError("velocities need at least 2 frames")
    d = np.diff(positions, axis=-3)
    return np.concatenate([d[..., :1, :, :], d], axis=-3)


def speed_factors(vel, part_weights, eps: float = 0.0):
    """(..., J, 3) velocities, (5, J) part weights (rows sum to 1) -> (..., 5): per body part the
    weighted mean joint speed (paper eq. 1). ``eps`` > 0 smooths the norm at zero (gradients)."""
    square = (vel * vel).sum(-1) + eps
    speed = square.sqrt() if hasattr(square, "sqrt") else np.sqrt(square)  # torch tensor or numpy array
    return speed @ part_weights.T


def velocity_factors(vel: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(..., J, 3) cm/frame -> (..., 5) cm/frame: trunk, left arm, right arm, left leg, right leg."""
    return speed_factors(vel, skeleton.part_weights())


def velocity_factors_of(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(..., T, J, 3) cm -> (..., T-1, 5): the factors of frames 1..T-1 from position differences."""
    return velocity_factors(np.diff(positions, axis=-3), skeleton)


def bone_lengths(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(..., J, 3) cm -> (..., n_bones) cm, bones in ``skeleton.bones`` order."""
    b = skeleton.bones
    return np.linalg.norm(positions[..., b[:, 0], :] - positions[..., b[:, 1], :], axis=-1)


def median_bone_lengths(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(..., T, J, 3) cm -> (..., n_bones) cm: each bone's median length over the T frames (marker
    data's bone lengths vary from frame to frame)."""
    return np.median(bone_lengths(positions, skeleton), axis=-2)


def foot_contacts(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(..., T, J, 3) cm -> (..., T, 4) 0/1 for the skeleton's four contact joints: slow (below
    ``contact_speed`` cm/frame) and near the lowest height they reach over the T frames."""
    feet = positions[..., skeleton.contact_indices, :]  # (..., T, 4, 3)
    speed = np.linalg.norm(velocities(feet), axis=-1)
    height = feet[..., 1]
    low = height - height.min(axis=-2, keepdims=True) < skeleton.contact_height
    return ((speed < skeleton.contact_speed) & low).astype(np.float64)


def foot_skating(positions: np.ndarray, contacts: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Mean horizontal speed (cm/frame) of the contact joints over frames 1..T-1 where they are
    labelled in contact. positions (..., T, J, 3), contacts (..., T, 4) -> (...); NaN where no
    foot is in contact."""
    feet = positions[..., skeleton.contact_indices, :]
    hspeed = np.linalg.norm(np.diff(feet[..., [0, 2]], axis=-3), axis=-1)  # (..., T-1, 4)
    c = contacts[..., 1:, :]
    n = c.sum(axis=(-1, -2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (hspeed * c).sum(axis=(-1, -2)) / n, np.nan)


def shortest_turn(delta):
    """Angle differences (rad) wrapped to [-pi, pi): the shorter way round."""
    return (delta + math.pi) % (2 * math.pi) - math.pi


def interpolate_pose(local1, local2, facing1, facing2, alpha):
    """The pose plain interpolation gives between two keyframes: root-relative joint positions
    (..., J-1, 3) lerped, facing (...) rad turned along the shorter arc; ``alpha`` (...) in
    [0, 1] broadcasts against the facing angles. Returns (local (..., J-1, 3), facing (...))."""
    local = local1 + (local2 - local1) * alpha[..., None, None]
    return local, facing1 + shortest_turn(facing2 - facing1) * alpha


def carry_root(positions: np.ndarray, path: np.ndarray, root_index: int) -> np.ndarray:
    """(..., F, J, 3) poses each moved rigidly (translated) so that its root is at ``path``
    (..., F, 3) on the same frame."""
    return positions + (np.asarray(path, np.float64) - positions[..., root_index, :])[..., None, :]
