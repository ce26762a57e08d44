"""The interpolation baseline of SPEC section 7: keyframe poses interpolated, root on the given
trajectory.

Rotation data (``Motion.has_rotations``): every joint's local rotation is slerped between
keyframes k1 and k2 (shortest arc), local joint translations are interpolated linearly (they
differ only where a joint has moving position channels), forward kinematics gives the pose, and
the pose is then moved rigidly so that the skeleton's root joint sits on the clip's own root
trajectory at every frame (the controls are the ground truth's). For skeletons whose features'
root is the tree root (cyprus) this is the same as using the true root translation.

Position-only data: the root-relative positions in the facing frame are interpolated linearly,
the facing angle along the shortest arc (``kinematics.interpolate_pose``), the root is the clip's
own, and the pose is turned back into global positions.

Output frames are k1..k1+N inclusive (N + 1 frames; the two ends are the keyframes), joints in
``skeleton.joints`` order, global cm.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from keydance.errors import KeydanceError
from keydance.features import compute_features, positions_from_features
from keydance.kinematics import carry_root, interpolate_pose
from keydance.motion import Motion, forward_kinematics
from keydance.skeleton import Skeleton


def slerp_xyzw(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Shortest-arc spherical interpolation.

    q0, q1: (B, J, 4) unit quaternions xyzw; alpha: (K,) in [0, 1] -> (B, K, J, 4).
    """
    dot = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)[:, None]  # (B, 1, J, 1)
    sin = np.sin(theta)
    a = np.asarray(alpha, np.float64)[None, :, None, None]  # (1, K, 1, 1)
    small = sin < 1e-8
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(small, a, np.sin(a * theta) / safe)
    q = w0 * q0[:, None] + w1 * q1[:, None]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _check(motion: Motion, k1: np.ndarray, length: int) -> Skeleton:
    skel = motion.skeleton
    if skel is None:
        raise KeydanceError("the motion has no skeleton; load it with a skeleton name", motion.source)
    if length < 1:
        raise KeydanceError(f"transition length must be at least 1 frame, got {length}")
    if k1.size and (k1.min() < 0 or k1.max() + length > motion.num_frames - 1):
        bad = int(k1.min()) if k1.min() < 0 else int(k1.max())
        raise KeydanceError(f"transition k1={bad}, N={length} lies outside the clip's "
                            f"{motion.num_frames} frames", motion.source)
    return skel


def interpolate_batch(motion: Motion, k1: Sequence[int] | np.ndarray, length: int) -> np.ndarray:
    """Interpolated transitions of one length.

    k1: (B,) start keyframes; length: N, so k2 = k1 + N <= T - 1.
    Returns (B, N+1, J, 3) global cm, frames k1..k2, joints in ``motion.skeleton.joints`` order.
    """
    k1 = np.asarray(k1, dtype=int).reshape(-1)
    skel = _check(motion, k1, length)
    k2 = k1 + length
    alpha = np.arange(length + 1) / length  # (N+1,)
    frames = k1[:, None] + np.arange(length + 1)  # (B, N+1)
    gt = motion.select(skel.joints)  # (T, Js, 3)
    r = skel.root_index
    if motion.has_rotations:
        B, J = len(k1), motion.num_joints
        rot = slerp_xyzw(motion.rotations[k1], motion.rotations[k2], alpha)  # (B, N+1, J, 4)
        a = alpha[None, :, None, None]
        tr = (1 - a) * motion.translations[k1][:, None] + a * motion.translations[k2][:, None]
        pos, _ = forward_kinematics(rot.reshape(-1, J, 4), tr.reshape(-1, J, 3), motion.parents)
        idx = [motion.joints.index(n) for n in skel.joints]
        pos = pos.reshape(B, length + 1, J, 3)[:, :, idx]  # (B, N+1, Js, 3)
        return carry_root(pos, gt[frames, r], r)
    feats = compute_features(gt, skel)
    local, facing = interpolate_pose(feats.local_positions[k1][:, None], feats.local_positions[k2][:, None],
                                     feats.facing_angle[k1][:, None], feats.facing_angle[k2][:, None],
                                     alpha[None])  # (B, N+1, J-1, 3), (B, N+1)
    return positions_from_features(feats.root_position[frames], facing, local, r)


def interpolate(motion: Motion, k1: int, length: int) -> np.ndarray:
    """One transition: (N+1, J, 3) global cm for frames k1..k1+N."""
    return interpolate_batch(motion, [k1], length)[0]


def one_length(requests: Sequence[tuple[int, int]]) -> tuple[np.ndarray, int]:
    """(k1 (B,), N) of evaluation requests, (k1, N) pairs that must share one length N (a
    ``keydance.evaluate.PredictFn`` is called per length)."""
    req = np.asarray(requests, dtype=int).reshape(-1, 2)
    lengths = np.unique(req[:, 1])
    if len(lengths) != 1:
        raise KeydanceError(f"one call predicts transitions of one length, got lengths {lengths.tolist()}")
    return req[:, 0], int(lengths[0])


def predict(motion: Motion, requests: Sequence[tuple[int, int]]) -> np.ndarray:
    """The evaluation interface (``keydance.evaluate.PredictFn``): requests are (k1, N) pairs of
    one length N; returns (B, N+1, J, 3)."""
    return interpolate_batch(motion, *one_length(requests))


def predict_at(level: str):
    """``predict`` given the root path of a control level (``keydance.synthesis.levels``): the
    clip's own at ``recorded`` and ``speeds``; at ``sketch`` and ``keys`` the straight line between
    the keys' roots, the pose carried rigidly onto it frame by frame (interpolation reads no
    velocity factors, so the levels differ only in the path)."""
    from keydance.synthesis.levels import LEVELS, check_level, straight_line

    if LEVELS[check_level(level)][0] == "exact":
        return predict

    def on_line(motion: Motion, requests: Sequence[tuple[int, int]]) -> np.ndarray:
        pos = predict(motion, requests)
        r = motion.skeleton.root_index
        line = np.stack([straight_line(p[0, r], p[-1, r], len(p) - 1) for p in pos])  # (B, N+1, 3)
        return carry_root(pos, line, r)

    return on_line
