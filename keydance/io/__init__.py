"""Readers and writers, one module per format; ``load_motion`` / ``save_motion`` pick by
file name and content."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write, check_output_path
from keydance.motion import Motion
from keydance.skeleton import Skeleton, drop_pattern_matches, get_skeleton, recognise


def detect_format(path: Path) -> str:
    if path.is_dir():
        if (path / "skeletons.json").is_file():
            return "melody"
        raise KeydanceError("is a folder with no skeletons.json; expected a motion file", path)
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        return "bvh"
    if suffix == ".npz":
        return "npz"
    if suffix == ".json":
        return "json" if _is_keydance_json(path) else "melody"
    if not path.exists():
        raise KeydanceError("file not found", path)
    raise KeydanceError(f"unknown motion format {suffix or '(no extension)'!r}; "
                        "expected .bvh, .npz, or a melody skeletons.json (or its folder)", path)


def _is_keydance_json(path: Path) -> bool:
    """keydance's own JSON of positions (what ``save_motion`` and ``synthesize`` write: an object
    whose first key is "fps"), as opposed to a melody skeletons.json."""
    from keydance.outputs import KEYDANCE_JSON

    try:
        with open(path, "rb") as fh:
            return bool(KEYDANCE_JSON.match(fh.read(64)))
    except OSError:
        return False


def _load_json(path: Path) -> Motion:
    """keydance's JSON of positions: fps, joints, parents, positions (T, J, 3) cm, as the .npz
    layout without rotations (and read with its checks)."""
    from keydance.errors import read_json_object
    from keydance.io import npz

    doc = read_json_object(path, "JSON", "fps, joints, parents and positions")
    for key in ("fps", "joints", "parents", "positions"):
        if key not in doc:
            raise KeydanceError(f"missing key {key!r} (not a keydance motion file?)", path)
    if (not isinstance(doc["joints"], list) or not all(isinstance(j, str) for j in doc["joints"])
            or not isinstance(doc["parents"], list) or not all(isinstance(p, int) and not isinstance(p, bool)
                                                                 for p in doc["parents"])
            or isinstance(doc["fps"], bool) or not isinstance(doc["fps"], (int, float))):
        raise KeydanceError("'joints' must be names, 'parents' whole numbers and 'fps' a number", path)
    try:
        arrays = dict(positions=np.array(doc["positions"], dtype=np.float64), joints=np.array(doc["joints"], str),
                      parents=np.array(doc["parents"], dtype=np.int64), fps=np.float64(doc["fps"]))
    except (ValueError, TypeError, OverflowError, RecursionError):
        raise KeydanceError("'positions' must be an array of numbers of shape (frames, joints, 3)", path) from None
    if len(set(doc["joints"])) != len(doc["joints"]):
        raise KeydanceError("a joint name appears twice", path)
    return npz._read(arrays, path)


def load_motion(path: str | os.PathLike, skeleton: str | Skeleton | None = None,
                drop_joints: str | None = None) -> Motion:
    """Read any supported file into a Motion, attach its skeleton (recognised from joint names
    or format unless given), and drop joints matching ``drop_joints`` (a regex)."""
    path = Path(path)
    fmt = detect_format(path)
    skel = get_skeleton(skeleton) if isinstance(skeleton, str) else skeleton
    if fmt == "bvh":
        from keydance.io import bvh

        motion = bvh.load(path)
    elif fmt == "npz":
        from keydance.io import npz

        motion = npz.load(path)
    elif fmt == "json":
        motion = _load_json(path)
    else:
        from keydance.io import melody

        if skel is not None and skel.representation != "points":
            raise KeydanceError(f"skeleton {skel.name!r} is not a points skeleton", path)
        motion = melody.load(path, skel)
    if drop_joints:
        names = drop_pattern_matches(drop_joints, motion.joints)
        if names:
            motion = motion.drop_joints(names)
    if skel is None:
        skel = motion.skeleton or recognise(motion.joints)
    elif not set(skel.joints) <= set(motion.joints):
        missing = sorted(set(skel.joints) - set(motion.joints))
        raise KeydanceError(f"skeleton {skel.name!r} needs joint(s) the file lacks: {', '.join(missing[:5])}", path)
    motion.skeleton = skel
    return motion


def require_skeleton(motion: Motion) -> Skeleton:
    if motion.skeleton is None:
        raise KeydanceError("cannot tell this file's skeleton from its joint names; pass --skeleton NAME",
                            motion.source)
    return motion.skeleton


def save_motion(motion: Motion, path: str | os.PathLike, inputs: list = (), force: bool = False) -> None:
    """Write by extension: .bvh (rotations), .npz (positions + rotations), .json (positions).
    Refused (``keydance.outputs.check_outputs``): an input, a folder that cannot be written, an
    existing file keydance did not write (unless ``force``), and NaN or infinite values."""
    from keydance.outputs import check_outputs

    path = check_output_path(path, list(inputs))
    suffix = path.suffix.lower()
    if suffix not in (".bvh", ".npz", ".json"):
        raise KeydanceError("output must end in .bvh, .npz or .json", path)
    (path,) = check_outputs([path], inputs, force=force)
    arrays = [motion.positions] + ([motion.rotations, motion.translations] if motion.has_rotations else [])
    if not all(np.isfinite(a).all() for a in arrays):
        raise KeydanceError("refusing to write a motion with NaN or infinite values", path)
    if suffix == ".bvh":
        from keydance.io import bvh

        bvh.save(motion, path)
    elif suffix == ".npz":
        from keydance.io import npz

        npz.save(motion, path)
    elif suffix == ".json":
        doc = dict(fps=motion.fps, joints=motion.joints, parents=motion.parents.tolist(),
                   positions=np.round(motion.positions, 4).tolist())
        with atomic_write(path, "w") as fh:
            json.dump(doc, fh)
    else:
        raise KeydanceError("output must end in .bvh, .npz or .json", path)
