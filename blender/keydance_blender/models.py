"""The shipped models and which one drives an armature best.

Plain Python (no bpy). A model drives an armature *directly* when the armature's bones are its
skeleton's joints, one for one (with a bone map's names), and *through joint positions*
(``retarget``) when it is a model of the melody points and the armature is a humanoid
(``humanoid.map_bones``). Each route's score is its fill's mean world joint error over the
in-between frames against the recording, as a share of Blender's own interpolation of the same
keys, at keys every 30, 60 and 120 frames (``scores.toml``, written by
``benchmarks/bench_blender_fill.py --scores``; docs/blender.md): lower is better, and 1.0 or more
does not beat Blender. An armature's score is the one at the measured gap nearest its own (the
median gap between its keyed frames).
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Collection
from dataclasses import dataclass

from .markers import CYPRUS_JOINTS, MELODY_JOINTS, SKELETONS

#: shipped file -> its skeleton (``markers.SKELETONS``)
SHIPPED = {"melody.pt": "melody", "melody-paper-network.pt": "melody", "cyprus.pt": "cyprus"}


SCORES_FILE = os.path.join(os.path.dirname(__file__), "scores.toml")


def load_scores(path: str = SCORES_FILE) -> dict[tuple[str, str, str], dict[int, float]]:
    """(file, route, armature kind) -> {gap: score}; {} without the file."""
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError):
        return {}
    return {(r["model"], r["route"], r["armature"]): dict(zip(r["gaps"], r["scores"])) for r in doc.get("score", [])}


def score_at(scores: dict[int, float] | None, gap: float) -> float | None:
    """The score at the measured gap nearest ``gap`` (on a log scale)."""
    if not scores:
        return None
    near = min(scores, key=lambda g: abs(math.log(g) - math.log(max(gap, 1.0))))
    return scores[near]


#: a score above this is within the spread between clips of Blender's own: no gain to show
BEATS_BLENDER_BELOW = 0.98


@dataclass
class Choice:
    checkpoint: str  # path
    route: str  # "direct" or "positions"
    score: float | None  # share of Blender's interpolation error (None: not measured)
    gap: float = 60.0  # the armature's keys are this many frames apart (median)
    skeleton: str = ""  # the model's skeleton (``markers.SKELETONS``), for the positions route

    @property
    def beats_blender(self) -> bool:
        return self.score is not None and self.score < BEATS_BLENDER_BELOW

    def describe(self) -> str:
        how = "joint for joint" if self.route == "direct" else "through joint positions"
        score = ("not measured" if self.score is None
                 else f"{self.score:.2f} of Blender's error at keys {self.gap:g} frames apart")
        return f"{os.path.basename(self.checkpoint)}, {how} ({score})"


def default_folder(executable: str) -> str:
    """The shipped models beside a keydance checkout's executable (.venv/bin/keydance -> checkpoints/)."""
    if not executable:
        return ""
    here = os.path.dirname(os.path.realpath(executable)) if os.path.isfile(executable) else os.path.dirname(executable)
    return os.path.normpath(os.path.join(here, "..", "..", "checkpoints"))


def drives_directly(joints: Collection[str], bones: Collection[str]) -> bool:
    """The armature's bones are the skeleton's joints, one for one."""
    return set(joints) == set(bones)


def armature_kind(bones: Collection[str]) -> str:
    """'melody' or 'cyprus' for an armature with a shipped skeleton's joints as its bones (a
    melody rig keeps branch bones too), else 'humanoid'."""
    if set(MELODY_JOINTS) <= set(bones):
        return "melody"
    return "cyprus" if set(bones) == set(CYPRUS_JOINTS) else "humanoid"


def candidates(folder: str, bones: Collection[str], humanoid: bool, gap: float = 60.0) -> list[Choice]:
    """The shipped models in ``folder`` that can drive an armature with these (renamed) bones,
    best first at keys ``gap`` frames apart."""
    kind = armature_kind(bones)
    scores = load_scores()
    out = []
    for name, skeleton in SHIPPED.items():
        path = os.path.join(folder, name)
        if not os.path.isfile(path):
            continue
        direct = drives_directly(SKELETONS[skeleton].joints, bones) or kind == skeleton
        routes = (["direct"] if direct else []) + (["positions"] if humanoid and not direct and kind != "melody"
                                                     else [])
        out += [Choice(path, r, score_at(scores.get((name, r, kind)), gap), gap, skeleton) for r in routes]
    return sorted(out, key=lambda c: (c.score is None, c.score if c.score is not None else 0.0))
