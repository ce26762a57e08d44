"""The pictures of one synthesis result: GIF / MP4 / HTML of a candidate and its control plots."""

from __future__ import annotations

import os
from pathlib import Path

from keydance.errors import KeydanceError
from keydance.render.animation import write_gif, write_mp4
from keydance.render.plots import plot_trajectory, plot_velocity_factors
from keydance.render.viewer import write_html
from keydance.synthesis.pipeline import Synthesis


def write_previews(result: Synthesis, gif: str | os.PathLike | None = None, mp4: str | os.PathLike | None = None,
                   html: str | os.PathLike | None = None, plots: str | os.PathLike | None = None,
                   variant: int = 0) -> list[Path]:
    """GIF / MP4 / HTML of one candidate, and into folder ``plots``: trajectory.png (target and
    every candidate's generated root path, top view) and velocity_factors.png."""
    cand = result.candidates[variant]
    m = cand.motion
    pos = m.positions  # the exported motion, in its own joint order
    root = m.joints.index(result.skeleton.root)
    common = dict(positions=pos, parents=m.parents, fps=result.fps, key_frames=result.key_frames,
                  target_trajectory=cand.trajectory, root_index=root)
    title = f"keydance · {result.skeleton.name} · {len(result.keyframes)} keyframes"
    written = []
    if gif:
        written.append(write_gif(gif, title=title, **common))
    if mp4:
        written.append(write_mp4(mp4, title=title, **common))
    if html:
        written.append(write_html(html, joints=m.joints, title=title, **common))
    if plots:
        folder = Path(plots)
        if folder.exists() and not folder.is_dir():
            raise KeydanceError("--plots must be a folder", folder)
        folder.mkdir(parents=True, exist_ok=True)
        r = result.skeleton.root_index
        written.append(plot_trajectory(folder / "trajectory.png", cand.trajectory,
                                              [c.positions[:, r] for c in [cand] + [c for c in result.candidates
                                                                                    if c is not cand]],
                                              result.key_frames))
        written.append(plot_velocity_factors(folder / "velocity_factors.png", cand.target_factors,
                                                    cand.generated_factors, result.key_frames, result.fps))
    return written
