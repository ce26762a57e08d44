"""Synthesis controls: the root trajectory and the five velocity factors over a whole dance.

Frames are numbered on the *output* timeline: frame 0 is the first keyframe, keyframe i sits at
``key_frames[i] = sum(lengths[:i])`` and the dance has ``T = sum(lengths) + 1`` frames. Every
control here is an array over those T frames, world frame, Y up, cm:

- trajectory: (T, 3) root-joint positions (the skeleton's ``root``), cm;
- factors: (T, 5) velocity factors (cm/frame) in ``PART_NAMES`` order; frame 0 is not a control.

Trajectory specs (``make_trajectory``; the shapes are drawn by ``keydance.synthesis.paths``), a
base optionally followed by ``+``-joined height profiles, e.g. ``spline+jump:30``:

- ``clip``: the reference clip's own root path between the keyframes (all keyframes from one
  clip, increasing frames); a segment whose length differs from its frame gap in the clip is
  resampled in time (its speeds, and the clip's velocity factors, scale by gap / length);
- ``spline``: a natural cubic spline through the keyframes' roots on x, z (a straight line for
  two keyframes), height interpolated linearly;
- ``line``: straight lines between consecutive keyframes' roots at constant speed;
- ``arc:R``: per segment a circular arc of radius R cm from root to root (R > 0 turns left,
  R < 0 right; half the distance between the roots must not exceed |R|); two keyframes at the
  same place give a full circle of radius |R|;
- a CSV file of ``frame,x,y,z`` rows (a header line is allowed) covering frames 0..T-1, linearly
  interpolated between the given frames;
- ``jump:H[:F]``: adds a parabolic height bump of H cm to each segment, spread over its middle F
  frames (default: the whole segment); ``squat:D[:F]`` lowers the root by up to D cm along a
  smooth (1 - cos) dip. Alone, they modify the default base (``clip`` if possible, else
  ``spline``).

Velocity factors: the reference clip's own, or a constant (the training data's median), or a
CSV curve (``read_velocity_curve``), then times a global ``velocity_scale`` and per-part
multipliers.
"""

from __future__ import annotations

import csv
import os
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError
from keydance.settings import Range
from keydance.skeleton import NUM_PARTS, PART_NAMES
from keydance.synthesis import paths

MIN_LENGTH = 5
MAX_LENGTH = 400

# The controls' ranges. Far wider than anything the models were trained on (a factor's 99th
# percentile is a few cm/frame, the training data spans a few metres), yet small enough that the
# network's float32 arithmetic stays finite: a control beyond them is refused in one line naming it.
#: frames between consecutive keyframes
LENGTH = Range(MIN_LENGTH, MAX_LENGTH, integer=True)
#: --velocity-scale, and each --part-scale multiplier
VELOCITY_SCALE = Range(0, 100)
PART_SCALE = Range(0, 100)
#: a velocity factor, cm/frame (--part-factors, a velocity curve); the product of the factors and
#: the scales is clamped to this, with a warning
FACTOR = Range(0, 1000)
#: a trajectory coordinate, cm (a trajectory CSV, the resulting root path): 1 km either way
COORD = Range(-1e5, 1e5)
#: an arc's radius, cm (either sign; not 0)
ARC_RADIUS = Range(-1e5, 1e5)
#: a jump's height or a squat's depth, cm
PROFILE = Range(0, 1e4, lo_open=True)
#: Keyframe roots and a user trajectory further apart than this (cm) are a contradiction.
KEY_ROOT_TOLERANCE = 5.0


class ControlWarning(UserWarning):
    """A control outside what the model was trained on, or contradicting the keyframes."""


def warn(message: str) -> None:
    warnings.warn(message, ControlWarning, stacklevel=2)


def key_frames_of(lengths, num_keyframes: int) -> np.ndarray:
    """(K,) output frame of each keyframe; checks the lengths (MIN_LENGTH..MAX_LENGTH each)."""
    lengths = list(lengths)
    if num_keyframes < 2:
        raise KeydanceError(f"need at least 2 keyframes, got {num_keyframes}")
    if len(lengths) != num_keyframes - 1:
        raise KeydanceError(f"{num_keyframes} keyframes need {num_keyframes - 1} segment length(s) "
                            f"(frames between consecutive keyframes), got {len(lengths)}")
    for i, n in enumerate(lengths):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n != int(n):
            raise KeydanceError(f"segment {i + 1} length must be a whole number of frames, got {n!r}")
        if n < 1:
            raise KeydanceError(f"segment {i + 1} length is {n} frames; a transition needs at least 1 "
                                f"frame (this model takes {MIN_LENGTH} to {MAX_LENGTH})")
        if not MIN_LENGTH <= n <= MAX_LENGTH:
            raise KeydanceError(f"segment {i + 1} length is {n} frames; lengths must be "
                                f"{MIN_LENGTH} to {MAX_LENGTH} frames")
    return np.concatenate([[0], np.cumsum(lengths)]).astype(int)


