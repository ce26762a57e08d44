"""Which model fills an armature, and by which route: the panel's checkpoint, or (left empty) the
best-scoring shipped model that can drive the armature (``models.candidates``)."""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass

import bpy

from . import models
from .bonemap import FillError, parse_bone_map
from .humanoid import JOINTS, BoneMapping, map_bones
from .markers import SKELETONS
from .retarget import armature_mapping


@dataclass
class Route:
    checkpoint: str  # the model's path
    mapping: BoneMapping | None  # the body's bones for the positions route; None: the direct route
    renamed: dict[str, str]  # the bone map's {bone: joint}
    skeleton: str = ""  # the model's skeleton (``markers.SKELETONS``), for the positions route


def load_bone_map(path: str, obj, joints=None) -> dict[str, str]:
    """{armature bone: checkpoint joint} from a TOML file of ``joint = "bone"`` pairs (all at the
    top level or all under ``[bones]``); bones it does not name keep their own names. FillError
    (``bonemap.parse_bone_map``) for a file that is missing, not UTF-8 or not TOML, mixes the two
    layouts, holds a value that is not a name or a joint name that would break a BVH line, names
    a bone the armature lacks, or (``joints``: the checkpoint's) a joint the skeleton lacks."""
    if not path:
        return {}
    path = bpy.path.abspath(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as e:
        raise FillError(f"bone map {path}: {e.strerror or e}") from e
    return parse_bone_map(data, path, [b.name for b in obj.data.bones], obj.name, joints)


def checkpoint_joints(executable: str, checkpoint: str) -> list[str] | None:
    """The checkpoint skeleton's joint names (``keydance info CK --json``), for the bone map's
    check; None from a keydance too old to say."""
    try:
        done = subprocess.run([executable, "info", checkpoint, "--json"], check=False, capture_output=True,
                              text=True)
    except OSError as e:
        raise FillError(f"could not run {executable}: {e}") from e
    if done.returncode != 0:
        lines = [ln for ln in done.stderr.strip().splitlines() if ln.strip()]
        raise FillError(lines[-1] if lines else f"keydance info exited with status {done.returncode}")
    try:
        names = json.loads(done.stdout).get("joint_names")
    except (ValueError, AttributeError):
        return None
    return [str(n) for n in names] if isinstance(names, list) else None


def _humanoid(obj, renamed: dict[str, str]) -> tuple[BoneMapping | None, str]:
    try:
        return armature_mapping(obj, renamed), ""
    except FillError as e:
        return None, str(e)


def key_gap(obj, scene, bones=None) -> float:
    """The median number of frames between the armature's keyed frames (of ``bones``, default
    any; 60 with fewer than two)."""
    from .fill import keyed_frames

    frames = keyed_frames(obj, scene, bones)
    gaps = sorted(b - a for a, b in zip(frames, frames[1:]))
    return float(gaps[len(gaps) // 2]) if gaps else 60.0


def auto_choice(obj, folder: str, renamed: dict[str, str]) -> tuple[models.Choice | None, BoneMapping | None, str]:
    """The best shipped model in ``folder`` for the armature at its keys' spacing, its body
    mapping (positions route) and, when there is no model, why."""
    mapping, why = _humanoid(obj, renamed)
    bones = [renamed.get(b.name, b.name) for b in obj.data.bones]
    body = None if mapping is None else [*mapping.joints.values(), *mapping.spine]
    found = models.candidates(folder, bones, mapping is not None, key_gap(obj, bpy.context.scene, body))
    if not found:
        if not os.path.isdir(folder):
            return None, None, f"no models folder at {folder or '(empty)'} (add-on preferences)"
        return None, None, why or f"no shipped model in {folder} can drive '{obj.name}'"
    return found[0], mapping if found[0].route == "positions" else None, ""


def route(obj, req) -> Route:
    """The route of a fill request (``fill.Request``); FillError before anything is changed."""
    if not req.checkpoint:
        folder = bpy.path.abspath(req.models_folder) if req.models_folder else models.default_folder(req.executable)
        renamed = load_bone_map(req.bone_map, obj)
        choice, mapping, why = auto_choice(obj, folder, renamed)
        if choice is None:
            raise FillError(why)
        return Route(choice.checkpoint, mapping, renamed, choice.skeleton)
    checkpoint = bpy.path.abspath(req.checkpoint)
    if not os.path.isfile(checkpoint):
        raise FillError(f"checkpoint not found: {checkpoint}")
    joints = checkpoint_joints(req.executable, checkpoint)
    raw = load_bone_map(req.bone_map, obj)
    names = [raw.get(b.name, b.name) for b in obj.data.bones]
    skeleton = next((n for n, k in SKELETONS.items() if joints is not None and set(joints) == set(k.joints)), None)
    if skeleton is not None and models.armature_kind(names) not in (skeleton, "melody") and _named_humanoid(obj, raw):
        renamed = load_bone_map(req.bone_map, obj, JOINTS)
        return Route(checkpoint, armature_mapping(obj, renamed), renamed, skeleton)
    return Route(checkpoint, None, load_bone_map(req.bone_map, obj, joints if req.bone_map else None))


def _named_humanoid(obj, renamed: dict[str, str]) -> bool:
    """Enough of the armature's bones have humanoid names to go through joint positions."""
    try:
        map_bones([b.name for b in obj.data.bones], {}, obj.name, renamed)
    except FillError:
        return False
    return True
