"""Root path shapes through the keyframes' roots on the output timeline (frame 0 = the first
keyframe, keyframe i at ``key_frames[i]``): lines, a spline, circular arcs, and height
profiles. key_roots: (K, 3) cm, world frame, Y up; every path is (T, 3) cm with
``T = key_frames[-1] + 1``. ``keydance.synthesis.controls.make_trajectory`` combines them.

``catmull_rom`` is the local C1 spline through values at key frames: the chain protocol's
spline baseline fills with it, and the studio's "keys" path is it (a key's move changes only the
segments beside it and their neighbours, where ``spline_path``, a natural spline, moves
everywhere)."""

from __future__ import annotations

import numpy as np

from keydance.errors import KeydanceError


def left_of(direction_xz: np.ndarray) -> np.ndarray:
    """(..., 2) x, z direction -> (..., 2) unit vector to its left (Y up; facing +Z, left is +X)."""
    d = np.stack([direction_xz[..., 1], -direction_xz[..., 0]], -1)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return d / np.where(n < 1e-9, 1.0, n)


def line_path(key_roots: np.ndarray, key_frames: np.ndarray) -> np.ndarray:
    """(T, 3): straight lines between consecutive keyframes' roots at constant speed."""
    t = np.arange(key_frames[-1] + 1)
    return np.stack([np.interp(t, key_frames, key_roots[:, c]) for c in range(3)], -1)


def spline_path(key_roots: np.ndarray, key_frames: np.ndarray) -> np.ndarray:
    """(T, 3): a natural cubic spline through the roots on x, z (a line for two keyframes),
    height interpolated linearly."""
    out = line_path(key_roots, key_frames)
    if len(key_frames) >= 3:
        from scipy.interpolate import CubicSpline

        t = np.arange(key_frames[-1] + 1)
        cs = CubicSpline(key_frames, key_roots[:, [0, 2]], bc_type="natural")
        out[:, [0, 2]] = cs(t)
    return out


def arc_path(key_roots: np.ndarray, key_frames: np.ndarray, radius: float, key_facing: np.ndarray) -> np.ndarray:
    """(T, 3): per segment a circular arc of ``radius`` cm from root to root (> 0 turns left, < 0
    right), a full circle where two keyframes share a place (starting along ``key_facing`` (K,)
    rad); height interpolated linearly."""
    if radius == 0:
        raise KeydanceError("trajectory arc radius must not be 0 (use 'line' for a straight path)")
    out = line_path(key_roots, key_frames)
    r = abs(radius)
    for i in range(len(key_frames) - 1):
        f0, f1 = key_frames[i], key_frames[i + 1]
        a = np.arange(f1 - f0 + 1) / (f1 - f0)
        p0, p1 = key_roots[i, [0, 2]], key_roots[i + 1, [0, 2]]
        chord = p1 - p0
        c = float(np.linalg.norm(chord))
        if c < 1.0:
            # Back to the same place: a full loop, starting in the keyframe's facing direction.
            fwd = np.array([np.sin(key_facing[i]), np.cos(key_facing[i])])
            centre = p0 + np.sign(radius) * r * left_of(fwd)
            start = np.arctan2(*(p0 - centre)[::-1])
            sweep = 2 * np.pi * np.sign(radius) * -1.0
        else:
            if r < c / 2 - 1e-9:
                raise KeydanceError(f"trajectory arc:{radius:g}: keyframes {i + 1} and {i + 2} are {c:.1f} cm apart, "
                                    f"more than the arc's diameter {2 * r:.1f} cm; use a radius of at least "
                                    f"{c / 2:.1f} cm")
            h = np.sqrt(max(r * r - (c / 2) ** 2, 0.0))
            centre = (p0 + p1) / 2 + np.sign(radius) * h * left_of(chord)
            start = np.arctan2(*(p0 - centre)[::-1])
            end = np.arctan2(*(p1 - centre)[::-1])
            # The minor arc, turning the way the sign asks (left turns are clockwise in x-z atan2 terms).
            # Wrapped to (-pi, pi], not kinematics.shortest_turn's [-pi, pi): a half circle keeps its side.
            sweep = np.angle(np.exp(1j * (end - start)))
        ang = start + a * sweep
        out[f0:f1 + 1, 0] = centre[0] + r * np.cos(ang)
        out[f0:f1 + 1, 2] = centre[1] + r * np.sin(ang)
    return out


def height_profile(kind: str, amount: float, frames: int | None, key_frames: np.ndarray) -> np.ndarray:
    """(T,) height change: per segment a bump (jump) or dip (squat) over its middle frames."""
    T = int(key_frames[-1]) + 1
    out = np.zeros(T)
    for i in range(len(key_frames) - 1):
        f0, f1 = int(key_frames[i]), int(key_frames[i + 1])
        n = f1 - f0
        width = n if frames is None else min(int(frames), n)
        s0 = f0 + (n - width) // 2
        s = (np.arange(width + 1)) / width
        if kind == "jump":
            out[s0:s0 + width + 1] += amount * 4 * s * (1 - s)
        else:
            out[s0:s0 + width + 1] -= amount * (1 - np.cos(2 * np.pi * s)) / 2
    return out


def catmull_rom(times: np.ndarray, values: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """The C1 cubic Catmull-Rom spline through (times[i], values[i]) at ``frames``.

    times: (K,) increasing, K >= 2; values: (K, ...); frames: (F,) within [times[0], times[-1]].
    Inner tangents are central differences over the neighbouring keys, end tangents one-sided
    (the end segment's chord); with equal spacing this is the uniform Catmull-Rom spline.
    Returns (F, ...)."""
    t = np.asarray(times, np.float64)
    p = np.asarray(values, np.float64)
    x = np.asarray(frames, np.float64)
    m = np.empty_like(p)  # tangents, value per frame
    m[1:-1] = (p[2:] - p[:-2]) / (t[2:] - t[:-2]).reshape(-1, *[1] * (p.ndim - 1))
    m[0] = (p[1] - p[0]) / (t[1] - t[0])
    m[-1] = (p[-1] - p[-2]) / (t[-1] - t[-2])
    i = np.clip(np.searchsorted(t, x, side="right") - 1, 0, len(t) - 2)
    h = t[i + 1] - t[i]
    s = (x - t[i]) / h
    shape = (-1, *[1] * (p.ndim - 1))
    s, h = s.reshape(shape), h.reshape(shape)
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    return h00 * p[i] + h10 * h * m[i] + h01 * p[i + 1] + h11 * h * m[i + 1]
