"""The shipped models, what each can do, and which one drives an armature best.

Plain Python (no bpy). Where the shipped models are, and what each one serves, is the keydance
executable's answer (``keydance models --json``, run by ``query`` and kept per executable and
paths), wherever keydance is installed. A model drives an armature *directly* when the armature's bones are its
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

import json
import math
import os
import subprocess
import tempfile
import tomllib
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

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
    predicts_path: bool | None = None  # serves keydance's ``keys`` level (None: not known)

    @property
    def beats_blender(self) -> bool:
        return self.score is not None and self.score < BEATS_BLENDER_BELOW

    def describe(self) -> str:
        how = "joint for joint" if self.route == "direct" else "through joint positions"
        score = ("not measured" if self.score is None
                 else f"{self.score:.2f} of Blender's error at keys {self.gap:g} frames apart")
        return f"{os.path.basename(self.checkpoint)}, {how} ({score})"


def drives_directly(joints: Collection[str], bones: Collection[str]) -> bool:
    """The armature's bones are the skeleton's joints, one for one."""
    return set(joints) == set(bones)


def armature_kind(bones: Collection[str]) -> str:
    """'melody' or 'cyprus' for an armature with a shipped skeleton's joints as its bones (a
    melody rig keeps branch bones too), else 'humanoid'."""
    if set(MELODY_JOINTS) <= set(bones):
        return "melody"
    return "cyprus" if set(bones) == set(CYPRUS_JOINTS) else "humanoid"


def candidates(folder: str | Sequence[dict], bones: Collection[str], humanoid: bool,
               gap: float = 60.0) -> list[Choice]:
    """The shipped models that can drive an armature with these (renamed) bones, best first at
    keys ``gap`` frames apart: those in ``folder`` (a folder, by their file names), or those of a
    ``keydance models`` listing (``Listing.models``: their skeletons and whether each predicts
    the path are keydance's)."""
    kind = armature_kind(bones)
    scores = load_scores()
    if isinstance(folder, str):
        found = [{"name": n, "path": os.path.join(folder, n), "skeleton": k} for n, k in SHIPPED.items()
                 if os.path.isfile(os.path.join(folder, n))]
    else:
        found = [m for m in folder if m.get("name") in SHIPPED and "error" not in m]
    out = []
    for m in found:
        name, skeleton = m["name"], m.get("skeleton") or SHIPPED[m["name"]]
        if skeleton not in SKELETONS:
            continue
        direct = drives_directly(SKELETONS[skeleton].joints, bones) or kind == skeleton
        routes = (["direct"] if direct else []) + (["positions"] if humanoid and not direct and kind != "melody"
                                                     else [])
        out += [Choice(m["path"], r, score_at(scores.get((name, r, kind)), gap), gap, skeleton,
                       m.get("predicts_path")) for r in routes]
    return sorted(out, key=lambda c: (c.score is None, c.score if c.score is not None else 0.0))


# ----- asking keydance: ``keydance models --json [PATH ...]`` -----


@dataclass
class Listing:
    """``keydance models --json``'s answer: the folder it listed and its models' facts (path,
    name, version, skeleton, family, levels, predicts_path), or why there is none."""

    folder: str | None = None
    models: list[dict] = field(default_factory=list)
    error: str = ""

    def model(self, path: str) -> dict | None:
        """The facts of the model at ``path``, if listed."""
        want = os.path.realpath(path)
        return next((m for m in self.models if os.path.realpath(m.get("path", "")) == want), None)


_ANSWERS: dict[tuple, Listing] = {}  # (executable, paths, their stamps) -> its answer
_RUNNING: dict[tuple, tuple] = {}  # the same key -> (the process, its stdout and stderr files)


def _stamp(path: str) -> tuple:
    try:
        st = os.stat(path)
    except OSError:
        return (path, None)
    return (path, st.st_mtime_ns, st.st_size)


def _answer(executable: str, code: int, out: str, err: str) -> Listing:
    if code != 0:
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        message = lines[-1] if lines else f"keydance models exited with status {code}"
        if "invalid choice: 'models'" in message:
            message = (f"{executable} has no 'models' command (an older keydance): update it, or set the "
                       "Models folder in the add-on preferences")
        return Listing(error=message)
    try:
        doc = json.loads(out)
        return Listing(doc.get("folder"), [dict(m) for m in doc["models"]])
    except (ValueError, KeyError, TypeError, AttributeError):
        return Listing(error=f"{executable} models --json did not answer with a list of models")


def query(executable: str, paths: Sequence[str] = (), wait: bool = True, retry: bool = False) -> Listing | None:
    """What ``keydance models --json PATH...`` says (no paths: the shipped folder), asked once per
    executable and paths (and their files' dates) and kept. ``wait=False`` (the panel, which must
    not block): None while keydance is still answering, the command left running in the
    background. ``retry``: ask again where the kept answer is an error."""
    key = (_stamp(executable), *map(_stamp, paths))
    done = _ANSWERS.get(key)
    if done is not None and not (retry and done.error):
        return done
    if key not in _RUNNING:
        # files, not pipes: a process left running in the background cannot fill a pipe and stall
        files = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
        try:
            proc = subprocess.Popen([executable, "models", "--json", *paths], stdout=files[0], stderr=files[1],
                                    stdin=subprocess.DEVNULL, text=True)
        except OSError as e:
            for f in files:
                f.close()
            _ANSWERS[key] = Listing(error=f"could not run {executable}: {e}")
            return _ANSWERS[key]
        _RUNNING[key] = (proc, *files)
    proc, out, err = _RUNNING[key]
    if not wait and proc.poll() is None:
        return None
    proc.wait()
    del _RUNNING[key]
    texts = []
    for f in (out, err):
        f.seek(0)
        texts.append(f.read())
        f.close()
    _ANSWERS[key] = _answer(executable, proc.returncode, *texts)
    return _ANSWERS[key]


def asking() -> bool:
    """Whether a ``keydance models`` started by ``query(wait=False)`` is still answering."""
    return any(p.poll() is None for p, _, _ in _RUNNING.values())


def forget() -> None:
    """Drop the kept answers (the next ``query`` asks keydance again)."""
    _ANSWERS.clear()


def shipped(executable: str, folder: str = "", wait: bool = True, retry: bool = False) -> Listing | None:
    """The shipped models: those of the Models folder preference (``folder``) if set, else of the
    folder the keydance executable names (``keydance models``)."""
    return query(executable, [folder] if folder else [], wait=wait, retry=retry)
