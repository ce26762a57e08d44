"""Per-frame features of SPEC sections 2 and 3, and their exact inverse.

Conventions: Y is up; the facing angle o (radians) is the heading of
``forward = cross(across, up)``, ``across = (left_hip - right_hip) + (left_shoulder -
right_shoulder)``, measured about +Y from +Z towards +X; rotating a pose by ``-o`` about Y makes
it face +Z. All numpy, no torch: ``keydance features`` must start fast.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from keydance import kinematics
from keydance.errors import KeydanceError
from keydance.rotations import rotate_y
from keydance.skeleton import Skeleton

#: Bumped whenever the meaning or layout of a feature changes; stored in caches and checkpoints.
FEATURE_VERSION = 1


@dataclass
class Features:
    """Features of one clip of T frames on a skeleton of J joints."""

    root_position: np.ndarray  # (T, 3) cm, world
    facing_angle: np.ndarray  # (T,) radians
    local_positions: np.ndarray  # (T, J-1, 3) cm, root-relative, facing frame (root joint left out)
    velocities: np.ndarray  # (T, J, 3) cm/frame, world; v_t = x_t - x_{t-1}, v_0 = v_1
    contacts: np.ndarray  # (T, 4) 0/1: left heel, left toe, right heel, right toe
    velocity_factors: np.ndarray  # (T, 5) cm/frame: trunk, left arm, right arm, left leg, right leg

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def num_frames(self) -> int:
        return len(self.facing_angle)


def facing_angle(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(..., J, 3) -> (...,) radians."""
    lh, rh, ls, rs = skeleton.facing_indices
    across = (positions[..., lh, :] - positions[..., rh, :]) + (positions[..., ls, :] - positions[..., rs, :])
    # forward = cross(across, up) = (-across_z, 0, across_x)
    return np.arctan2(-across[..., 2], across[..., 0])


def compute_features(positions: np.ndarray, skeleton: Skeleton) -> Features:
    """Global positions (T, J, 3) cm in ``skeleton.joints`` order -> Features."""
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 3 or positions.shape[1:] != (skeleton.num_joints, 3):
        raise KeydanceError(f"positions {positions.shape} do not match skeleton {skeleton.name!r} "
                            f"({skeleton.num_joints} joints)")
    r = skeleton.root_index
    angle = facing_angle(positions, skeleton)
    root = positions[:, r]
    others = np.delete(positions, r, axis=1) - root[:, None]
    local = rotate_y(others, -angle)
    vel = kinematics.velocities(positions)
    return Features(
        root_position=root,
        facing_angle=angle,
        local_positions=local,
        velocities=vel,
        contacts=kinematics.foot_contacts(positions, skeleton).astype(np.float32),
        velocity_factors=kinematics.velocity_factors(vel, skeleton),
    )


def positions_from_features(root_position: np.ndarray, facing: np.ndarray, local_positions: np.ndarray,
                            root_index: int) -> np.ndarray:
    """Exact inverse: (T, 3), (T,), (T, J-1, 3) -> global (T, J, 3)."""
    world = rotate_y(local_positions, facing) + root_position[..., None, :]
    r = root_index  # concatenate, not np.insert: 21 against 37 us a call at batch 1
    return np.concatenate([world[..., :r, :], root_position[..., None, :], world[..., r:, :]], -2)


def motion_features(motion, skeleton: Skeleton | None = None) -> Features:
    """Features of a Motion on its (or the given) skeleton; joints are picked by name."""
    skeleton = skeleton or motion.skeleton
    if skeleton is None:
        raise KeydanceError("cannot tell the skeleton; pass --skeleton NAME", motion.source)
    if motion.num_frames < 2:
        raise KeydanceError("features need at least 2 frames", motion.source)
    return compute_features(motion.select(skeleton.joints), skeleton)
