"""A fill through joint positions: any humanoid armature, driven by a shipped model (melody or Cyprus).

The armature's body joints (``humanoid.map_bones``) are read at every frame of the keyed range,
as Blender interpolates the keys, scaled by the rig's size to the model's and written as the
model's skeleton (``markers.to_points``: the melody points, or the Cyprus joints) to an .npz that
``keydance synthesize`` reads. keydance's joints come back as targets, and each frame's pose is
solved in armature space with Blender's mathutils, parents before children, starting from the
armature's own pose at that frame:

- the hips bone moves its head onto its target and turns (least squares) towards the hips and
  shoulders;
- the spine bones between the hips and the shoulders share the turn that brings the shoulders
  onto theirs, each a fraction of what remains;
- every other mapped bone (clavicle, upper arm, forearm, thigh, shin, foot, neck) swings by the
  least rotation that aims it at its next joint's target, so it keeps the twist it had.

Bones with no joint (hands' fingers, twist bones, props, controls) keep their own animation: the
fill keys only the hips, the spine and the mapped bones, and only between the keyed frames.
"""

from __future__ import annotations

import os

import numpy as np
from mathutils import Matrix, Quaternion, Vector

from . import markers
from .humanoid import BoneMapping, check_mapping, map_bones

#: each aimed joint and the joint it aims at
AIM = {**{s + a: s + b for s in ("Left", "Right") for a, b in (
    ("UpLeg", "Leg"), ("Leg", "Foot"), ("Foot", "ToeBase"), ("Shoulder", "Arm"), ("Arm", "ForeArm"),
    ("ForeArm", "Hand"))}, "Neck": "Head"}
HIPS_TURN = ("LeftUpLeg", "RightUpLeg", "LeftArm", "RightArm")  # what the hips turn towards
SHOULDERS = ("LeftArm", "RightArm")  # what the spine turns towards


def armature_mapping(obj, renamed: dict[str, str]) -> BoneMapping:
    """The armature's body joints (``renamed``: a bone map's {bone: joint}), checked."""
    bones = [b.name for b in obj.data.bones]
    parents = {b.name: b.parent.name if b.parent else None for b in obj.data.bones}
    mapping = map_bones(bones, parents, obj.name, renamed)
    check_mapping(mapping, obj.name)
    return mapping


def leg_length(obj, mapping: BoneMapping) -> float:
    """The rest pose's mean leg (hip to knee to ankle), armature units."""
    def head(j):
        return obj.data.bones[mapping.joints[j]].head_local

    return sum(((head(s + "UpLeg") - head(s + "Leg")).length + (head(s + "Leg") - head(s + "Foot")).length)
               for s in ("Left", "Right")) / 2


def joint_positions(context, obj, mapping: BoneMapping, first: int, last: int, to_model: Matrix) -> tuple:
    """({joint: (T, 3)} the mapped joints' heads over frames first..last, (T, n, 3) the spine from
    the hips through the spine bones' heads to the neck), in the model's world (``to_model``:
    armature space -> keydance cm, Y up, scaled to the model's size)."""
    out = {j: [] for j in mapping.joints}
    spine = []
    chain = [mapping.joints["Hips"], *mapping.spine]
    top = obj.pose.bones[mapping.joints["Neck"]] if "Neck" in mapping.joints else None
    for f in range(first, last + 1):
        context.scene.frame_set(f)
        for j, b in mapping.joints.items():
            out[j].append(tuple(to_model @ obj.pose.bones[b].head))
        end = top.head if top is not None else obj.pose.bones[chain[-1]].tail
        spine.append([tuple(to_model @ obj.pose.bones[b].head) for b in chain] + [tuple(to_model @ end)])
    return {j: np.array(v, float) for j, v in out.items()}, np.array(spine, float)


def write_points(path: str, points: np.ndarray, fps: float, skeleton: str = "melody") -> None:
    """keydance's .npz layout of positions: positions (T, J, 3) cm, joints, parents, fps."""
    skel = markers.SKELETONS[skeleton]
    with open(path, "wb") as fh:
        np.savez(fh, positions=points.astype(np.float64), joints=np.array(skel.joints),
                 parents=np.array(skel.parents, np.int64), fps=np.float64(fps))


def read_points(path: str) -> tuple[np.ndarray, list[str]]:
    """keydance's .npz output: positions (T, J, 3) cm and the joint names."""
    with np.load(path, allow_pickle=False) as z:
        return np.asarray(z["positions"], float), [str(j) for j in z["joints"]]


def _order(obj) -> list[str]:
    """Bone names, parents before children."""
    out, todo = [], [b for b in obj.data.bones if b.parent is None]
    while todo:
        b = todo.pop(0)
        out.append(b.name)
        todo = list(b.children) + todo
    return out


def _paths(obj, mapping: BoneMapping) -> dict[str, dict[str, list[str]]]:
    """bone -> {joint: the bones from below it down to that joint's bone} for what each solved
    bone turns towards."""
    def path(top, joint):
        b, out = obj.data.bones[mapping.joints[joint]], []
        while b is not None and b.name != top:
            out.append(b.name)
            b = b.parent
        return list(reversed(out)) if b is not None else None

    j = mapping.joints
    want = {j["Hips"]: HIPS_TURN, **{b: SHOULDERS for b in mapping.spine},
            **{j[a]: (t,) for a, t in AIM.items() if a in j and t in j}}
    paths = {}
    for bone, joints in want.items():
        found = {t: path(bone, t) for t in joints}
        paths[bone] = {t: p for t, p in found.items() if p}
    return paths


