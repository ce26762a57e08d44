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
        return "melody"
    if not path.exists():
        raise KeydanceError("file not found", path)
    raise KeydanceError(f"unknown motion format {suffix or '(no extension)'!r}; "
                        "expected .bvh, .npz, or a melody skeletons.json (or its folder)", path)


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


def save_motion(motion: Motion, path: str | os.PathLike, inputs: list = ()) -> None:
    """Write by extension: .bvh (rotations), .npz (positions + rotations), .json (positions)."""
    path = check_output_path(path, list(inputs))
    suffix = path.suffix.lower()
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
