"""BVH rigs for points skeletons (positions only, e.g. ``melody``): a fixed skeleton with joint
rotations that reproduces marker positions, for ``.bvh`` output (docs/point-bvh.md).

- Hierarchy: the skeleton definition's joints and parents, depth first from its root. A joint with
  several bones (melody: Spine's five, each Ankle's heel and toe) gets one zero-length branch joint
  ``<Parent>_<Child>`` per bone (``ik.solve_rotations``' branches): the parent's rotation is the
  least-squares fit of all its bones, and each bone swings on its own from there, so that a spine
  marker's bones to the shoulders, hips and head, which stretch and bend with the torso, still
  reach their points. BVH output therefore has more joints than the skeleton; every skeleton
  joint keeps its name.
- Bone lengths: each bone's median over a clip (``kinematics.median_bone_lengths``; marker bones
  change length from frame to frame, a rigid rig's cannot). For a synthesis, the clip of the
  first keyframe: the dancer's body, as a rotation skeleton's output gets the keyframes' bones.
  Unless asked for a rigid rig, ``PointsRig.stretch`` then gives every joint position channels
  that carry each frame's own lengths, so the file reproduces the positions exactly.
- Rest pose (the OFFSETs): a reference pose's bone directions (the first keyframe's, or the clip's
  first frame) scaled to those lengths; the root's OFFSET is zero (its position channels place
  it). Every rotation is the identity in that pose.
- Rotations: ``ik.solve_rotations`` with the twist reference of ``PointsRig.torso_rotations``.
- End Sites: a leaf (hands, HeadBack, heels, toes) continues its own bone by
  ``END_SITE_FRACTION`` of its length.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from keydance.errors import KeydanceError
from keydance.kinematics import median_bone_lengths
from keydance.motion import Motion, forward_kinematics
from keydance.skeleton import Skeleton
from keydance.synthesis.ik import RotationRig, kabsch, minimal_rotation

#: A leaf's End Site continues its bone by this fraction of the bone's length: markers have no tip
#: point, and viewers need a direction for the leaf's bone (Blender draws each joint as a bone
#: towards its child or End Site, and a zero-length one has none).
END_SITE_FRACTION = 0.25


class PointsRig(RotationRig):
    """A ``RotationRig`` made from joint positions alone (see the module docstring)."""

    @classmethod
    def from_clip(cls, skeleton: Skeleton, clip: np.ndarray, fps: float,
                  rest_pose: np.ndarray | None = None) -> PointsRig:
        """clip: (T, J, 3) global cm in skeleton order, whose median bone lengths are the rig's;
        rest_pose: (J, 3) global cm whose bone directions are the rest pose (default clip[0])."""
        clip = np.asarray(clip, float)
        rest_pose = clip[0] if rest_pose is None else np.asarray(rest_pose, float)
        par = skeleton.parents
        roots = [j for j, p in enumerate(par) if p < 0]
        if len(roots) != 1:
            raise KeydanceError(f"skeleton {skeleton.name!r} has {len(roots)} root joints; a BVH needs one")
        lengths = dict(zip(skeleton.bones[:, 0].tolist(), median_bone_lengths(clip, skeleton)))
        children = {j: [c for c, q in enumerate(par) if q == j] for j in range(skeleton.num_joints)}
        joints, parents, offsets, order, branches, end_sites = [], [], [], [], [], {}

        def add(name: str, parent: int, offset: np.ndarray, src: int, branch: bool) -> int:
            if name in joints:
                raise KeydanceError(f"skeleton {skeleton.name!r}: the BVH rig's joint name {name!r} is taken")
            joints.append(name)
            parents.append(parent)
            offsets.append(offset)
            order.append(src)
            branches.append(branch)
            return len(joints) - 1

        def walk(j: int, parent: int) -> None:
            i = add(skeleton.joints[j], parent, _rest_bone(skeleton, rest_pose, lengths, j), j, False)
            if not children[j]:
                end_sites[i] = END_SITE_FRACTION * offsets[i]
            for c in children[j]:
                if len(children[j]) > 1:  # one branch per bone (the branch sits on j: order j)
                    walk(c, add(f"{skeleton.joints[j]}_{skeleton.joints[c]}", i, np.zeros(3), j, True))
                else:
                    walk(c, i)

        walk(roots[0], -1)
        return cls(joints, parents, np.array(offsets), order, fps, end_sites=end_sites, branches=branches)

    @classmethod
    def from_keyframes(cls, keys: Sequence, skeleton: Skeleton, fps: float) -> PointsRig:
        """The rig of a synthesis: the first keyframe's bone directions at the median bone lengths
        of its clip (of the keyframe poses themselves when it comes from none).

        keys: the ``keyframes.Keyframe``s (each a ``pose`` (J, 3) cm and the ``motion`` it came from)."""
        k0 = keys[0]
        clip = k0.motion.select(skeleton.joints) if k0.motion is not None else np.stack([k.pose for k in keys])
        return cls.from_clip(skeleton, clip, fps, rest_pose=k0.pose)

    def bones_of(self, j: int) -> list[int]:
        """Rig joints at the far end of joint j's bones, through its branch joints."""
        def kids(i: int) -> list[int]:
            return np.nonzero(self.parents == i)[0].tolist()

        return [g for c in kids(j) for g in (kids(c) if self.branches[c] else [c])]

    def torso_rotations(self, positions: np.ndarray) -> np.ndarray:
        """(T, J, 3) global cm, skeleton order -> (T, J_rig, 3, 3): for every joint, the root's
        least-squares rotation of its rest bones onto the positions (the rest pose turned with the
        torso). As the twist reference it makes each joint's twist the minimal rotation from the
        rest pose so turned, which follows the dancer when the dancer turns."""
        pos = np.asarray(positions, float)[:, self.order]
        T, J = pos.shape[0], len(self.joints)
        r = int(np.nonzero(self.parents < 0)[0][0])
        bones = self.bones_of(r)
        local = self.offsets[bones] / np.linalg.norm(self.offsets[bones], axis=-1, keepdims=True)  # (C, 3)
        world = pos[:, bones] - pos[:, r, None]  # (T, C, 3)
        if len(bones) >= 2:
            R = kabsch(local, world / np.maximum(np.linalg.norm(world, axis=-1, keepdims=True), 1e-9))
        elif bones:
            R = minimal_rotation(np.broadcast_to(local[0], (T, 3)), world[:, 0])
        else:
            R = np.broadcast_to(np.eye(3), (T, 3, 3))
        return np.broadcast_to(R[:, None], (T, J, 3, 3))

    def solve(self, positions: np.ndarray, reference: np.ndarray | None = None, rigid: bool = True) -> Motion:
        """As ``RotationRig.solve``; the twist reference defaults to ``torso_rotations``. With
        ``rigid=False``, every joint also gets position channels (``stretch``)."""
        m = super().solve(positions, self.torso_rotations(positions) if reference is None else reference)
        return m if rigid else self.stretch(m, positions)

    def fit(self, positions: np.ndarray, joints: Sequence[str], rigid: bool = True) -> tuple[Motion, np.ndarray]:
        """``solve(positions, rigid=rigid)`` and how far its joints ``joints`` (the positions'
        order) are from the positions: (Motion, (T, J) cm)."""
        m = self.solve(positions, rigid=rigid)
        return m, np.linalg.norm(m.select(joints) - np.asarray(positions, float), axis=-1)

    def stretch(self, motion: Motion, positions: np.ndarray) -> Motion:
        """``motion`` (this rig's solve of ``positions``) with a position channel on every joint,
        set so that each joint sits exactly on its point: the bones keep their solved rotations and
        take, frame by frame, the lengths the positions have (markers' bones change length by 1
        to 5 cm; a rigid rig cannot follow that). The OFFSETs stay the rig's rest pose."""
        pos = np.asarray(positions, float)[:, self.order]  # a branch joint's point is its parent's
        _, grot = forward_kinematics(motion.rotations, motion.translations, motion.parents)
        tr = motion.translations.copy()
        for j, p in enumerate(motion.parents):
            if p >= 0:  # the bone in its parent's frame: R_p^T (x_j - x_p)
                tr[:, j] = np.einsum("tji,tj->ti", grot[:, p], pos[:, j] - pos[:, p])
        return dataclasses.replace(motion, translations=tr, _positions=None,
                                   has_position_channels=np.ones(len(motion.joints), bool))


def _rest_bone(skeleton: Skeleton, rest_pose: np.ndarray, lengths: dict[int, float], j: int) -> np.ndarray:
    """(3,) cm: joint j's OFFSET, its bone's direction in the rest pose at its median length."""
    p = skeleton.parents[j]
    if p < 0:
        return np.zeros(3)
    d = rest_pose[j] - rest_pose[p]
    n = float(np.linalg.norm(d))
    if n < 1e-6:
        raise KeydanceError(f"the rest pose (the first keyframe or frame) has {skeleton.joints[j]} on "
                            f"{skeleton.joints[p]}: no bone direction for the BVH rig")
    return d / n * lengths[j]
