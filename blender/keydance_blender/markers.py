"""A humanoid's joint positions as the joints of a shipped model's skeleton, and back.

``melody``: the points of keydance's point skeleton; ``cyprus``: the Cyprus skeleton's joints.

Plain Python and numpy (Blender ships numpy), no bpy. Positions are (T, 3) arrays in keydance's
world: centimetres, Y up. Most of the skeleton's points are joints of the rig (a shoulder, an elbow,
a knee); the others are placed from the joints by the proportions of the melody data (the medians
of its clips): the forearm marker 58% of the way from elbow to wrist, the heel behind and below the
ankle, the two head markers in front of and behind the head, along the body's facing.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

#: melody point -> the humanoid joint it sits on
ON_JOINT = {"Spine": "Hips", **{f"{s}{m}": f"{s}{j}" for s in ("Left", "Right") for m, j in (
    ("Hip", "UpLeg"), ("Knee", "Leg"), ("Ankle", "Foot"), ("Toe", "ToeBase"), ("Shoulder", "Arm"),
    ("Elbow", "ForeArm"), ("Hand", "Hand"))}}
FOREARM_AT = 0.58  # the forearm marker's place from elbow (0) to wrist (1)
HEEL_BACK = 0.8  # the heel behind the ankle, in units of the ankle-to-toe distance (horizontally)
HEEL_UP = 0.6  # the heel's height from the toe's (0) to the ankle's (1)
HEAD_UP, HEAD_FRONT, HEAD_DEPTH = 2.5, 7.0, 11.0  # cm: head markers above and ahead of the head joint
#: the melody skeleton's points and parents, in its order (keydance/skeletons/melody.toml)
MELODY = (("HeadFront", "Spine"), ("HeadBack", "HeadFront"), ("Spine", ""),
          *((f"{s}{j}", f"{s}{p}" if p != "Spine" else p) for s in ("Right", "Left") for j, p in (
              ("Shoulder", "Spine"), ("Elbow", "Shoulder"), ("ForeArm", "Elbow"), ("Hand", "ForeArm"),
              ("Hip", "Spine"), ("Knee", "Hip"), ("Ankle", "Knee"), ("Heel", "Ankle"), ("Toe", "Ankle"))))
MELODY_JOINTS = [j for j, _ in MELODY]
MELODY_PARENTS = [MELODY_JOINTS.index(p) if p else -1 for _, p in MELODY]


def facing(p: Mapping[str, np.ndarray]) -> np.ndarray:
    """(T, 3) unit forward direction in the ground plane: cross(across, up), across from the right
    hip and shoulder to the left ones (keydance's facing)."""
    across = (p["LeftUpLeg"] - p["RightUpLeg"]) + (p["LeftArm"] - p["RightArm"])
    fwd = np.cross(across, [0.0, 1.0, 0.0])
    fwd[:, 1] = 0.0
    return fwd / np.maximum(np.linalg.norm(fwd, axis=-1, keepdims=True), 1e-9)


def to_melody(p: Mapping[str, np.ndarray]) -> np.ndarray:
    """Humanoid joint positions {joint: (T, 3) cm} -> (T, 21, 3) melody points, in MELODY_JOINTS order."""
    out = {m: p[j] for m, j in ON_JOINT.items()}
    for s in ("Left", "Right"):
        elbow, wrist = p[s + "ForeArm"], p[s + "Hand"]
        out[s + "ForeArm"] = elbow + FOREARM_AT * (wrist - elbow)
        ankle, toe = p[s + "Foot"], p[s + "ToeBase"]
        heel = ankle - HEEL_BACK * (toe - ankle)
        heel[:, 1] = toe[:, 1] + HEEL_UP * (ankle[:, 1] - toe[:, 1])
        out[s + "Heel"] = heel
    fwd = facing(p)
    out["HeadFront"] = p["Head"] + [0.0, HEAD_UP, 0.0] + HEAD_FRONT * fwd
    out["HeadBack"] = out["HeadFront"] - HEAD_DEPTH * fwd
    return np.stack([out[m] for m in MELODY_JOINTS], axis=1)


#: the Cyprus skeleton (keydance/skeletons/cyprus.toml): joints and parents, in its order
CYPRUS = (("Hips", ""), *((s + j, s + p if p != "Hips" else p) for s in ("Left", "Right") for j, p in (
    ("UpLeg", "Hips"), ("Leg", "UpLeg"), ("Foot", "Leg"), ("ToeBase", "Foot"))),
    ("Spine", "Hips"), ("Spine1", "Spine"), ("Spine2", "Spine1"), ("Spine3", "Spine2"), ("Spine4", "Spine3"),
    *((s + j, s + p if p != "Spine4" else p) for s in ("Right", "Left") for j, p in (
        ("Shoulder", "Spine4"), ("Arm", "Shoulder"), ("ForeArm", "Arm"), ("Hand", "ForeArm"))),
    ("Neck", "Spine4"), ("Head", "Neck"))
CYPRUS_JOINTS = [j for j, _ in CYPRUS]
CYPRUS_PARENTS = [CYPRUS_JOINTS.index(p) if p else -1 for _, p in CYPRUS]
#: the Cyprus spine joints' places along the spine from the hips (0) to the neck (1), by length
CYPRUS_SPINE = {"Spine": 0.118, "Spine1": 0.248, "Spine2": 0.458, "Spine3": 0.718, "Spine4": 0.911}


def along(chain: np.ndarray, fraction: float) -> np.ndarray:
    """(T, n, 3) a polyline per frame -> (T, 3) the point ``fraction`` of its length along it."""
    seg = np.linalg.norm(np.diff(chain, axis=1), axis=-1)  # (T, n-1)
    cum = np.concatenate([np.zeros((len(chain), 1)), np.cumsum(seg, axis=1)], axis=1)
    want = fraction * cum[:, -1:]
    i = np.clip((cum[:, 1:] < want).sum(axis=1), 0, seg.shape[1] - 1)  # (T,) the segment it lies on
    t = np.arange(len(chain))
    a = (want[:, 0] - cum[t, i]) / np.maximum(seg[t, i], 1e-9)
    return chain[t, i] + a[:, None] * (chain[t, i + 1] - chain[t, i])


def to_cyprus(p: Mapping[str, np.ndarray], spine: np.ndarray) -> np.ndarray:
    """Humanoid joint positions {joint: (T, 3) cm} and the spine (T, n, 3: the hips, the spine
    bones' heads, the neck) -> (T, 24, 3) Cyprus joints, in CYPRUS_JOINTS order: the rig's own
    joints, and the Cyprus spine joints along its spine."""
    out = dict(p) | {j: along(spine, f) for j, f in CYPRUS_SPINE.items()}
    for s in ("Left", "Right"):
        if s + "Shoulder" not in out:  # no clavicle: the Cyprus one sits at the spine's top
            out[s + "Shoulder"] = out["Spine4"]
    return np.stack([out[j] for j in CYPRUS_JOINTS], axis=1)


@dataclass(frozen=True)
class Skeleton:
    """A shipped model's skeleton as seen from a humanoid rig."""

    joints: list[str]
    parents: list[int]
    leg_cm: float  # the model's legs, hip to knee to ankle (its training data's median)
    on_joint: dict[str, str]  # its joint -> the humanoid joint it sits on

    def targets(self, points: np.ndarray, joints: list[str]) -> dict[str, np.ndarray]:
        """(T, J, 3) generated joints named ``joints`` -> {humanoid joint: (T, 3)} for those that
        sit on a humanoid joint."""
        index = {j: i for i, j in enumerate(joints)}
        return {joint: points[:, index[m]] for m, joint in self.on_joint.items() if m in index}


SKELETONS = {
    "melody": Skeleton(MELODY_JOINTS, MELODY_PARENTS, 88.6, ON_JOINT),
    "cyprus": Skeleton(CYPRUS_JOINTS, CYPRUS_PARENTS, 84.4,
                       {j: j for j in CYPRUS_JOINTS if j not in CYPRUS_SPINE}),
}


def to_points(skeleton: str, p: Mapping[str, np.ndarray], spine: np.ndarray) -> np.ndarray:
    """The humanoid's joints (and spine, for ``to_cyprus``) as ``skeleton``'s (T, J, 3)."""
    return to_melody(p) if skeleton == "melody" else to_cyprus(p, spine)
