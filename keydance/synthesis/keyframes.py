"""Keyframes of a synthesis: ``CLIP@FRAME`` arguments, poses and clip frames normalised to
``Keyframe``s on the checkpoint's skeleton, and a reference clip's controls laid onto the output
timeline (frame 0 = the first keyframe, keyframe i at ``key_frames[i]``)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError
from keydance.features import motion_features
from keydance.motion import Motion
from keydance.skeleton import Skeleton
from keydance.synthesis import controls


@dataclass
class Keyframe:
    """One keyframe: a pose in skeleton joint order, and where it came from."""

    pose: np.ndarray  # (J, 3) global cm
    label: str
    motion: Motion | None = None  # the clip it was taken from
    frame: int | None = None  # its frame in that clip
    before: np.ndarray | None = None  # (J, 3) the clip's previous frame, for the keyframe's velocity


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


def _clip_keyframe(i: int, src, frame, loaded: dict[str, Motion], skeleton: Skeleton) -> Keyframe:
    """Keyframe ``i`` (0-based) from frame ``frame`` of a Motion or a file (loaded once, kept in
    ``loaded``)."""
    from keydance.io import load_motion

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
    return Keyframe(pose=pos[frame].copy(), label=label, motion=motion, frame=int(frame),
                    before=pos[frame - 1].copy() if frame > 0 else None)


def normalise_keyframes(keyframes: Sequence, skeleton: Skeleton) -> list[Keyframe]:
    """Keyframes given as (J, 3) poses, (Motion, frame) or (path, frame) pairs, or "CLIP@FRAME"."""
    loaded: dict[str, Motion] = {}
    out = []
    for i, k in enumerate(keyframes):
        if isinstance(k, (str, os.PathLike)) and not isinstance(k, np.ndarray):
            k = parse_keyframe_arg(str(k))
        if isinstance(k, tuple) and len(k) == 2:
            out.append(_clip_keyframe(i, k[0], k[1], loaded, skeleton))
            continue
        pose = np.asarray(k, dtype=float)
        if pose.shape != (skeleton.num_joints, 3):
            raise KeydanceError(f"keyframe {i + 1} has shape {pose.shape}; the checkpoint's skeleton "
                                f"{skeleton.name!r} needs ({skeleton.num_joints}, 3) global positions in cm")
        if not np.isfinite(pose).all():
            raise KeydanceError(f"keyframe {i + 1} has non-finite positions")
        out.append(Keyframe(pose=pose.copy(), label=f"{i + 1}"))
    return out


def _one_clip(keys: list[Keyframe]) -> bool:
    m = keys[0].motion
    return m is not None and all(k.motion is m for k in keys) and \
        all(b.frame > a.frame for a, b in pairwise(keys))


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


def clip_controls(keys: list[Keyframe], key_frames: np.ndarray, lengths: Sequence[int],
                  skeleton: Skeleton) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The reference clip's root path (T, 3) cm and velocity factors (T, 5) cm/frame on the output
    timeline, when every keyframe comes from one clip in increasing frame order, else (None,
    None). A segment's factors are scaled by its clip frame gap / its length (its time stretch)."""
    if not _one_clip(keys):
        return None, None
    feats = motion_features(keys[0].motion, skeleton)
    path = _resample_clip(feats.root_position.astype(float), keys, key_frames)
    seg, _ = controls.segment_alpha(key_frames)
    gaps = np.diff([k.frame for k in keys]) / np.asarray(lengths, float)
    factors = _resample_clip(feats.velocity_factors.astype(float), keys, key_frames) * gaps[seg][:, None]
    return path, factors
