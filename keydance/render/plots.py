"""Plots of the controls against what was generated: the root trajectory seen from above (the
paper's Figure 4) and the five velocity factors over time."""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write, check_output_path
from keydance.render.style import KEY_COLOUR, TARGET_COLOUR
from keydance.render.style import pyplot as _pyplot
from keydance.skeleton import NUM_PARTS, PART_NAMES


def plot_trajectory(path: str | os.PathLike, target: np.ndarray, generated: np.ndarray | Sequence[np.ndarray],
                    key_frames: Sequence[int] = (), title: str = "Root trajectory (top view)") -> Path:
    """Top-down target vs generated root path (the paper's Figure 4). target: (T, 3) cm;
    generated: (T, 3) or a list of candidates' (T, 3) paths (the first drawn boldest)."""
    plt = _pyplot()
    path = check_output_path(path, [])
    gens = [np.asarray(generated, float)] if np.ndim(generated) == 2 else [np.asarray(g, float) for g in generated]
    target = np.asarray(target, float)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.plot(target[:, 0], target[:, 2], "--", color=TARGET_COLOUR, lw=2, label="target")
    for i, g in enumerate(gens):
        ax.plot(g[:, 0], g[:, 2], color="#d08c00" if i == 0 else "#c9a866", lw=2 if i == 0 else 1,
                alpha=1 if i == 0 else 0.7, label="generated" if i == 0 else ("other variants" if i == 1 else None))
    keys = [int(k) for k in key_frames]
    if keys:
        ax.scatter(target[keys, 0], target[keys, 2], color=KEY_COLOUR, zorder=5, s=40, label="keyframes")
        for n, k in enumerate(keys):
            ax.annotate(f"K{n + 1}", (target[k, 0], target[k, 2]), textcoords="offset points", xytext=(6, 6),
                        color=KEY_COLOUR, fontsize=9)
    ax.scatter([gens[0][0, 0]], [gens[0][0, 2]], marker="o", facecolors="none", edgecolors="k", s=80, zorder=6,
               label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("z (cm)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    _save_fig(fig, path)
    return path


def plot_velocity_factors(path: str | os.PathLike, target: np.ndarray, generated: np.ndarray,
                          key_frames: Sequence[int] = (), fps: float | None = None) -> Path:
    """The five target vs generated velocity-factor curves (cm/frame), one panel per part;
    frame 0 (not a control) is left out. target, generated: (T, 5)."""
    plt = _pyplot()
    path = check_output_path(path, [])
    target = np.asarray(target, float)
    generated = np.asarray(generated, float)
    t = np.arange(len(target))
    fig, axes = plt.subplots(NUM_PARTS, 1, figsize=(8, 9), dpi=100, sharex=True)
    for i, (ax, part) in enumerate(zip(axes, PART_NAMES)):
        ax.plot(t[1:], target[1:, i], "--", color=TARGET_COLOUR, lw=1.5, label="target")
        ax.plot(t[1:], generated[1:, i], color="#d08c00", lw=1.5, label="generated")
        for k in key_frames:
            ax.axvline(k, color=KEY_COLOUR, lw=0.8, alpha=0.6)
        ax.set_ylabel(part.replace("_", " "), fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Velocity factors (cm/frame); keyframes in red")
    axes[-1].set_xlabel("frame" + (f" ({fps:g} fps)" if fps else ""))
    fig.tight_layout()
    _save_fig(fig, path)
    return path


def _save_fig(fig, path: Path) -> None:
    plt = _pyplot()
    buf = io.BytesIO()
    fmt = path.suffix.lower().lstrip(".") or "png"
    try:
        # the mark keydance.outputs knows its own plots by
        fig.savefig(buf, format=fmt, **({"metadata": {"Software": "keydance"}} if fmt == "png" else {}))
    except ValueError as err:
        plt.close(fig)
        raise KeydanceError(f"cannot write a plot in this format ({err})", path) from None
    plt.close(fig)
    with atomic_write(path) as fh:
        fh.write(buf.getvalue())
