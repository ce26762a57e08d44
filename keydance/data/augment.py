"""Augmented training data: the left/right mirror image of a clip, and windows whose
velocity-factor control asks for faster body parts than they move."""

from __future__ import annotations

import numpy as np

from keydance.errors import KeydanceError
from keydance.features import Features, compute_features, positions_from_features
from keydance.skeleton import Skeleton


def mirror_features(f: Features, skeleton: Skeleton) -> Features:
    """Left/right mirror image of a clip (x -> -x, left and right joints swapped)."""
    pos = positions_from_features(f.root_position.astype(np.float64), f.facing_angle.astype(np.float64),
                                  f.local_positions.astype(np.float64), skeleton.root_index)
    pos = pos[:, skeleton.mirror_indices()] * np.array([-1.0, 1.0, 1.0])
    m = compute_features(pos, skeleton)
    return Features(**{k: v.astype(np.float32) for k, v in m.as_dict().items()})


def check_control_augmentation(share: float, scales, arrival: float = 0.0, source=None, teacher: str = "") -> None:
    """Refuse control-augmentation settings ``scale_factor_controls`` cannot use: ``share`` 0
    is off, and then the arrival and teacher settings, which only qualify the augmented windows,
    have nothing to act on. ``source`` (the config file) is named in the error."""
    if share == 0:
        for name, on in (("vfac_aug_arrival", arrival), ("vfac_teacher", teacher)):
            if on:
                raise KeydanceError(f"train.{name} qualifies the control-augmented windows, "
                                    "so it needs train.vfac_aug above 0", source)
        return
    try:
        lo, hi = (float(v) for v in scales)
    except (TypeError, ValueError):
        lo = hi = float("nan")
    if not (0.0 < share <= 1.0 and 0.0 < lo <= hi):
        raise KeydanceError(f"train.vfac_aug must be in (0, 1] and train.vfac_aug_scale a range of "
                            f"positive scales, got {share} and {scales}", source)
    if not arrival >= 0.0:
        raise KeydanceError(f"train.vfac_aug_arrival must be at least 0, got {arrival}", source)


def scale_factor_controls(batch: dict[str, np.ndarray], rng: np.random.Generator, share: float,
                          scales: tuple[float, float], arrival: float = 0.0) -> dict[str, np.ndarray]:
    """Control augmentation: about ``share`` of the windows of a batch get their velocity-factor
    control (frames 1..N; the keyframe's own factor at frame 0 stays) multiplied by a scale drawn
    uniformly from ``scales``. No recorded motion moves
    that way on the same root path, so those windows keep only the losses that need no
    ground-truth in-between poses (L_key, unless the run is no_key_loss; the root path;
    consistency; L_vfac against the scaled control): ``gt_weight`` is 0 for them and 1 for the
    others, read by ``keydance.training.losses.compute_losses``. Their last frame is the keyframe k2, a given pose:
    ``arrival`` > 0 keeps its pose and contact reconstruction, weighted as that many recorded
    frames (``arrival_weight``: ``arrival`` for the chosen windows, 0 for the others)."""
    if share == 0:
        raise KeydanceError("train.vfac_aug is 0: no window to augment")
    check_control_augmentation(share, scales, arrival)
    lo, hi = scales
    n = batch["vfac"].shape[0]
    chosen = rng.random(n) < share
    scale = np.where(chosen, rng.uniform(lo, hi, n), 1.0).astype(batch["vfac"].dtype)
    out = dict(batch)
    out["vfac"] = batch["vfac"].copy()
    out["vfac"][:, 1:] *= scale[:, None, None]
    out["gt_weight"] = (~chosen).astype(np.float32)
    if arrival:
        out["arrival_weight"] = np.where(chosen, arrival, 0.0).astype(np.float32)
    return out
