"""``keydance demo``: a dance from nothing but the shipped model.

The checkpoint carries a stretch of one clip (``ck["examples"]``: name, the split it belongs to,
and (300, J, 3) global positions); a shipped model's is a test clip (``keydance slim --example``). The demo takes three of its frames as keyframes (0, L, 2L with L = 100 by
default), the clip's own root path and velocity factors as controls, and writes the dance and
its pictures into one folder.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError

#: Where the repository keeps its trained model (beside the package).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "melody.pt"


def run_demo(checkpoint: str | os.PathLike | None = None, out: str | os.PathLike = "keydance-demo",
             length: int = 100, gif: bool = True) -> list[Path]:
    """Write demo.bvh (and demo.npz, the exact positions, for a points skeleton), demo.gif,
    demo.html, trajectory.png and velocity_factors.png into ``out``; returns the paths written."""
    from keydance.checkpoint import load_checkpoint
    from keydance.motion import Motion
    from keydance.render.previews import write_previews
    from keydance.skeleton import Skeleton
    from keydance.synthesis.pipeline import DEFAULT_FPS, FALLBACK_FPS, summary_lines, synthesize

    path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    if checkpoint is None and not path.is_file():
        raise KeydanceError("no model yet: the trained checkpoint is not in the repository (expected here); "
                            "train one with `keydance train` and pass --checkpoint", path)
    ck = load_checkpoint(path)
    ex = ck.get("examples") or {}
    if "positions" not in ex:
        raise KeydanceError("this checkpoint carries no example clip for the demo", path)
    skel = Skeleton.from_dict(ck["skeleton"])
    pos = np.asarray(ex["positions"], dtype=float)
    T = len(pos)
    n = int(min(length, (T - 1) // 2))
    if n < 5:
        raise KeydanceError(f"the checkpoint's example clip has only {T} frames; the demo needs at least 11", path)
    fps = float(ex.get("fps", DEFAULT_FPS.get(skel.name, FALLBACK_FPS)))
    clip = Motion.from_positions(pos, skel.joints, skel.parents, fps, skeleton=skel,
                                 source=str(ex.get("name", "example")))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise KeydanceError("demo output must be a folder", out)
    out.mkdir(parents=True, exist_ok=True)
    result = synthesize(ck, [(clip, 0), (clip, n), (clip, 2 * n)], [n, n])
    # A points skeleton's data has no rotations: its BVH is on a rig (keydance.synthesis.rig), and the npz keeps
    # the positions as the network gave them, with the controls.
    exts = [".bvh"] if skel.representation == "rotations" else [".npz", ".bvh"]
    written = [result.save(out / f"demo{ext}") for ext in exts]
    written += write_previews(result, gif=out / "demo.gif" if gif else None, html=out / "demo.html", plots=out)
    (out / "summary.txt").write_text(
        f"keyframes: frames {_frames(ex, n)} of {_SPLIT_NAMES.get(ex.get('split', 'train'), 'a')} clip "
        f"{ex.get('name', '?')}; controls: its own root path and velocity factors\n" + "\n".join(summary_lines(result)) + "\n")
    written.append(out / "summary.txt")
    return written


_SPLIT_NAMES = {"train": "training", "val": "validation", "test": "test"}


def _frames(ex: dict, n: int) -> str:
    k = int(ex.get("start", 0))
    return f"{k}, {k + n}, {k + 2 * n}"
