"""Humanoid bone names: which of an armature's bones are the body's joints.

Plain Python (no bpy), so that it can be read and tested without Blender. The body's joints have
the names of keydance's BVH skeletons (Mixamo's names without the prefix); a table per naming
convention gives each joint's bone name. A bone map (``bonemap.parse_bone_map``) names bones the
tables do not know.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from .bonemap import FillError

SIDES = ("Left", "Right")
LIMBS = ("UpLeg", "Leg", "Foot", "ToeBase", "Shoulder", "Arm", "ForeArm", "Hand")
#: every joint the tables name; the spine between Hips and the shoulders is found by the hierarchy
JOINTS = ("Hips", *(s + j for s in SIDES for j in LIMBS), "Neck", "Head")
#: what a fill through joint positions needs: the root, two legs, two arms and the head
REQUIRED = ("Hips", *(s + j for s in SIDES for j in ("UpLeg", "Leg", "Foot", "ToeBase", "Arm", "ForeArm",
                                                        "Hand")), "Head")
#: fewer of the required joints than this, by name, and the armature is not taken for a humanoid
HUMANOID_MIN = 6


def _sided(table: Mapping[str, str], left: str, right: str) -> dict[str, str]:
    """{joint: bone} for both sides from {limb: bone pattern with {s}}."""
    return {side + limb: bone.format(s=mark) for side, mark in (("Left", left), ("Right", right))
            for limb, bone in table.items()}


#: naming convention -> {joint: bone name}
TABLES: dict[str, dict[str, str]] = {
    "BVH": {j: j for j in JOINTS},
    "Mixamo": {j: f"mixamorig:{j}" for j in JOINTS},
    "Rigify": {"Hips": "DEF-spine", "Neck": "DEF-spine.004", "Head": "DEF-spine.006",
               **_sided({"UpLeg": "DEF-thigh.{s}", "Leg": "DEF-shin.{s}", "Foot": "DEF-foot.{s}",
                         "ToeBase": "DEF-toe.{s}", "Shoulder": "DEF-shoulder.{s}", "Arm": "DEF-upper_arm.{s}",
                         "ForeArm": "DEF-forearm.{s}", "Hand": "DEF-hand.{s}"}, "L", "R")},
    "Unreal mannequin": {"Hips": "pelvis", "Neck": "neck_01", "Head": "head",
                         **_sided({"UpLeg": "thigh_{s}", "Leg": "calf_{s}", "Foot": "foot_{s}", "ToeBase": "ball_{s}",
                                   "Shoulder": "clavicle_{s}", "Arm": "upperarm_{s}", "ForeArm": "lowerarm_{s}",
                                   "Hand": "hand_{s}"}, "l", "r")},
}
#: Mixamo files carry other prefixes too (mixamorig1:, mixamorig2:); matched as ``mixamorig:``
_MIXAMO_PREFIX = re.compile(r"^mixamorig\d*:")


@dataclass
class BoneMapping:
    """The armature's bones for the body's joints."""

    convention: str  # the table that named most bones, or "bone map"
    joints: dict[str, str]  # joint -> bone
    spine: list[str]  # the bones from Hips (excluded) up to the shoulders' common parent (included)
    missing: list[str]  # required joints with no bone

    def left_alone(self, bones: Sequence[str]) -> list[str]:
        """The armature's bones the fill does not key (fingers, twist bones, props, controls)."""
        keyed = set(self.joints.values()) | set(self.spine)
        return [b for b in bones if b not in keyed]


def _match(table: Mapping[str, str], bones: Sequence[str]) -> dict[str, str]:
    by_name = {_MIXAMO_PREFIX.sub("mixamorig:", b): b for b in bones}
    return {j: by_name[name] for j, name in table.items() if name in by_name}


def spine_chain(joints: Mapping[str, str], parents: Mapping[str, str | None]) -> list[str]:
    """Bones from Hips (excluded) to the common parent of the two arms' shoulders (included), by
    the hierarchy; [] when the arms do not hang below Hips."""
    def up(bone):
        out = []
        while bone is not None:
            out.append(bone)
            bone = parents.get(bone)
        return out

    tops = [joints.get(s + "Shoulder") or joints.get(s + "Arm") for s in SIDES]
    hips = joints.get("Hips")
    if hips is None or None in tops:
        return []
    left, right = up(parents.get(tops[0])), up(parents.get(tops[1]))
    common = next((b for b in left if b in right), None)
    if common is None or hips not in up(common):
        return []
    chain = up(common)
    return list(reversed(chain[:chain.index(hips)]))


def map_bones(bones: Sequence[str], parents: Mapping[str, str | None], armature: str,
              override: Mapping[str, str] | None = None) -> BoneMapping:
    """The body's joints among ``bones`` (names in hierarchy order; ``parents``: bone -> parent or
    None): the naming table that matches most of them, then ``override`` ({bone: joint}, a bone
    map's, which wins). FillError for an armature that is not a humanoid; the required joints
    that no bone has are in ``missing``."""
    found = {name: _match(table, bones) for name, table in TABLES.items()}
    convention = max(found, key=lambda n: len(found[n]))
    joints = dict(found[convention])
    if override:
        named = {j: b for b, j in override.items()}
        joints = {j: b for j, b in joints.items() if b not in override and j not in named} | named
        convention = f"{convention} names and a bone map" if found[convention] else "bone map"
    have = [j for j in REQUIRED if j in joints]
    if len(have) < HUMANOID_MIN:
        raise FillError(f"'{armature}' is not a humanoid armature: {len(have)} of its bones have humanoid "
                        f"names (Mixamo, Rigify, Unreal mannequin or BVH; {len(REQUIRED)} needed); name them "
                        "in a bone map")
    chain = spine_chain(joints, parents)
    return BoneMapping(convention, joints, chain, [j for j in REQUIRED if j not in joints])


def check_mapping(mapping: BoneMapping, armature: str) -> None:
    """FillError naming the joints the fill needs and the armature lacks."""
    if mapping.missing:
        raise FillError(f"'{armature}' has too few humanoid bones for keydance: no bone for "
                        f"{', '.join(mapping.missing)} (name them in a bone map)")
    if not mapping.spine:
        raise FillError(f"'{armature}': the arms ({mapping.joints['LeftArm']}, {mapping.joints['RightArm']}) do not "
                        f"hang below the hips bone {mapping.joints['Hips']}")
