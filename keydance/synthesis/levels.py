"""The levels of control a person gives (SPEC 7b), and the request arrays each one makes.

A level says which root path and which velocity factors the method is handed:

| level | root path | velocity factors |
| --- | --- | --- |
| ``recorded`` (the paper's protocol) | the clip's, per frame (``exact``) | the clip's, per frame (``curve``) |
| ``speeds`` | the clip's, per frame | each part's mean over frames k1+1..k2 (``segment``) |
| ``sketch`` | a straight line, frame-uniform between the keys' roots (``rough``) | each part's mean |
| ``keys`` | none: the model predicts it (``none``), the keys' roots exact | none |

``resolve`` turns a level and what the person has (a path, factors, speeds per part) into one
transition's control arrays in one pass; the evaluation and the product both call it, so a level
means the same everywhere. Only the five means are read from the in-between frames at ``sketch``,
those and the root path at ``speeds``, nothing at ``keys``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from keydance.errors import KeydanceError
from keydance.model.controls import DEFAULT_LEVEL, FACTOR_MODES, LEVELS, PATH_MODES  # noqa: F401 - this module's API
from keydance.skeleton import NUM_PARTS
from keydance.synthesis import controls
from keydance.synthesis.paths import line_path


def check_level(level: str, source=None) -> str:
    if level not in LEVELS:
        raise KeydanceError(f"unknown control level {level!r}; choose {', '.join(LEVELS)}", source)
    return level


def straight_line(root1: np.ndarray, root2: np.ndarray, length: int) -> np.ndarray:
    """(N+1, 3): the frame-uniform straight line from root1 to root2 (both ends exact;
    ``paths.line_path`` of the two keys)."""
    return line_path(np.stack([root1, root2]).astype(np.float64), np.array([0, int(length)]))


@dataclass
class Controls:
    """One transition's resolved controls: the arrays a request carries and their forms."""

    trajectory: np.ndarray  # (N+1, 3) world cm (for path "none": the straight line, a placeholder)
    factors: np.ndarray  # (N+1, 5) cm/frame (for factors "none": zeros)
    path_mode: str
    factor_mode: str


def resolve(level: str, root1: np.ndarray, root2: np.ndarray, length: int,
            trajectory: np.ndarray | None = None, factors: np.ndarray | None = None,
            speeds: np.ndarray | None = None) -> Controls:
    """The controls of one transition of ``length`` frames at ``level``.

    root1, root2: the keys' roots (3,). trajectory: (N+1, 3), read at ``recorded`` and
    ``speeds``. factors: (N+1, 5) per-frame factors, read at ``recorded``, and at ``speeds`` and
    ``sketch`` for their means over frames 1..N unless ``speeds`` (5,) gives the per-part speeds."""
    path_mode, factor_mode = LEVELS[check_level(level)]
    if path_mode == "exact":
        if trajectory is None:
            raise KeydanceError(f"control level {level!r} needs a per-frame root path")
        traj = np.asarray(trajectory, np.float64)
    else:
        traj = straight_line(root1, root2, length)
    if factor_mode == "none":
        fac = np.zeros((length + 1, NUM_PARTS))
    elif factor_mode == "segment":
        if speeds is None:
            if factors is None:
                raise KeydanceError(f"control level {level!r} needs a speed per body part")
            speeds = np.asarray(factors, np.float64)[1:].mean(0)
        fac = np.broadcast_to(np.asarray(speeds, np.float64), (length + 1, NUM_PARTS)).copy()
    else:
        if factors is None:
            raise KeydanceError(f"control level {level!r} needs per-frame velocity factors")
        fac = np.asarray(factors, np.float64)
    return Controls(traj, fac, path_mode, factor_mode)


def serves(net, level: str) -> bool:
    """Whether a network can be given ``level``: one trained with every control optional serves
    all; any other takes a path and factors as given, so it serves every level but ``keys``."""
    if LEVELS[check_level(level)][0] != "none":
        return True
    return bool(getattr(getattr(net, "cfg", None), "controls", False))


def check_serves(net, level: str, source=None) -> None:
    if not serves(net, level):
        raise KeydanceError(f"this checkpoint cannot serve control level {level!r}: it needs a root path "
                            f"and velocity factors (a model trained with model.controls serves every level)", source)


class ResolvedControls(NamedTuple):
    """A request's controls resolved in one pass: the arrays and the forms the network gets."""

    path: np.ndarray  # (T, 3) cm, world: the root path (where path_mode is "none", a placeholder)
    spec: str  # the trajectory as the summary names it
    factors: np.ndarray  # (T, 5) cm/frame (where factor_mode is "none", the training median)
    path_mode: str  # keydance.synthesis.levels.PATH_MODES
    factor_mode: str  # keydance.synthesis.levels.FACTOR_MODES


def resolve_request(keys, key_frames: np.ndarray, skel, key_facing: np.ndarray, trajectory: str | None,
                    clip_path: np.ndarray | None, factors: np.ndarray, clip_factors: bool, factor_options: tuple,
                    optional: bool = False, level: str | None = None) -> ResolvedControls:
    """A whole ``synthesize`` request's controls in one pass: the trajectory through the keys'
    roots (``keydance.synthesis.controls.make_trajectory``; ``clip_path`` the keys' clip's own,
    if they come from one clip in order), the target ``factors`` (T, 5), and their forms.
    ``clip_factors``: whether ``factors`` start from the clip's own; ``factor_options``:
    (part_factors, velocity_curve, velocity_scale, part_scale) as the person gave them.

    With a model that takes every control optionally (``optional``), what the person did not
    give is left to it: keys from different clips (or poses) and no ``trajectory``: no path, the
    model predicts it; a drawn path (line, spline, arc) is followed roughly (its height is the
    model's), the clip's path or one with a jump or squat exactly; no factor option and no
    reference clip: no factors; scales or part factors: one speed per part and segment; a
    velocity curve or the clip's own factors: the curve. Any other model gets every control.
    ``level`` (``LEVELS``) sets the forms outright."""
    key_roots = np.stack([k.pose for k in keys])[:, skel.root_index]
    path, spec = controls.make_trajectory(trajectory, key_roots, key_frames, key_facing, clip_path)
    path[key_frames] = key_roots  # the keyframes' roots are where the path must pass
    if level is not None:
        path_mode, factor_mode = LEVELS[check_level(level)]
        return ResolvedControls(path, "predicted by the model" if path_mode == "none" else spec, factors,
                                path_mode, factor_mode)
    if not optional:
        return ResolvedControls(path, spec, factors, "exact", "curve")
    part_factors, velocity_curve, velocity_scale, part_scale = factor_options
    if trajectory is None and clip_path is None:
        path_mode, spec = "none", "predicted by the model"
    elif "jump" in spec or "squat" in spec or not _is_drawn(spec):  # the clip's, a file's, a height profile
        path_mode = "exact"
    else:
        path_mode = "rough"
    if clip_factors or velocity_curve is not None:
        factor_mode = "curve"
    elif part_factors or part_scale or velocity_scale != 1.0:
        factor_mode = "segment"
    else:
        factor_mode = "none"
    return ResolvedControls(path, spec, factors, path_mode, factor_mode)


def _is_drawn(spec: str) -> bool:
    """A generated path's spec (line, spline, arc), not a file of points."""
    return spec.split(":")[0].split("+")[0] in ("line", "spline", "arc")
