"""A humanoid's joint positions as the points of keydance's point skeleton (``melody``), and back.

Plain Python and numpy (Blender ships numpy), no bpy. Positions are (T, 3) arrays in keydance's
world: centimetres, Y up. Most of the skeleton's points are joints of the rig (a shoulder, an elbow,
a knee); the others are placed from the joints by the proportions of the melody data (the medians
of its clips): the forearm marker 58% of the way from elbow to wrist, the heel behind and below the
ankle, the two head markers in front of and behind the head, along the body's facing.
"""

from __future__ import annotations

from collections.abc import Mapping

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


def targets(points: np.ndarray, joints: list[str]) -> dict[str, np.ndarray]:
    """(T, J, 3) generated points named ``joints`` -> {humanoid joint: (T, 3)} for the points that
    sit on a joint."""
    index = {j: i for i, j in enumerate(joints)}
    return {joint: points[:, index[m]] for m, joint in ON_JOINT.items() if m in index}
