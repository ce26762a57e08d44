"""Poses and root paths of the studio's segments: a mirrored key pose, the "keys" path (a
cubic Hermite spline through the keys' roots with Catmull-Rom tangents in frame time, so moving
one key changes only the segments next to it and their neighbours) and a drawn path."""

from __future__ import annotations

import numpy as np

from keydance.skeleton import Skeleton
from keydance.synthesis.paths import catmull_rom


def mirror_pose(pose: np.ndarray, skel: Skeleton, plane_of: np.ndarray | None = None) -> np.ndarray:
    """(J, 3) pose with left and right swapped: reflected about the vertical plane through the
    root of ``plane_of`` (default the pose itself) along its facing, then the partners swapped."""
    ref = pose if plane_of is None else plane_of
    lh, rh, ls, rs = skel.facing_indices
    across = (ref[lh] - ref[rh]) + (ref[ls] - ref[rs])
    n = np.array([across[0], 0.0, across[2]])
    norm = np.linalg.norm(n)
    n = np.array([1.0, 0.0, 0.0]) if norm < 1e-9 else n / norm
    root = ref[skel.root_index]
    d = (pose - root) @ n
    out = pose - 2.0 * d[:, None] * n[None]
    return out[skel.mirror_indices()]


def hermite_path(roots: np.ndarray, times: np.ndarray, i: int) -> np.ndarray:
    """(N+1, 3): segment i, frames times[i]..times[i+1], of the C1 Catmull-Rom spline through the
    keys' roots on the floor (x, z; ``keydance.synthesis.paths.catmull_rom``), height linear."""
    t = np.asarray(times, float)
    roots = np.asarray(roots, float)
    frames = np.arange(t[i], t[i + 1] + 1)
    s = (frames - t[i]) / (t[i + 1] - t[i])
    out = np.empty((len(frames), 3))
    out[:, [0, 2]] = catmull_rom(t, roots[:, [0, 2]], frames)
    out[:, 1] = roots[i][1] + s * (roots[i + 1][1] - roots[i][1])
    return out


def drawn_path(root1: np.ndarray, root2: np.ndarray, points, N: int) -> np.ndarray:
    """(N+1, 3): from root1 through the drawn (x, z) points to root2 at constant speed (a
    Catmull-Rom curve through them, resampled by arc length); height linear."""
    P = np.array([[root1[0], root1[2]]] + [list(p) for p in points] + [[root2[0], root2[2]]], float)
    if len(P) > 2:
        ext = np.concatenate([2 * P[:1] - P[1:2], P, 2 * P[-1:] - P[-2:-1]])
        dense = []
        u = np.linspace(0, 1, 24, endpoint=False)[:, None]
        for k in range(1, len(ext) - 2):
            p0, p1, p2, p3 = ext[k - 1], ext[k], ext[k + 1], ext[k + 2]
            dense.append(0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2
                                + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3))
        dense.append(P[-1:])
        P = np.concatenate(dense)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    a = np.arange(N + 1) / N
    target = a * s[-1] if s[-1] > 1e-9 else np.zeros(N + 1)
    out = np.empty((N + 1, 3))
    if s[-1] > 1e-9:
        out[:, 0] = np.interp(target, s, P[:, 0])
        out[:, 2] = np.interp(target, s, P[:, 1])
    else:
        out[:, 0], out[:, 2] = P[0, 0], P[0, 1]
    out[:, 1] = root1[1] + a * (root2[1] - root1[1])
    out[0], out[-1] = root1, root2
    return out