def _kabsch(u: list, v: list) -> Quaternion:
    """The rotation that best turns the vectors u onto v (least squares)."""
    H = np.einsum("ni,nj->ij", np.array(u), np.array(v))
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return Matrix(R.tolist()).to_quaternion()


def _turn(m: Matrix, q: Quaternion, about: Vector) -> Matrix:
    return Matrix.Translation(about) @ q.to_matrix().to_4x4() @ Matrix.Translation(-about) @ m


class Solver:
    """Solves an armature's poses onto joint targets (see the module docstring)."""

    def __init__(self, obj, mapping: BoneMapping):
        self.obj, self.mapping = obj, mapping
        self.order = _order(obj)
        self.parent = {b.name: b.parent.name if b.parent else None for b in obj.data.bones}
        self.paths = _paths(obj, mapping)
        self.joint_of = {b: j for j, b in mapping.joints.items()}
        self.spine = mapping.spine

    def solve(self, targets: dict[str, Vector]) -> dict[str, Matrix]:
        """The armature's current pose (its animation at the scene's frame) solved onto
        ``targets`` ({joint: armature-space position}): {bone: armature-space matrix}."""
        pose = {pb.name: pb.matrix.copy() for pb in self.obj.pose.bones}
        rel = {b: (pose[p].inverted() @ pose[b]) if p else pose[b] for b, p in self.parent.items()}
        out: dict[str, Matrix] = {}
        hips = self.mapping.joints["Hips"]
        for b in self.order:
            p = self.parent[b]
            m = out[p] @ rel[b] if p else rel[b].copy()
            if b == hips and "Hips" in targets:
                m.translation = targets["Hips"]
            ends = self.paths.get(b)
            if ends:
                head = m.translation.copy()
                u, v = [], []
                for joint, path in ends.items():
                    if joint not in targets:
                        continue
                    x = m.copy()
                    for c in path:
                        x = x @ rel[c]
                    u.append(x.translation - head)
                    v.append(targets[joint] - head)
                if len(u) == 1:
                    m = _turn(m, u[0].rotation_difference(v[0]), head)
                elif len(u) > 1:
                    q = _kabsch(u, v)
                    if b in self.spine:  # this bone's share of what the chain still has to turn
                        q = Quaternion().slerp(q, 1.0 / (len(self.spine) - self.spine.index(b)))
                    m = _turn(m, q, head)
            out[b] = m
        return out

    @property
    def keyed_bones(self) -> list[str]:
        """The bones the fill keys: the mapped ones and the spine."""
        return [b for b in self.order if b in self.joint_of or b in self.spine]


def solve_frames(context, obj, mapping: BoneMapping, points: np.ndarray, joints: list[str], first: int,
                 frames: list[int], from_model: Matrix, skeleton: str = "melody") -> dict:
    """{frame: {bone: armature-space matrix}} for frames (scene frames; row f - first of points)."""
    solver = Solver(obj, mapping)
    goals = markers.SKELETONS[skeleton].targets(points, joints)
    poses = {}
    for f in frames:
        context.scene.frame_set(f)
        targets = {j: from_model @ Vector(goals[j][f - first]) for j in goals if j in mapping.joints}
        poses[f] = solver.solve(targets)
    return poses


def size_matrices(obj, mapping: BoneMapping, y_up: Matrix, model_leg_cm: float) -> tuple[Matrix, Matrix]:
    """(to_model, from_model) 3x3: armature space -> keydance's world (cm, Y up) scaled so that the
    rig's legs are the model's, and back."""
    k = model_leg_cm / max(leg_length(obj, mapping), 1e-9)
    to_model = (y_up.to_3x3() * k)
    return to_model, to_model.inverted()


def generate(context, obj, mapping: BoneMapping, tmp: str, frames: list[int], run, y_up: Matrix,
             variants: int, step, skeleton: str = "melody") -> list[dict]:
    """The positions route end to end: the armature's joints out as ``skeleton``'s, ``run(keys,
    frames, out)`` (keydance synthesize), and each variant's poses {frame: {bone: matrix}} back."""
    keys, out = os.path.join(tmp, "keys.npz"), os.path.join(tmp, "out.npz")
    to_model, from_model = size_matrices(obj, mapping, y_up, markers.SKELETONS[skeleton].leg_cm)
    first, last = frames[0], frames[-1]
    joints, spine = joint_positions(context, obj, mapping, first, last, to_model)
    fps = context.scene.render.fps / context.scene.render.fps_base
    write_points(keys, markers.to_points(skeleton, joints, spine), fps, skeleton)
    step(5)
    run(keys, frames, out)
    step(50)
    stem, ext = os.path.splitext(out)
    inside = [f for f in range(first + 1, last) if f not in frames]
    poses = []
    for k in range(variants):
        points, names = read_points(out if k == 0 else f"{stem}-v{k}{ext}")
        poses.append(solve_frames(context, obj, mapping, points, names, first, inside, from_model, skeleton))
    step(60)
    return poses
