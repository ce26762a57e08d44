"""Poses and root paths of the studio's segments: a mirrored key pose, the "keys" path (a
cubic Hermite spline through the keys' roots with Catmull-Rom tangents in frame time, so moving
one key changes only the segments next to it and their neighbours) and a drawn path."""

from __future__ import annotations

import numpy as np

from keydance.skeleton import Skeleton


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
    """(N+1, 3): segment i of a C1 spline through the keys' roots (x, z: cubic Hermite with
    Catmull-Rom tangents in frame time; height linear), frames times[i]..times[i+1]."""
    t = np.asarray(times, float)
    P = np.asarray(roots, float)[:, [0, 2]]
    K = len(P)

    def tangent(k: int) -> np.ndarray:
        if K < 2:
            return np.zeros(2)
        a, b = max(k - 1, 0), min(k + 1, K - 1)
        return (P[b] - P[a]) / (t[b] - t[a])

    N = int(t[i + 1] - t[i])
    s = np.arange(N + 1) / N
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    xz = (h00[:, None] * P[i] + h10[:, None] * N * tangent(i) + h01[:, None] * P[i + 1]
          + h11[:, None] * N * tangent(i + 1))
    out = np.empty((N + 1, 3))
    out[:, 0], out[:, 2] = xz[:, 0], xz[:, 1]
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
