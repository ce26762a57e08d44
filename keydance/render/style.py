"""What every picture shares: the paper's Figure 1 colours (keyframe poses red, generated
poses yellow), matplotlib's headless backend, the bone list of a parent array."""

from __future__ import annotations

from collections.abc import Sequence

KEY_COLOUR = "#e0302a"
GEN_COLOUR = "#f5c518"
TARGET_COLOUR = "#5b8fd6"
BACKGROUND = "#1d2126"


def pyplot():
    """matplotlib.pyplot on the Agg backend, imported on first use (importing keydance stays fast)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def bones(parents: Sequence[int]) -> list[tuple[int, int]]:
    return [(j, int(p)) for j, p in enumerate(parents) if p >= 0]