def segment_alpha(key_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per output frame: (T,) segment index and (T,) position a in [0, 1] within it."""
    T = int(key_frames[-1]) + 1
    t = np.arange(T)
    seg = np.clip(np.searchsorted(key_frames, t, side="right") - 1, 0, len(key_frames) - 2)
    a = (t - key_frames[seg]) / (key_frames[seg + 1] - key_frames[seg])
    return seg, a


# ----------------------------------------------------------------------------- parsing

def parse_part_values(text: str, what: str = "--part-scale", limits: Range | None = None) -> dict[str, float]:
    """``"right_arm=1.5,left_leg=1.5"`` -> {part: value}; unknown parts, bad numbers and values
    outside ``limits`` (default: any non-negative number) are errors."""
    out: dict[str, float] = {}
    for item in filter(None, (s.strip() for s in str(text).split(","))):
        if "=" not in item:
            raise KeydanceError(f"{what} item {item!r} must be PART=VALUE (parts: {', '.join(PART_NAMES)})")
        name, value = (s.strip() for s in item.split("=", 1))
        try:
            out[name] = float(value)
        except ValueError:
            raise KeydanceError(f"{what}: {value!r} for {name!r} is not a number") from None
    return check_parts(out, what, limits)


def check_parts(values: Mapping[str, float] | None, what: str = "part scale",
                limits: Range | None = None) -> dict[str, float]:
    """{part: value} with known parts and values in ``limits`` (default: non-negative numbers)."""
    values = dict(values or {})
    limits = limits or Range(0)
    for name, v in values.items():
        if name not in PART_NAMES:
            raise KeydanceError(f"{what}: unknown body part {name!r}; parts are {', '.join(PART_NAMES)}")
        limits.check(f"{what} {name}", v)
    return values


def _read_rows(path: Path, what: str) -> tuple[list[str] | None, list[tuple[int, list[float]]]]:
    """A small CSV of numbers: optional header, then rows; errors name the file and line."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise KeydanceError(f"{what} file not found", path) from None
    except (OSError, UnicodeDecodeError) as err:
        raise KeydanceError(f"cannot read {what} file ({err})", path) from None
    header, rows = None, []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
            continue
        try:
            rows.append((lineno, [float(c) for c in cells]))
        except ValueError:
            if header is None and not rows:
                header = [c.lower() for c in cells]
                continue
            raise KeydanceError(f"expected numbers, got {','.join(cells)[:60]!r}", path, lineno) from None
    if not rows:
        raise KeydanceError(f"{what} file has no rows of numbers", path)
    return header, rows


def _on_frames(path: Path, rows, columns: int, T: int, first: int, what: str,
               limits: Range | None = None) -> np.ndarray:
    """Rows of (frame, c1..cn) -> (T, n) linearly interpolated; must cover frames first..T-1; each
    value in ``limits`` where given."""
    for lineno, r in rows:
        if len(r) != columns + 1:
            raise KeydanceError(f"expected {columns + 1} columns (frame and {columns} values), got {len(r)}",
                                path, lineno)
        if not np.isfinite(r).all():
            raise KeydanceError("values must be finite", path, lineno)
        if limits is not None:
            for v in r[1:]:
                limits.check(f"{what} value", v, path, lineno)
    arr = np.array([r for _, r in rows])
    order = np.argsort(arr[:, 0], kind="stable")
    arr = arr[order]
    frames = arr[:, 0]
    if np.any(np.diff(frames) <= 0):
        dup = frames[1:][np.diff(frames) <= 0][0]
        raise KeydanceError(f"frame {dup:g} appears more than once", path)
    if frames[0] > first or frames[-1] < T - 1:
        raise KeydanceError(f"{what} covers frames {frames[0]:g}..{frames[-1]:g}, but the dance needs frames "
                            f"{first}..{T - 1} (frame 0 = the first keyframe)", path)
    t = np.arange(T, dtype=float)
    return np.stack([np.interp(t, frames, arr[:, 1 + c]) for c in range(columns)], axis=-1)


def read_trajectory_csv(path: str | os.PathLike, T: int) -> np.ndarray:
    """``frame,x,y,z`` rows (cm, world, frame 0 = first keyframe) -> (T, 3)."""
    path = Path(path)
    _, rows = _read_rows(path, "trajectory")
    return _on_frames(path, rows, 3, T, 0, "the trajectory file", COORD)


def read_velocity_curve(path: str | os.PathLike, T: int, default: np.ndarray) -> np.ndarray:
    """Velocity factors over time (cm/frame) -> (T, 5).

    Either ``frame`` and five columns in ``PART_NAMES`` order, or a header ``frame,<part>,...``
    naming any of the parts (the others keep ``default``, (T, 5)). Must cover frames 1..T-1.
    """
    path = Path(path)
    header, rows = _read_rows(path, "velocity curve")
    if header is None:
        values = _on_frames(path, rows, NUM_PARTS, T, 1, "the velocity curve", FACTOR)
        parts = list(PART_NAMES)
    else:
        if header[0] != "frame":
            raise KeydanceError(f"header must start with 'frame', got {header[0]!r}", path, 1)
        parts = header[1:]
        for p in parts:
            if p not in PART_NAMES:
                raise KeydanceError(f"unknown body part {p!r} in the header; parts are {', '.join(PART_NAMES)}",
                                    path, 1)
        if len(set(parts)) != len(parts) or not parts:
            raise KeydanceError("header must name each part at most once, and at least one", path, 1)
        values = _on_frames(path, rows, len(parts), T, 1, "the velocity curve", FACTOR)
    if (values < 0).any():
        raise KeydanceError("velocity factors are speeds and cannot be negative", path)
    out = np.array(default, dtype=float, copy=True)
    for c, p in enumerate(parts):
        out[:, PART_NAMES.index(p)] = values[:, c]
    return out


# ----------------------------------------------------------------------------- trajectories

def _parse_number(text: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise KeydanceError(f"trajectory {spec!r}: {text!r} is not a number") from None
    if not np.isfinite(v):
        raise KeydanceError(f"trajectory {spec!r}: {text!r} is not a finite number")
    return v


def parse_trajectory_spec(spec: str) -> tuple[str | None, list[tuple[str, float, int | None]]]:
    """``"spline+jump:30"`` -> ("spline", [("jump", 30.0, None)]); the base may be None."""
    base, mods = None, []
    parts = [p.strip() for p in str(spec).split("+")]
    if Path(str(spec)).suffix.lower() == ".csv" or (len(parts) == 1 and os.sep in str(spec)):
        return str(spec), []
    for k, p in enumerate(parts):
        name, _, rest = p.partition(":")
        name = name.lower()
        if name in ("jump", "squat"):
            bits = rest.split(":") if rest else []
            if not 1 <= len(bits) <= 2:
                raise KeydanceError(f"trajectory {p!r}: write {name}:CM or {name}:CM:FRAMES")
            amount = _parse_number(bits[0], p)
            if amount <= 0:
                raise KeydanceError(f"trajectory {p!r}: the {'height' if name == 'jump' else 'depth'} "
                                    f"must be positive (cm)")
            PROFILE.check(f"trajectory {p!r}: the {'height' if name == 'jump' else 'depth'} (cm)", amount)
            frames = None
            if len(bits) == 2:
                frames = _parse_number(bits[1], p)
                if frames < 2:
                    raise KeydanceError(f"trajectory {p!r}: the profile needs at least 2 frames")
                frames = int(min(frames, MAX_LENGTH))  # a profile spans one segment at most
            mods.append((name, amount, frames))
            continue
        if k != 0:
            raise KeydanceError(f"trajectory {spec!r}: only jump:H and squat:D may follow '+'")
        if name in ("clip", "spline", "line"):
            if rest:
                raise KeydanceError(f"trajectory {p!r}: {name} takes no value")
            base = name
        elif name == "arc":
            if not rest:
                raise KeydanceError("trajectory arc needs a radius in cm, e.g. arc:150 (negative turns right)")
            base = f"arc:{ARC_RADIUS.check(f'trajectory {p!r}: the radius (cm)', _parse_number(rest, p))}"
        elif p.lower().endswith(".csv"):
            base = p
        else:
            raise KeydanceError(f"unknown trajectory {p!r}; use clip, spline, line, arc:R, jump:H, squat:D, "
                                f"a base+jump:H combination or a .csv file of frame,x,y,z")
    return base, mods


def make_trajectory(spec: str | None, key_roots: np.ndarray, key_frames: np.ndarray, key_facing: np.ndarray,
                    clip_path: np.ndarray | None) -> tuple[np.ndarray, str]:
    """The target root path (T, 3) cm and the resolved spec.

    key_roots: (K, 3) keyframes' root positions; key_frames: (K,) output frames; key_facing: (K,)
    radians; clip_path: (T, 3) the reference clip's resampled root path, or None when the
    keyframes do not come from one clip in increasing order.
    """
    base, mods = parse_trajectory_spec(spec or ("clip" if clip_path is not None else "spline"))
    if base is None:
        base = "clip" if clip_path is not None else "spline"
    T = int(key_frames[-1]) + 1
    if base == "clip":
        if clip_path is None:
            raise KeydanceError("trajectory 'clip' needs every keyframe from one clip, in increasing frame "
                                "order; use spline, line, arc:R or a CSV file")
        path = np.array(clip_path, dtype=float, copy=True)
    elif base == "spline":
        path = paths.spline_path(key_roots, key_frames)
    elif base == "line":
        path = paths.line_path(key_roots, key_frames)
    elif base.startswith("arc:"):
        path = paths.arc_path(key_roots, key_frames, float(base[4:]), key_facing)
    else:
        path = read_trajectory_csv(base, T)
        far = np.linalg.norm(path[key_frames] - key_roots, axis=-1)
        for i in np.nonzero(far > KEY_ROOT_TOLERANCE)[0]:
            x, y, z = key_roots[i]
            warn(f"trajectory file passes {far[i]:.1f} cm from keyframe {i + 1}'s root ({x:.1f}, {y:.1f}, {z:.1f}) "
                 f"at frame {key_frames[i]}; the keyframe wins there, so the path jumps (the file is in world cm)")
    for kind, amount, frames in mods:
        path[:, 1] += paths.height_profile(kind, amount, frames, key_frames)
    if not (np.isfinite(path).all() and COORD.contains(np.abs(path).max())):
        far = float(np.abs(path).max()) if np.isfinite(path).all() else float("inf")
        raise KeydanceError(f"trajectory {spec or base!r} reaches {far:.3g} cm from the origin; the root path must "
                            f"stay within {COORD.hi:g} cm")
    resolved = "+".join([base] + [f"{k}:{a:g}" + (f":{f}" if f else "") for k, a, f in mods])
    return path, resolved


# ----------------------------------------------------------------------------- factors and checks

def scale_factors(base: np.ndarray, velocity_scale: float = 1.0,
                  part_scale: Mapping[str, float] | None = None) -> np.ndarray:
    """(T, 5) factors times a global and per-part multipliers (``VELOCITY_SCALE``,
    ``PART_SCALE``); a product above ``FACTOR``'s top is clamped to it, with a ControlWarning
    naming the part."""
    VELOCITY_SCALE.check("velocity scale", velocity_scale)
    scale = np.full(NUM_PARTS, float(velocity_scale))
    for name, s in check_parts(part_scale, "part scale", PART_SCALE).items():
        scale[PART_NAMES.index(name)] *= s
    out = base * scale
    top = out.max(axis=0) if len(out) else np.zeros(NUM_PARTS)
    for i in np.nonzero(top > FACTOR.hi)[0]:
        warn(f"velocity factor of {PART_NAMES[i]} clamped to {FACTOR.hi:g} cm/frame (the factors times the "
             f"velocity and part scales reach {top[i]:.3g})")
    return np.minimum(out, FACTOR.hi)


#: Speeds and factors are checked as means over this many frames (the controllers' window), so
#: that a clip's own single-frame peaks (1% of training frames are above the 99th percentile)
#: do not warn.
CHECK_WINDOW = 7


def window_mean(x: np.ndarray, n: int = CHECK_WINDOW) -> np.ndarray:
    """(T, D) -> (T - n + 1, D) moving mean (the whole mean when T < n)."""
    if len(x) < n:
        return x.mean(axis=0, keepdims=True)
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), x]), axis=0)
    return (c[n:] - c[:-n]) / n
