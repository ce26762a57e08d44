"""Which model fills an armature, and by which route: the panel's checkpoint, or (left empty) the
best-scoring shipped model that can drive the armature (``models.candidates``), and whether that
model predicts the root path itself (keydance's ``keys`` level, ``keydance models``)."""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass

import bpy

from . import models
from .bonemap import FillError, parse_bone_map
from .humanoid import JOINTS, BoneMapping, map_bones
from .keys import keyed_frames
from .markers import SKELETONS
from .retarget import armature_mapping


@dataclass
class Route:
    checkpoint: str  # the model's path
    mapping: BoneMapping | None  # the body's bones for the positions route; None: the direct route
    renamed: dict[str, str]  # the bone map's {bone: joint}
    skeleton: str = ""  # the model's skeleton (``markers.SKELETONS``), for the positions route
    predicts_path: bool = False  # the model serves keydance's ``keys`` level: it can choose the root's path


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
    frames = keyed_frames(obj, scene, bones)
    gaps = sorted(b - a for a, b in zip(frames, frames[1:]))
    return float(gaps[len(gaps) // 2]) if gaps else 60.0


def auto_choice(obj, folder, renamed: dict[str, str]) -> tuple[models.Choice | None, BoneMapping | None, str]:
    """The best shipped model for the armature at its keys' spacing, its body mapping (positions
    route) and, when there is no model, why. ``folder``: a folder of the shipped models, or
    keydance's listing of them (``models.Listing``, from ``models.shipped``)."""
    if isinstance(folder, models.Listing) and folder.error:
        return None, None, folder.error
    mapping, why = _humanoid(obj, renamed)
    bones = [renamed.get(b.name, b.name) for b in obj.data.bones]
    body = None if mapping is None else [*mapping.joints.values(), *mapping.spine]
    found = models.candidates(folder if isinstance(folder, str) else folder.models, bones, mapping is not None,
                              key_gap(obj, bpy.context.scene, body))
    if not found:
        where = folder if isinstance(folder, str) else folder.folder or "the models keydance lists"
        if isinstance(folder, str) and not os.path.isdir(folder):
            return None, None, f"no models folder at {folder or '(empty)'} (add-on preferences)"
        return None, None, why or f"no shipped model in {where} can drive '{obj.name}'"
    return found[0], mapping if found[0].route == "positions" else None, ""


def shipped_listing(executable: str, folder: str = "", wait: bool = True) -> models.Listing | None:
    """keydance's listing of the shipped models (``models.shipped``): those of the Models folder
    preference if set, else of the folder the executable names. A folder set in the preferences
    but an older keydance without ``keydance models``: the folder's files by their names."""
    folder = bpy.path.abspath(folder) if folder else ""
    found = models.shipped(executable, folder, wait=wait, retry=wait)
    if found is not None and found.error and folder:
        return models.Listing(folder, [{"name": n, "path": os.path.join(folder, n), "skeleton": k}
                                       for n, k in models.SHIPPED.items() if os.path.isfile(os.path.join(folder, n))])
    return found


def predicts_path(executable: str, checkpoint: str, wait: bool = True) -> bool | None:
    """Whether a checkpoint serves keydance's ``keys`` level (``keydance models --json CK``): False
    where keydance cannot say (an older keydance, an unreadable file: the fill follows the root
    keys and keydance itself reports a bad file); None while it is answering (``wait=False``)."""
    found = models.query(executable, [checkpoint], wait=wait, retry=wait)
    if found is None:
        return None
    m = found.model(checkpoint) or (found.models[0] if len(found.models) == 1 else None)
    return bool(m and m.get("predicts_path"))


def route(obj, req) -> Route:
    """The route of a fill request (``fill.Request``); FillError before anything is changed.
    Whether the model predicts the path is asked of keydance only for a request that wants it
    (``req.path == "predict"``)."""
    if not req.checkpoint:
        renamed = load_bone_map(req.bone_map, obj)
        choice, mapping, why = auto_choice(obj, shipped_listing(req.executable, req.models_folder), renamed)
        if choice is None:
            raise FillError(why)
        serves = choice.predicts_path  # None: a folder's files by name, not keydance's listing
        if serves is None:
            serves = req.path == "predict" and predicts_path(req.executable, choice.checkpoint)
        return Route(choice.checkpoint, mapping, renamed, choice.skeleton, bool(serves))
    checkpoint = bpy.path.abspath(req.checkpoint)
    if not os.path.isfile(checkpoint):
        raise FillError(f"checkpoint not found: {checkpoint}")
    joints = checkpoint_joints(req.executable, checkpoint)
    serves = req.path == "predict" and predicts_path(req.executable, checkpoint)
    raw = load_bone_map(req.bone_map, obj)
    names = [raw.get(b.name, b.name) for b in obj.data.bones]
    skeleton = next((n for n, k in SKELETONS.items() if joints is not None and set(joints) == set(k.joints)), None)
    if skeleton is not None and models.armature_kind(names) not in (skeleton, "melody") and _named_humanoid(obj, raw):
        renamed = load_bone_map(req.bone_map, obj, JOINTS)
        return Route(checkpoint, armature_mapping(obj, renamed), renamed, skeleton, serves)
    return Route(checkpoint, None, load_bone_map(req.bone_map, obj, joints if req.bone_map else None), "", serves)


def _named_humanoid(obj, renamed: dict[str, str]) -> bool:
    """Enough of the armature's bones have humanoid names to go through joint positions."""
    try:
        map_bones([b.name for b in obj.data.bones], {}, obj.name, renamed)
    except FillError:
        return False
    return True
