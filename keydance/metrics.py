"""Per-transition error metrics and their aggregates (SPEC section 7, paper section 4.2).

A *transition* is the stretch of frames ``k1, k1+1, ..., k2`` with ``k2 = k1 + N``: N + 1
frames, both keyframes included. Every function here takes predicted and ground-truth global
positions of such transitions, ``(B, N+1, J, 3)`` cm, world frame, joints in
``skeleton.joints`` order (an unbatched ``(N+1, J, 3)`` is accepted too). Frame 0 of a
prediction is keyframe k1 as given to the method (the methods copy it); frames 1..N are what the
method produced, frame N being its attempt at keyframe k2.

Per transition (arrays of shape (B,)), every "frame" average over the N frames k1+1..k2 as in
the paper's equations (LRP, g_v, g_r all sum t = k1+1..k2):

- ``lrp``: mean over frames of the L2 norm of the whole stacked root-relative position vector,
  all non-root joints, each motion in its own facing frame (cm). A constant 3 cm offset on every
  one of J-1 non-root joints gives 3 * sqrt(J-1).
- ``g_v``: mean absolute velocity-factor deviation over frames and the 5 parts (cm/frame). Both
  factors come from positions inside the transition with v_t = x_t - x_{t-1}; the first
  predicted frame's velocity is taken against keyframe k1 (frame 0 of each array).
- ``g_r``: mean root-position distance (cm).
- ``mpjpe``: mean per-joint global position error over frames and all joints (cm).
- ``foot_skate``: mean horizontal (XZ) speed (cm/frame) of the four contact joints of the
  *prediction*, over the (frame, joint) pairs the *ground truth* labels in contact: where the
  dancer's foot is planted, a good prediction keeps it still. NaN when the ground truth has no
  contact in the transition (aggregates skip those). ``foot_skate_gt`` is the same measure on
  the ground truth itself, the floor a method can be compared with (labels use a speed
  threshold, so it is not 0).
- ``bone_error``: mean absolute deviation of predicted bone lengths from reference lengths,
  the clip's median bone lengths when given, else the ground-truth window's median (cm).
- ``key_error``: mean per-joint distance at the target keyframe k2 (cm). Keyframe k1 is the
  given start pose, identical in every method, so it is left out.

Aggregates (``aggregate``): LRP and the error means are means over transitions; AVF is the share
of transitions with g_v < delta_v = 1.0 cm/frame, ART the share with g_r < delta_r = 7.0 cm.
numpy only: evaluation must not import torch.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from keydance.errors import KeydanceError
from keydance.features import facing_angle
from keydance.kinematics import (
    bone_lengths,
    foot_contacts,
    foot_skating,
    median_bone_lengths,
    velocity_factors_of,
)
from keydance.rotations import rotate_y
from keydance.skeleton import Skeleton

#: Thresholds of the paper's accuracies: velocity factors in cm/frame, root in cm.
DELTA_V = 1.0
DELTA_R = 7.0

#: Per-transition metric names, in table order.
PER_TRANSITION = ("lrp", "g_v", "g_r", "mpjpe", "foot_skate", "foot_skate_gt", "bone_error", "key_error")


def _batched(x: np.ndarray, skeleton: Skeleton, what: str) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[2:] != (skeleton.num_joints, 3) or x.shape[1] < 2:
        raise KeydanceError(f"{what} has shape {x.shape}; expected (B, N+1, {skeleton.num_joints}, 3) "
                            f"with N >= 1 for skeleton {skeleton.name!r}")
    return x


def root_relative(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(..., J, 3) global -> (..., J-1, 3): non-root joints relative to the root, in the pose's
    own facing frame (the features' ``local_positions``)."""
    r = skeleton.root_index
    angle = facing_angle(positions, skeleton)
    others = np.delete(positions, r, axis=-2) - positions[..., r : r + 1, :]
    return rotate_y(others, -angle)


