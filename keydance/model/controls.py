"""The controls a network may be given, and how training drops them (conditioning dropout).

A root path control takes one of ``PATH_MODES`` (the index is the flag a token reads): none (the
model predicts the root, as an offset from the straight line between the keys' roots), rough
(its horizontal path followed, the height the model's) or exact (followed in all three axes).
Velocity factors take one of ``FACTOR_MODES``: none, one speed per part for the transition, or a
curve. ``LEVELS`` names the combinations a person gives (SPEC 7b); ``keydance.synthesis.levels``
resolves them into request arrays. Nothing here imports torch (the CLI reads these names);
``keydance.model.control_inputs`` holds the network side.
"""

from __future__ import annotations

from dataclasses import dataclass

PATH_MODES = ("none", "rough", "exact")
FACTOR_MODES = ("none", "segment", "curve")
#: level -> (path form, factor form).
LEVELS = {"recorded": ("exact", "curve"), "speeds": ("exact", "segment"),
          "sketch": ("rough", "segment"), "keys": ("none", "none")}
DEFAULT_LEVEL = "recorded"


@dataclass
class ControlDropConfig:
    """How often training hands a window each form of each control (conditioning dropout, as
    classifier-free guidance trains one diffusion model for every condition): the shares are
    drawn per window, the path's and the factors' independently. Control-augmented windows
    (``train.vfac_aug``) always get the recorded path and a form of their scaled factors."""
    path_none: float = 0.45  # no path: the root is predicted from the keys
    path_rough: float = 0.2  # a rough path (a straight line, or the recorded one smoothed)
    vfac_none: float = 0.35  # no velocity factors
    vfac_segment: float = 0.35  # one speed per part for the whole transition (its mean)
    rough_smooth: float = 0.5  # share of rough paths that are the recorded path smoothed, not a line
