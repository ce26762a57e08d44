"""Rotation helpers, one convention.

Quaternions are scalar-last ``(x, y, z, w)``, scipy's order, unit length. Rotation matrices
act on column vectors: ``v_world = R @ v_local``. Euler orders are BVH's: an intrinsic sequence
of upper-case axes such as ``"ZXY"`` (rotate about Z, then the new X, then the new Y), angles in
degrees. Y is up everywhere; the facing angle is about +Y, measured from +Z towards +X.
"""

from __future__ import annotations

import numpy as np

# scipy.spatial costs about 0.35 s to import, more than reading a whole BVH file, so the two
# helpers on the read path (Euler -> quaternion -> matrix) are plain numpy and scipy is imported
# only inside the helpers that need it (writing BVH, re-parenting joints).


def _quat_mul_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) xyzw quaternions (rotation b first, then a)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], -1)


def euler_to_quat_xyzw(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """(..., len(order)) degrees, intrinsic ``order`` -> (..., 4) quaternions xyzw.

    Intrinsic ``"ZXY"`` is R = Rz(a0) @ Rx(a1) @ Ry(a2), so q = qz * qx * qy.
    """
    angles_deg = np.asarray(angles_deg, np.float64)
    shape = angles_deg.shape[:-1]
    out = np.zeros(shape + (4,))
    out[..., 3] = 1.0
    half = np.deg2rad(angles_deg) / 2
    for k, axis in enumerate(order.upper()):
        q = np.zeros(shape + (4,))
        q[..., "XYZ".index(axis)] = np.sin(half[..., k])
        q[..., 3] = np.cos(half[..., k])
        out = _quat_mul_xyzw(out, q)
    return out


def quat_xyzw_to_euler(quat: np.ndarray, order: str) -> np.ndarray:
    """(..., 4) xyzw -> (..., 3) degrees in the intrinsic ``order`` (three axes)."""
    from scipy.spatial.transform import Rotation

    shape = quat.shape[:-1]
    rot = Rotation.from_quat(quat.reshape(-1, 4))
    # scipy warns on gimbal lock and still returns a valid decomposition.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        angles = rot.as_euler(order.upper(), degrees=True)
    return angles.reshape(shape + (3,))


def quat_xyzw_to_matrix(quat: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw (normalised here) -> (..., 3, 3)."""
    q = np.asarray(quat, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat_xyzw(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) xyzw."""
    from scipy.spatial.transform import Rotation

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
