"""Rotation helpers, one convention.

Quaternions are scalar-last ``(x, y, z, w)``, scipy's order, unit length. Rotation matrices
act on column vectors: ``v_world = R @ v_local``. Euler orders are BVH's: an intrinsic sequence
of upper-case axes such as ``"ZXY"`` (rotate about Z, then the new X, then the new Y), angles in
degrees. Y is up everywhere; the facing angle is about +Y, measured from +Z towards +X.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def euler_to_quat_xyzw(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """(..., len(order)) degrees, intrinsic ``order`` -> (..., 4) quaternions xyzw."""
    shape = angles_deg.shape[:-1]
    if len(order) == 0:
        out = np.zeros(shape + (4,))
        out[..., 3] = 1.0
        return out
    rot = Rotation.from_euler(order.upper(), angles_deg.reshape(-1, len(order)), degrees=True)
    return rot.as_quat().reshape(shape + (4,))


def quat_xyzw_to_euler(quat: np.ndarray, order: str) -> np.ndarray:
    """(..., 4) xyzw -> (..., 3) degrees in the intrinsic ``order`` (three axes)."""
    shape = quat.shape[:-1]
    rot = Rotation.from_quat(quat.reshape(-1, 4))
    # scipy warns on gimbal lock and still returns a valid decomposition.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        angles = rot.as_euler(order.upper(), degrees=True)
    return angles.reshape(shape + (3,))


def quat_xyzw_to_matrix(quat: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw -> (..., 3, 3)."""
    shape = quat.shape[:-1]
    return Rotation.from_quat(quat.reshape(-1, 4)).as_matrix().reshape(shape + (3, 3))


def matrix_to_quat_xyzw(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) xyzw."""
    shape = matrix.shape[:-2]
    return Rotation.from_matrix(matrix.reshape(-1, 3, 3)).as_quat().reshape(shape + (4,))


def yaw_matrix(angle: np.ndarray) -> np.ndarray:
    """(...,) radians about +Y -> (..., 3, 3); maps +Z to (sin a, 0, cos a)."""
    c, s = np.cos(angle), np.sin(angle)
    zero, one = np.zeros_like(angle), np.ones_like(angle)
    rows = [
        np.stack([c, zero, s], -1),
        np.stack([zero, one, zero], -1),
        np.stack([-s, zero, c], -1),
    ]
    return np.stack(rows, -2)


def rotate_y(vectors: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate (..., K, 3) vectors by (...,) radians about +Y (broadcast over K)."""
    c = np.cos(angle)[..., None]
    s = np.sin(angle)[..., None]
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], -1)
