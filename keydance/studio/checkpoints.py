"""The checkpoints the studio serves, each loaded once on first use, and what the page draws a
checkpoint's skeleton with."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError
from keydance.skeleton import PART_NAMES, Skeleton
from keydance.studio.clips import unique_id
from keydance.studio.errors import StudioError


@dataclass
class CheckpointEntry:
    name: str
    path: Path
    model: object | None = None  # keydance.synthesis.pipeline.LoadedModel


class Checkpoints:
    """The checkpoints named on the command line, loaded once each on first use."""

    def __init__(self, paths):
        self.entries: dict[str, CheckpointEntry] = {}
        self.lock = threading.Lock()
        for p in paths:
            p = Path(p)
            if not p.is_file():
                raise KeydanceError("checkpoint not found", p)
            name = unique_id(p.stem, self.entries)
            self.entries[name] = CheckpointEntry(name, p.resolve())
        if not self.entries:
            raise KeydanceError("no checkpoint: pass --checkpoint CK")

    @property
    def default(self) -> str:
        return next(iter(self.entries))

    def get(self, name: str):
        entry = self.entries.get(name)
        if entry is None:
            raise StudioError(f"unknown checkpoint {str(name)[:80]!r}; this studio has "
                              f"{', '.join(self.entries)}", 404)
        with self.lock:
            if entry.model is None:
                from keydance.synthesis.pipeline import load_model

                entry.model = load_model(entry.path)
            return entry.model

    def load_all(self) -> None:
        """Load every checkpoint now, so that a damaged or foreign file is refused when the studio
        starts (a ``KeydanceError`` naming it), not at the page's first request."""
        for name in self.entries:
            self.get(name)

    def describe(self, name: str) -> dict:
        from keydance.synthesis.levels import serves

        model = self.get(name)
        skel = model.skeleton
        return {"name": name, "file": self.entries[name].path.name, "skeleton": skeleton_info(skel),
                "serves_predicted_path": bool(serves(model.net, "keys"))}


def skeleton_info(skel: Skeleton) -> dict:
    """What the page draws with: joints, bones, each joint's body part, the hips and shoulders."""
    part_of = [-1] * skel.num_joints
    w = skel.part_weights()
    for j in range(skel.num_joints):
        if w[:, j].max() > 0:
            part_of[j] = int(np.argmax(w[:, j]))
    lh, rh, ls, rs = skel.facing_indices
    return {"name": skel.name, "joints": list(skel.joints), "parents": [int(p) for p in skel.parents],
            "root": int(skel.root_index), "part_of": part_of, "parts": list(PART_NAMES),
            "hips": [int(lh), int(rh)], "shoulders": [int(ls), int(rs)],
            "head": [j for j, n in enumerate(skel.joints) if "head" in n.lower()]}