def transition_metrics(pred: np.ndarray, gt: np.ndarray, skeleton: Skeleton, *,
                       gt_contacts: np.ndarray | None = None,
                       reference_bone_lengths: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-transition metrics (see the module docstring), each an array of shape (B,).

    pred, gt: (B, N+1, J, 3) or (N+1, J, 3) global cm, frames k1..k2.
    gt_contacts: (B, N+1, 4) 0/1 ground-truth contact labels of those frames (from the whole
        clip's features, as training sees them); default: ``kinematics.foot_contacts(gt)``.
    reference_bone_lengths: (n_bones,) or (B, n_bones) cm, the clip's median bone lengths;
        default: the median over the ground-truth window.
    """
    pred = _batched(pred, skeleton, "prediction")
    gt = _batched(gt, skeleton, "ground truth")
    if pred.shape != gt.shape:
        raise KeydanceError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    B, n1 = gt.shape[:2]
    r = skeleton.root_index
    p, g = pred[:, 1:], gt[:, 1:]  # frames k1+1..k2, (B, N, J, 3)

    d_local = root_relative(p, skeleton) - root_relative(g, skeleton)  # (B, N, J-1, 3)
    lrp = np.linalg.norm(d_local.reshape(B, n1 - 1, -1), axis=-1).mean(axis=1)
    g_v = np.abs(velocity_factors_of(pred, skeleton) - velocity_factors_of(gt, skeleton)).mean(axis=(1, 2))
    g_r = np.linalg.norm(p[:, :, r] - g[:, :, r], axis=-1).mean(axis=1)
    mpjpe = np.linalg.norm(p - g, axis=-1).mean(axis=(1, 2))

    if gt_contacts is None:
        gt_contacts = foot_contacts(gt, skeleton)
    gt_contacts = np.asarray(gt_contacts, np.float64).reshape(B, n1, 4)
    foot_skate = foot_skating(pred, gt_contacts, skeleton)
    foot_skate_gt = foot_skating(gt, gt_contacts, skeleton)

    if reference_bone_lengths is None:
        reference_bone_lengths = median_bone_lengths(gt, skeleton)  # (B, n_bones)
    ref = np.broadcast_to(np.asarray(reference_bone_lengths, np.float64), (B, len(skeleton.bones)))
    bone_error = np.abs(bone_lengths(p, skeleton) - ref[:, None]).mean(axis=(1, 2))

    key_error = np.linalg.norm(pred[:, -1] - gt[:, -1], axis=-1).mean(axis=1)
    return {"lrp": lrp, "g_v": g_v, "g_r": g_r, "mpjpe": mpjpe, "foot_skate": foot_skate,
            "foot_skate_gt": foot_skate_gt, "bone_error": bone_error, "key_error": key_error}


def aggregate(per_transition: Mapping[str, np.ndarray], delta_v: float = DELTA_V,
              delta_r: float = DELTA_R) -> dict[str, float]:
    """Pool transitions: LRP, AVF, ART and the means of the other metrics.

    Keys: ``LRP``, ``AVF``, ``ART``, ``mpjpe``, ``foot_skate``, ``foot_skate_gt``, ``bone_error``,
    ``key_error``, ``g_v``, ``g_r`` (means) and ``count`` (transitions). Empty input gives NaN.
    """
    lrp = np.asarray(per_transition["lrp"], np.float64)
    n = int(lrp.size)
    if n == 0:
        out = {k: float("nan") for k in ("LRP", "AVF", "ART", *PER_TRANSITION[3:], "g_v", "g_r")}
        out["count"] = 0
        return out

    def nanmean(x) -> float:
        x = np.asarray(x, np.float64)
        return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")

    g_v = np.asarray(per_transition["g_v"], np.float64)
    g_r = np.asarray(per_transition["g_r"], np.float64)
    out = {"LRP": float(lrp.mean()), "AVF": float((g_v < delta_v).mean()),
           "ART": float((g_r < delta_r).mean())}
    for key in PER_TRANSITION[3:]:
        out[key] = nanmean(per_transition[key])
    out["g_v"] = float(g_v.mean())
    out["g_r"] = float(g_r.mean())
    out["count"] = n
    return out


def concat(parts: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Join per-transition metric dicts (e.g. one per clip) along the transition axis."""
    if not parts:
        return {k: np.zeros(0) for k in PER_TRANSITION}
    return {k: np.concatenate([np.asarray(p[k], np.float64).reshape(-1) for p in parts])
            for k in PER_TRANSITION}
