"""Inference as a product: keyframes + controls -> a dance (positions, and rotations where the
skeleton has them).

``synthesize(checkpoint, keyframes, lengths, ...)`` generates through any number of keyframes
in one call: segment i is one ``keydance.inference.Request`` from keyframe i to keyframe i+1, all
segments (of every candidate) go through ``generate`` together, batched by length, and the
segments are chained on one timeline (frame 0 = the first keyframe, keyframe i at
``sum(lengths[:i])``). Each keyframe's pose appears exactly at its frame. Controls are made by
``keydance.synthesis.controls``.

Post-processing, in order: optional foot locking (``keydance.ik.foot_lock``, contacts derived
from the generated positions by the skeleton's thresholds) and, for rotation skeletons,
inverse kinematics onto the reference clip's skeleton (``keydance.ik.RotationRig``), so every
export (BVH, NPZ, JSON, previews) shows the same motion with the keyframes' bone lengths.
``Candidate.raw_positions`` keeps the network's own output.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write, check_output_path
from keydance.features import facing_angle, motion_features, velocities, velocity_factors
from keydance.motion import Motion
from keydance.skeleton import PART_NAMES, Skeleton
from keydance.synthesis import controls

log = logging.getLogger(__name__)

#: Frame rate used when no keyframe comes from a clip (the datasets' own rates).
DEFAULT_FPS = {"melody": 25.0}
FALLBACK_FPS = 30.0
#: A keyframe reproduced worse than this (cm, after IK) is reported.
KEY_TOLERANCE = 0.5


@dataclass
class Keyframe:
    """One keyframe: a pose in skeleton joint order, and where it came from."""

    pose: np.ndarray  # (J, 3) global cm
    label: str
    motion: Motion | None = None  # the clip it was taken from
    frame: int | None = None  # its frame in that clip
    before: np.ndarray | None = None  # (J, 3) the clip's previous frame, for the keyframe's velocity


@dataclass
class Candidate:
    """One generated dance and the controls it was generated with."""

    positions: np.ndarray  # (T, J, 3) global cm, skeleton order: the final motion
    raw_positions: np.ndarray  # (T, J, 3) the network's output, before foot lock and IK
    trajectory: np.ndarray  # (T, 3) target root path, cm
    target_factors: np.ndarray  # (T, 5) cm/frame
    generated_factors: np.ndarray  # (T, 5) cm/frame, of ``positions`` (frame 0 copies frame 1)
    motion: Motion  # what the exporters write (rotations where the skeleton has them)
    contacts: np.ndarray  # (T, 4) 0/1 contact labels of the motion before foot lock
    foot_skating_before: float  # cm/frame, without foot lock
    foot_skating_after: float | None  # cm/frame, with foot lock (None when not asked)
    ik_error: float | None  # mean cm the IK onto the keyframes' skeleton moved the network's joints


@dataclass
class Synthesis:
    """The result of ``synthesize``; the first candidate is the unperturbed one."""

    candidates: list[Candidate]
    key_frames: np.ndarray  # (K,) output frame of each keyframe
    keyframes: list[Keyframe]
    lengths: list[int]
    skeleton: Skeleton
    fps: float
    trajectory_spec: str
    warnings: list[str] = field(default_factory=list)
    keyframe_error: float = 0.0  # max cm between a keyframe pose and the exported frame
    variant_spread: float | None = None  # mean per-joint cm between candidates, over pairs

    # The first candidate's arrays, for the common one-candidate case.
    @property
    def positions(self) -> np.ndarray:
        return self.candidates[0].positions

    @property
    def trajectory(self) -> np.ndarray:
        return self.candidates[0].trajectory

    @property
    def target_factors(self) -> np.ndarray:
        return self.candidates[0].target_factors

    @property
    def generated_factors(self) -> np.ndarray:
        return self.candidates[0].generated_factors

    @property
    def generated_trajectory(self) -> np.ndarray:
        return self.candidates[0].positions[:, self.skeleton.root_index]

    @property
    def motion(self) -> Motion:
        return self.candidates[0].motion

    @property
    def num_frames(self) -> int:
        return len(self.positions)

    def save(self, path: str | os.PathLike, variant: int = 0, inputs: Sequence = ()) -> Path:
        """Write one candidate: .bvh (rotation skeletons), .npz (the ``convert`` layout plus
        key_frames, trajectory, target_factors, generated_factors) or .json (positions)."""
        return save_candidate(self, self.candidates[variant], path, inputs)


# ----------------------------------------------------------------------------- inputs

def load_model(checkpoint) -> tuple[object, Skeleton, dict]:
    """(net, skeleton, checkpoint dict) from a path or an already loaded checkpoint dict."""
    from keydance.checkpoint import build_model, load_checkpoint

    ck = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(checkpoint)
    net, _, skeleton = build_model(ck)
    return net, skeleton, ck


def parse_keyframe_arg(text: str) -> tuple[str, int]:
    """``"clip.bvh@120"`` -> ("clip.bvh", 120)."""
    path, sep, frame = str(text).rpartition("@")
    if not sep or not path:
        raise KeydanceError(f"keyframe {text!r} must be CLIP@FRAME, e.g. dance.bvh@120")
    try:
        n = int(frame)
    except ValueError:
        raise KeydanceError(f"keyframe {text!r}: frame {frame!r} is not a whole number") from None
    return path, n


def _check_clip_skeleton(motion: Motion, skeleton: Skeleton, label: str) -> None:
    if set(skeleton.joints) <= set(motion.joints):
        return
    theirs = f"skeleton {motion.skeleton.name!r}" if motion.skeleton is not None else "an unknown skeleton"
    missing = [n for n in skeleton.joints if n not in motion.joints]
    raise KeydanceError(f"keyframe {label}: the clip is on {theirs} ({motion.num_joints} joints) but the checkpoint "
                        f"was trained on skeleton {skeleton.name!r} ({skeleton.num_joints} joints); "
                        f"missing joint(s): {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}",
                        motion.source)


def normalise_keyframes(keyframes: Sequence, skeleton: Skeleton) -> list[Keyframe]:
    """Keyframes given as (J, 3) poses, (Motion, frame) or (path, frame) pairs, or "CLIP@FRAME"."""
    from keydance.io import load_motion

    loaded: dict[str, Motion] = {}
    out = []
    for i, k in enumerate(keyframes):
        label = f"{i + 1}"
        if isinstance(k, (str, os.PathLike)) and not isinstance(k, np.ndarray):
            k = parse_keyframe_arg(str(k))
        if isinstance(k, tuple) and len(k) == 2:
            src, frame = k
            if isinstance(src, (str, os.PathLike)):
                key = str(src)
                if key not in loaded:
                    loaded[key] = load_motion(src)
                motion = loaded[key]
                label = f"{i + 1} ({Path(src).name}@{frame})"
            elif isinstance(src, Motion):
                motion = src
                label = f"{i + 1} ({Path(motion.source).name if motion.source else 'clip'}@{frame})"
            else:
                raise KeydanceError(f"keyframe {i + 1}: expected (Motion or path, frame), got {type(src).__name__}")
            if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)):
                raise KeydanceError(f"keyframe {label}: the frame must be a whole number")
            _check_clip_skeleton(motion, skeleton, label)
            if not 0 <= frame < motion.num_frames:
                raise KeydanceError(f"keyframe {label}: frame {frame} is outside the clip's frames "
                                    f"0..{motion.num_frames - 1}", motion.source)
            pos = motion.select(skeleton.joints)
            out.append(Keyframe(pose=pos[frame].copy(), label=label, motion=motion, frame=int(frame),
                                before=pos[frame - 1].copy() if frame > 0 else None))
        else:
            pose = np.asarray(k, dtype=float)
            if pose.shape != (skeleton.num_joints, 3):
                raise KeydanceError(f"keyframe {i + 1} has shape {pose.shape}; the checkpoint's skeleton "
                                    f"{skeleton.name!r} needs ({skeleton.num_joints}, 3) global positions in cm")
            if not np.isfinite(pose).all():
                raise KeydanceError(f"keyframe {i + 1} has non-finite positions")
            out.append(Keyframe(pose=pose.copy(), label=label))
    return out


def _one_clip(keys: list[Keyframe]) -> bool:
    m = keys[0].motion
    return m is not None and all(k.motion is m for k in keys) and \
        all(b.frame > a.frame for a, b in zip(keys, keys[1:]))


def _resample_clip(values: np.ndarray, keys: list[Keyframe], key_frames: np.ndarray) -> np.ndarray:
    """A clip array (Tc, D) laid onto the output timeline (T, D), each segment stretched from its
    clip frames to its length by linear interpolation."""
    T = int(key_frames[-1]) + 1
    seg, a = controls.segment_alpha(key_frames)
    g0 = np.array([k.frame for k in keys], float)
    clip_t = g0[seg] + a * (g0[seg + 1] - g0[seg])
    src = np.arange(len(values), dtype=float)
    out = np.stack([np.interp(clip_t, src, values[:, d]) for d in range(values.shape[1])], -1)
    return out.reshape(T, -1)


# ----------------------------------------------------------------------------- main entry

def synthesize(checkpoint, keyframes: Sequence, lengths: Sequence[int], trajectory: str | None = None,
               velocity_scale: float = 1.0, part_scale: Mapping[str, float] | None = None,
               velocity_curve: str | os.PathLike | None = None, part_factors: Mapping[str, float] | None = None,
               foot_lock: bool = False, variants: int = 1, seed: int = 0, fps: float | None = None,
               device: str = "cpu", lateral_cm: float = controls.VARIANT_LATERAL_CM,
               factor_fraction: float = controls.VARIANT_FACTOR_FRACTION, follow: bool = True) -> Synthesis:
    """Generate a dance through ``keyframes``.

    checkpoint: a .pt path or a loaded checkpoint dict.
    keyframes: K >= 2 of: (J, 3) global cm poses in the checkpoint skeleton's joint order,
        (Motion, frame) or (path, frame) pairs, or "CLIP@FRAME" strings.
    lengths: K-1 frame counts between consecutive keyframes, 5..400 each.
    trajectory: a spec of ``keydance.synthesis.controls`` (clip, spline, line, arc:R, jump:H, squat:D,
        BASE+jump:H, or a frame,x,y,z CSV); default ``clip`` when all keyframes come from one
        clip in increasing frame order, else ``spline``.
    velocity_scale, part_scale: multipliers of the velocity factors (global; per part name).
    velocity_curve: CSV of factors over time (see ``controls.read_velocity_curve``).
    part_factors: constant factors (cm/frame) for the named parts.
    Default factors: the reference clip's own when all keyframes come from one clip in
    increasing order (scaled by each segment's time stretch), else the training data's median.
    foot_lock: pin planted feet and re-solve the legs (see ``keydance.ik.foot_lock``).
    variants: K candidates; the first uses the controls as given, the others perturb them
        (lateral path offset up to ``lateral_cm``, factors times 1 +- ``factor_fraction`` per
        part and segment), seeded by ``seed``.
    follow: make each segment obey its velocity factors after the network (``keydance.synthesis.follow``);
        False keeps the network's own speeds.
    Controls outside the training data's range issue ``controls.ControlWarning`` (also listed
    in ``Synthesis.warnings``); bad input raises ``KeydanceError``.
    """
    if isinstance(variants, bool) or not isinstance(variants, (int, np.integer)) or variants < 1:
        raise KeydanceError(f"variants must be a whole number of at least 1, got {variants!r}")
    if variants > 64:
        raise KeydanceError(f"variants {variants} is more than 64; generate in several calls")
    net, skel, ck = load_model(checkpoint)
    net.to(device)
    keys = normalise_keyframes(keyframes, skel)
    key_frames = controls.key_frames_of(lengths, len(keys))
    lengths = [int(n) for n in lengths]
    T = int(key_frames[-1]) + 1
    stats = ck.get("data_stats", {})
    if fps is None:
        fps = next((k.motion.fps for k in keys if k.motion is not None), DEFAULT_FPS.get(skel.name, FALLBACK_FPS))

    poses = np.stack([k.pose for k in keys])  # (K, J, 3)
    key_roots = poses[:, skel.root_index]
    key_facing = facing_angle(poses, skel)
    clip_path = clip_factors = None
    if _one_clip(keys):
        feats = motion_features(keys[0].motion, skel)
        clip_path = _resample_clip(feats.root_position.astype(float), keys, key_frames)
        seg, _ = controls.segment_alpha(key_frames)
        gaps = np.diff([k.frame for k in keys]) / np.asarray(lengths, float)
        clip_factors = _resample_clip(feats.velocity_factors.astype(float), keys, key_frames) * gaps[seg][:, None]
    path, spec = controls.make_trajectory(trajectory, key_roots, key_frames, key_facing, clip_path)
    path[key_frames] = key_roots  # the keyframes' roots are where the path must pass

    if clip_factors is not None:
        base = clip_factors
    else:
        median = np.asarray(stats.get("velocity_factor_median", np.ones(5)), float)
        base = np.broadcast_to(median, (T, 5)).copy()
    for name, v in controls.check_parts(part_factors, "part factors").items():
        base[:, PART_NAMES.index(name)] = v
    if velocity_curve is not None:
        base = controls.read_velocity_curve(velocity_curve, T, base)
    factors = controls.scale_factors(base, velocity_scale, part_scale)
    messages = controls.check_ranges(path, factors, stats)

    rng = np.random.default_rng(seed)
    plans = [(path, factors)]
    for _ in range(variants - 1):
        plans.append(controls.perturb(path, factors, key_frames, key_facing, rng, lateral_cm, factor_fraction))

    raw = _generate(net, skel, keys, key_frames, plans, device, follow)
    rig, reference = _rig(keys, skel, key_frames, fps)
    candidates = [_finish(raw_c, traj, fac, keys, key_frames, skel, rig, reference, foot_lock, fps)
                  for raw_c, (traj, fac) in zip(raw, plans)]

    key_err = max(float(np.linalg.norm(c.positions[key_frames] - poses, axis=-1).max()) for c in candidates)
    if key_err > KEY_TOLERANCE:
        msg = (f"keyframes are reproduced only within {key_err:.2f} cm: the exported skeleton has the bone "
               f"lengths of keyframe {keys[0].label}, and other keyframes' clips differ from it")
        controls.warn(msg)
        messages.append(msg)
    spread = None
    if variants > 1:
        d = [np.linalg.norm(a.positions - b.positions, axis=-1).mean()
             for i, a in enumerate(candidates) for b in candidates[i + 1:]]
        spread = float(np.mean(d))
    return Synthesis(candidates=candidates, key_frames=key_frames, keyframes=keys, lengths=lengths, skeleton=skel,
                     fps=float(fps), trajectory_spec=spec, warnings=messages, keyframe_error=key_err,
                     variant_spread=spread)


def _generate(net, skel: Skeleton, keys: list[Keyframe], key_frames: np.ndarray, plans, device,
              follow: bool = True) -> list[np.ndarray]:
    """Every segment of every candidate in one ``generate`` call; (T, J, 3) per candidate."""
    import torch

    from keydance.inference import Request, generate

    reqs = []
    for traj, fac in plans:
        for i in range(len(keys) - 1):
            f0, f1 = int(key_frames[i]), int(key_frames[i + 1])
            reqs.append(Request(key1=keys[i].pose, key2=keys[i + 1].pose, trajectory=traj[f0:f1 + 1],
                                factors=fac[f0:f1 + 1], before=keys[i].before))
    with torch.inference_mode():
        segs = generate(net, reqs, skel, device=device, follow=follow)
    out = []
    S = len(keys) - 1
    for c in range(len(plans)):
        parts = segs[c * S:(c + 1) * S]
        pos = np.concatenate([parts[0]] + [p[1:] for p in parts[1:]], axis=0)
        pos[key_frames] = np.stack([k.pose for k in keys])
        out.append(pos)
    return out


def _rig(keys: list[Keyframe], skel: Skeleton, key_frames: np.ndarray, fps: float):
    """The IK skeleton and (T, J, 3, 3) reference rotations (keyframes' global rotations slerped
    between them), or (None, None) for points skeletons."""
    from keydance.synthesis.ik import RotationRig, slerp_rotations

    if skel.kind != "rotations":
        return None, None
    if all(k.motion is not None and k.motion.has_rotations for k in keys):
        rig = RotationRig.from_motion(keys[0].motion, skel)
        key_rot = np.concatenate([rig.global_rotations(k.motion, [k.frame]) for k in keys])  # (K, J, 3, 3)
    else:
        # No rotations to start from: the first keyframe is the rest pose.
        from keydance.motion import forward_kinematics

        rig = RotationRig.from_pose(keys[0].pose, skel, fps)
        m = rig.solve(np.stack([k.pose for k in keys]))
        _, key_rot = forward_kinematics(m.rotations, m.translations, m.parents)
    seg, a = controls.segment_alpha(key_frames)
    reference = slerp_rotations(key_rot[seg], key_rot[seg + 1], a)
    return rig, reference


def _factors_of(positions: np.ndarray, skel: Skeleton) -> np.ndarray:
    return velocity_factors(velocities(positions), skel)


def _finish(raw: np.ndarray, traj, fac, keys, key_frames, skel: Skeleton, rig, reference, lock: bool,
            fps: float) -> Candidate:
    from keydance.evaluate.metrics import contact_labels
    from keydance.synthesis.ik import foot_lock, foot_skating

    def exported(pos):
        if rig is None:
            m = Motion.from_positions(pos, skel.joints, skel.parents, fps, skeleton=skel)
            return m, pos
        m = rig.solve(pos, reference)
        m.skeleton = skel
        return m, m.positions[:, [m.joints.index(n) for n in skel.joints]]

    # Lock after IK: the two-bone solve keeps the IK skeleton's bone lengths, so the second IK
    # reproduces the locked feet instead of moving them by the network's bone-length noise.
    motion, final = exported(raw)
    ik_err = None if rig is None else float(np.linalg.norm(final - raw, axis=-1).mean())
    contacts = contact_labels(final[None], skel)[0]
    before = foot_skating(final, contacts, skel)
    after = None
    if lock:
        motion, final = exported(foot_lock(final, contacts, skel, key_frames))
        after = foot_skating(final, contacts, skel)
    return Candidate(positions=final, raw_positions=raw, trajectory=traj, target_factors=fac,
                     generated_factors=_factors_of(final, skel), motion=motion, contacts=contacts,
                     foot_skating_before=before, foot_skating_after=after, ik_error=ik_err)


# ----------------------------------------------------------------------------- export

OUTPUT_SUFFIXES = (".bvh", ".npz", ".json")


def check_output(path: str | os.PathLike, skeleton: Skeleton, inputs: Sequence = ()) -> Path:
    """Refuse an output the skeleton cannot fill (BVH of a points skeleton) before generating."""
    path = check_output_path(path, list(inputs))
    suffix = path.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise KeydanceError("output must end in .bvh, .npz or .json", path)
    if suffix == ".bvh" and skeleton.kind != "rotations":
        raise KeydanceError(f"skeleton {skeleton.name!r} has positions only, no joint rotations, so it cannot be "
                            f"written as BVH; write .npz or .json instead", path)
    if not path.parent.exists():
        raise KeydanceError("output folder does not exist", path.parent)
    return path


def save_candidate(result: Synthesis, cand: Candidate, path: str | os.PathLike, inputs: Sequence = ()) -> Path:
    import json

    path = check_output(path, result.skeleton, inputs)
    suffix = path.suffix.lower()
    extras = dict(key_frames=result.key_frames.astype(np.int64), trajectory=cand.trajectory,
                  target_factors=cand.target_factors, generated_factors=cand.generated_factors,
                  part_names=np.array(PART_NAMES))
    if suffix == ".bvh":
        from keydance.io import bvh

        bvh.save(cand.motion, path)
    elif suffix == ".npz":
        from keydance.io import npz

        npz.save(cand.motion, path, **extras)
    else:
        m = cand.motion
        doc = dict(fps=m.fps, joints=m.joints, parents=m.parents.tolist(), skeleton=result.skeleton.name,
                   key_frames=result.key_frames.tolist(), positions=np.round(m.positions, 4).tolist(),
                   trajectory=np.round(cand.trajectory, 4).tolist(),
                   target_factors=np.round(cand.target_factors, 4).tolist(),
                   generated_factors=np.round(cand.generated_factors, 4).tolist(), part_names=list(PART_NAMES))
        with atomic_write(path, "w") as fh:
            json.dump(doc, fh)
    return path


def variant_path(path: str | os.PathLike, k: int) -> Path:
    """Where candidate k is written beside OUT: OUT itself for k = 0, else OUT-vK.ext."""
    path = Path(path)
    return path if k == 0 else path.with_name(f"{path.stem}-v{k}{path.suffix}")


def summary_lines(result: Synthesis) -> list[str]:
    """Human-readable facts about a result, one per line."""
    c0 = result.candidates[0]
    lines = [f"{result.num_frames} frames at {result.fps:g} fps through {len(result.keyframes)} keyframes "
             f"(frames {', '.join(map(str, result.key_frames.tolist()))}), trajectory {result.trajectory_spec}"]
    gen = result.generated_factors[1:].mean(axis=0)
    tgt = result.target_factors[1:].mean(axis=0)
    lines.append("mean velocity factors target / generated (cm/frame): " + ", ".join(
        f"{p} {t:.2f}/{g:.2f}" for p, t, g in zip(PART_NAMES, tgt, gen)))
    root_err = np.linalg.norm(result.generated_trajectory - result.trajectory, axis=-1).mean()
    lines.append(f"root path: mean {root_err:.1f} cm from the target")
    # How far the last generated frame of each segment was from the keyframe it arrives at.
    step = np.linalg.norm(np.diff(result.positions, axis=0), axis=-1).mean(axis=1)  # (T-1,) cm per joint
    arrive = step[result.key_frames[1:] - 1]
    typical = np.median(np.delete(step, result.key_frames[1:] - 1)) if len(step) > len(arrive) else 0.0
    lines.append("step onto each keyframe (mean per joint): " + ", ".join(f"{a:.1f}" for a in arrive)
                 + f" cm; typical step {typical:.1f} cm")
    if c0.foot_skating_after is not None:
        lines.append("foot skating (mean horizontal speed of contact-labelled feet): "
                     + "; ".join(f"{c.foot_skating_before:.3f} -> {c.foot_skating_after:.3f} cm/frame"
                                 for c in result.candidates))
    else:
        lines.append(f"foot skating: {c0.foot_skating_before:.3f} cm/frame")
    if c0.ik_error is not None:
        lines.append(f"inverse kinematics onto the keyframes' skeleton moved joints by {c0.ik_error:.2f} cm on "
                     f"average; keyframes within {result.keyframe_error:.3f} cm")
    if result.variant_spread is not None:
        lines.append(f"{len(result.candidates)} variants differ by {result.variant_spread:.1f} cm per joint on "
                     f"average (pairwise)")
    return lines
