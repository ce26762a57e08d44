"""A self-contained HTML viewer of a dance: one file, no network (the page is ``viewer.html``
beside this module, with the motion filled in as JSON)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import numpy as np

from keydance.errors import atomic_write, check_output_path
from keydance.render.style import bones as _bones


def write_html(path: str | os.PathLike, positions: np.ndarray, parents: Sequence[int], fps: float,
               key_frames: Sequence[int] = (), target_trajectory: np.ndarray | None = None, root_index: int = 0,
               joints: Sequence[str] = (), title: str = "keydance") -> Path:
    """A self-contained HTML viewer (no network): the dance on a canvas with orbit (drag),
    zoom (wheel), play/pause (button or space), a scrub slider with the keyframes marked on the
    timeline (click a marker to jump), arrow keys to step. When it has drawn its first frame
    it sets ``data-drawn="1"`` on <body>."""
    path = check_output_path(path, [])
    pos = np.asarray(positions, float)
    data = dict(
        title=str(title), fps=float(fps), frames=len(pos), joints=list(joints),
        bones=[[c, p] for c, p in _bones(parents)], keys=sorted(int(k) for k in key_frames),
        root=int(root_index),
        # cm, one decimal: the file stays small and nothing visible is lost
        pos=np.round(pos.reshape(len(pos), -1), 1).tolist(),
        target=None if target_trajectory is None else np.round(np.asarray(target_trajectory, float), 1).tolist(),
    )
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    html = resources.files("keydance.render").joinpath("viewer.html").read_text(encoding="utf-8").replace("__TITLE__", _escape(title)).replace("__DATA__", blob)
    with atomic_write(path, "w") as fh:
        fh.write(html)
    return path


def _escape(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
