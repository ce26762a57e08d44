"""Export of a synthesis: generated positions turned into the motion the files hold (rotations by
inverse kinematics where the skeleton has them; for a points skeleton's .bvh, on the rig of
``keydance.synthesis.rig``), the output checks, and the writers (.bvh, .npz, .json)."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write, check_output_path
from keydance.motion import Motion, forward_kinematics
from keydance.skeleton import PART_NAMES, Skeleton
from keydance.synthesis import controls
from keydance.synthesis.ik import RotationRig, slerp_rotations
from keydance.synthesis.rig import PointsRig

log = logging.getLogger(__name__)

OUTPUT_SUFFIXES = (".bvh", ".npz", ".json")


def rig_from_keyframes(keys: Sequence, skel: Skeleton, key_frames: np.ndarray,
                       fps: float) -> tuple[RotationRig | None, np.ndarray | None]:
    """The skeleton to solve rotations on, and (T, J, 3, 3) reference rotations in its joint order
    (the keyframes' global rotations slerped between them), or (None, None) for points skeletons.

    keys: the ``keyframes.Keyframe``s; the rig takes the first keyframe's clip (its offsets, so its
    bone lengths), or the first keyframe's pose as the rest pose when a keyframe has no rotations."""
    if skel.representation != "rotations":
        return None, None
    if all(k.motion is not None and k.motion.has_rotations for k in keys):
        rig = RotationRig.from_motion(keys[0].motion, skel)
        key_rot = np.concatenate([rig.global_rotations(k.motion, [k.frame]) for k in keys])  # (K, J, 3, 3)
    else:
        # No rotations to start from: the first keyframe is the rest pose.
        rig = RotationRig.from_pose(keys[0].pose, skel, fps)
        m = rig.solve(np.stack([k.pose for k in keys]))
        _, key_rot = forward_kinematics(m.rotations, m.translations, m.parents)
    seg, a = controls.segment_alpha(key_frames)
    reference = slerp_rotations(key_rot[seg], key_rot[seg + 1], a)
    return rig, reference


def export_motion(positions: np.ndarray, skel: Skeleton, rig: RotationRig | None, reference: np.ndarray | None,
                  fps: float) -> tuple[Motion, np.ndarray]:
    """The Motion the exporters write for (T, J, 3) global cm positions in skeleton order, and its
    positions (T, J, 3) in skeleton order: the positions themselves on a points skeleton (no rig),
    else the rig's rotations solved towards them (twist from ``reference``)."""
    if rig is None:
        return Motion.from_positions(positions, skel.joints, skel.parents, fps, skeleton=skel), positions
    m = rig.solve(positions, reference)
    m.skeleton = skel
    return m, m.positions[:, [m.joints.index(n) for n in skel.joints]]


def check_output(path: str | os.PathLike, skeleton: Skeleton, inputs: Sequence = ()) -> Path:
    """Refuse an output path before generating: an unknown suffix, an input file, a missing folder."""
    path = check_output_path(path, list(inputs))
    suffix = path.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise KeydanceError("output must end in .bvh, .npz or .json", path)
    if not path.parent.exists():
        raise KeydanceError("output folder does not exist", path.parent)
    return path


def save_candidate(result, cand, path: str | os.PathLike, inputs: Sequence = (), rigid_bones: bool = False) -> Path:
    """Write candidate ``cand`` of synthesis ``result`` (a ``pipeline.Synthesis``): .bvh, .npz (the
    ``convert`` layout plus key_frames, trajectory, target_factors, generated_factors) or .json.
    rigid_bones: a points skeleton's .bvh on fixed bones (see ``bvh_motion``)."""
    import json

    path = check_output(path, result.skeleton, inputs)
    suffix = path.suffix.lower()
    if not all(np.isfinite(a).all() for a in (cand.positions, cand.motion.positions, cand.trajectory,
                                               cand.target_factors, cand.generated_factors)):
        raise KeydanceError("refusing to write a dance with NaN or infinite values", path)
    extras = {"key_frames": result.key_frames.astype(np.int64), "trajectory": cand.trajectory,
              "target_factors": cand.target_factors, "generated_factors": cand.generated_factors,
              "part_names": np.array(PART_NAMES)}
    if suffix == ".bvh":
        from keydance.io import bvh

        bvh.save(bvh_motion(result, cand, rigid_bones), path)
    elif suffix == ".npz":
        from keydance.io import npz

        npz.save(cand.motion, path, **extras)
    else:
        m = cand.motion
        doc = {"fps": m.fps, "joints": m.joints, "parents": m.parents.tolist(), "skeleton": result.skeleton.name,
               "key_frames": result.key_frames.tolist(), "positions": np.round(m.positions, 4).tolist(),
               "trajectory": np.round(cand.trajectory, 4).tolist(),
               "target_factors": np.round(cand.target_factors, 4).tolist(),
               "generated_factors": np.round(cand.generated_factors, 4).tolist(), "part_names": list(PART_NAMES)}
        with atomic_write(path, "w") as fh:
            json.dump(doc, fh)
    return path


def bvh_motion(result, cand, rigid_bones: bool = False) -> Motion:
    """The rotation Motion a .bvh of candidate ``cand`` holds: its own on a rotation skeleton; on a
    points skeleton its positions solved on ``PointsRig.from_keyframes`` (the first keyframe's
    pose and its clip's median bones), with position channels that put every joint on its point
    (``PointsRig.stretch``), or with rigid_bones on those fixed bones alone (the joints then
    differ from the positions by about the positions' bone-length differences from those, see
    docs/point-bvh.md)."""
    if cand.motion.has_rotations:
        return cand.motion
    skel = result.skeleton
    m, err = PointsRig.from_keyframes(result.keyframes, skel, result.fps).fit(cand.positions, skel.joints,
                                                                              rigid=rigid_bones)
    log.info("BVH rig of points skeleton %r (%s bones): joints %.4f cm (mean) from the generated positions, "
             "keyframes %.4f cm", skel.name, "rigid" if rigid_bones else "stretching", err.mean(),
             err[result.key_frames].mean())
    return m


def variant_path(path: str | os.PathLike, k: int) -> Path:
    """Where candidate k is written beside OUT: OUT itself for k = 0, else OUT-vK.ext."""
    path = Path(path)
    return path if k == 0 else path.with_name(f"{path.stem}-v{k}{path.suffix}")
