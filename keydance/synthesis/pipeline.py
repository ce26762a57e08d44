"""Inference as a product: keyframes + controls -> a dance (positions, and rotations where the
skeleton has them).

``synthesize(checkpoint, keyframes, lengths, ...)`` generates through any number of keyframes
in one call: segment i is one ``keydance.synthesis.inference.Request`` from keyframe i to keyframe i+1, all
segments (of every candidate) go through ``generate`` together, batched by length, and the
segments are chained on one timeline (frame 0 = the first keyframe, keyframe i at
``sum(lengths[:i])``). Each keyframe's pose appears exactly at its frame. Keyframes are read by
``keydance.synthesis.keyframes``, controls made by ``keydance.synthesis.controls``.

Post-processing, in order: for rotation skeletons, inverse kinematics onto the reference clip's
skeleton (``keydance.synthesis.export.rig_from_keyframes``), so every export (BVH, NPZ, JSON,
previews) shows the same motion with the keyframes' bone lengths, then optional foot locking
(``keydance.synthesis.ik.foot_lock``, contacts derived from the motion by the skeleton's
thresholds) and the IK again. ``Candidate.raw_positions`` keeps the network's own output.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from keydance.errors import KeydanceError
from keydance.features import facing_angle
from keydance.kinematics import foot_contacts, foot_skating, velocities, velocity_factors
from keydance.motion import Motion
from keydance.skeleton import NUM_PARTS, PART_NAMES, Skeleton
from keydance.synthesis import controls, ik, ranges
from keydance.synthesis import variants as variants_
from keydance.synthesis.export import export_motion, rig_from_keyframes, save_candidate
from keydance.synthesis.keyframes import Keyframe, clip_controls, normalise_keyframes
from keydance.synthesis.levels import check_serves, resolve_request, serves

log = logging.getLogger(__name__)

#: Frame rate used when no keyframe comes from a clip (the datasets' own rates).
DEFAULT_FPS = {"melody": 25.0}
FALLBACK_FPS = 30.0
#: A keyframe reproduced worse than this (cm, after IK) is reported.
KEY_TOLERANCE = 0.5
#: More candidates than this are refused (generate in several calls).
MAX_VARIANTS = 64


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
    path_mode: str = "exact"  # how the root path was given (keydance.synthesis.levels.PATH_MODES)
    factor_mode: str = "curve"  # how the velocity factors were given (FACTOR_MODES)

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

    def save(self, path: str | os.PathLike, variant: int = 0, inputs: Sequence = (),
             rigid_bones: bool = False) -> Path:
        """Write one candidate: .bvh (a points skeleton's on the rig of ``keydance.synthesis.rig``,
        exact through position channels, or on fixed bones with ``rigid_bones``), .npz (the
        ``convert`` layout plus key_frames, trajectory, target_factors, generated_factors) or
        .json (positions)."""
        return save_candidate(self, self.candidates[variant], path, inputs, rigid_bones)


# ----------------------------------------------------------------------------- the steps

class LoadedModel(NamedTuple):
    """A checkpoint's network, built once: what ``synthesize`` takes to skip loading it again."""

    net: object  # the family's network, in eval mode
    skeleton: Skeleton
    checkpoint: dict  # the loaded checkpoint (its data statistics pick the default controls)


def load_model(checkpoint) -> LoadedModel:
    """(net, skeleton, checkpoint dict) from a path or an already loaded checkpoint dict; a
    ``LoadedModel`` is returned as it is (its network is not built again)."""
    if isinstance(checkpoint, LoadedModel):
        return checkpoint
    from keydance.checkpoint import build_model, load_checkpoint

    ck = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(checkpoint)
    net, _, skeleton = build_model(ck)
    return LoadedModel(net, skeleton, ck)


def synthesize(checkpoint, keyframes: Sequence, lengths: Sequence[int], trajectory: str | None = None,
               velocity_scale: float = 1.0, part_scale: Mapping[str, float] | None = None,
               velocity_curve: str | os.PathLike | None = None, part_factors: Mapping[str, float] | None = None,
               foot_lock: bool = False, variants: int = 1, seed: int = 0, fps: float | None = None,
               device: str = "cpu", lateral_cm: float = variants_.VARIANT_LATERAL_CM,
               factor_fraction: float = variants_.VARIANT_FACTOR_FRACTION, follow: bool = True,
               level: str | None = None) -> Synthesis:
    """Generate a dance through ``keyframes``.

    checkpoint: a .pt path, a loaded checkpoint dict, or a ``LoadedModel`` (``load_model``'s:
        its network is used as it is, so a caller that loaded it builds it once).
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
    foot_lock: pin planted feet and re-solve the legs (see ``keydance.synthesis.ik.foot_lock``).
    variants: K candidates; the first uses the controls as given, the others perturb them
        (lateral path offset up to ``lateral_cm``, factors times 1 +- ``factor_fraction`` per
        part and segment), seeded by ``seed``.
    follow: make each segment obey its velocity factors after the network (``keydance.synthesis.follow``);
        False keeps the network's own speeds.
    level: a control level (``keydance.synthesis.levels.LEVELS``): how the controls above are
        read; default: what the person gave decides (``levels.resolve_request``).
    Controls outside the training data's range issue ``controls.ControlWarning`` (also listed
    in ``Synthesis.warnings``); bad input raises ``KeydanceError``.
    """
    _check_variants(variants)
    net, skel, ck = load_model(checkpoint)
    net.to(device)
    keys = normalise_keyframes(keyframes, skel)
    key_frames = controls.key_frames_of(lengths, len(keys))
    lengths = [int(n) for n in lengths]
    stats = ck.get("data_stats", {})
    if fps is None:
        fps = next((k.motion.fps for k in keys if k.motion is not None), DEFAULT_FPS.get(skel.name, FALLBACK_FPS))

    key_facing = facing_angle(np.stack([k.pose for k in keys]), skel)
    c = _request_controls(net, keys, key_frames, lengths, skel, key_facing, trajectory, stats,
                          (part_factors, velocity_curve, velocity_scale, part_scale), level)
    messages = ranges.check_ranges(c.path if c.path_mode != "none" else None,
                                   c.factors if c.factor_mode != "none" else None, stats)
    raw, plans = _candidates(net, skel, keys, key_frames, key_facing, c, variants, seed, lateral_cm,
                             factor_fraction, device, follow)
    _require_finite(raw, "the network's output")
    rig, reference = rig_from_keyframes(keys, skel, key_frames, fps)
    candidates = [_post_process(raw_c, traj, fac, key_frames, skel, rig, reference, foot_lock, fps)
                  for raw_c, (traj, fac) in zip(raw, plans)]
    _require_finite([c.positions for c in candidates] + [c.motion.positions for c in candidates], "the dance")
    key_err = _keyframe_error(candidates, keys, key_frames, messages)
    return Synthesis(candidates=candidates, key_frames=key_frames, keyframes=keys, lengths=lengths, skeleton=skel,
                     fps=float(fps), trajectory_spec=c.spec, warnings=messages, keyframe_error=key_err,
                     variant_spread=_variant_spread(candidates), path_mode=c.path_mode, factor_mode=c.factor_mode)


def _skating(v: float) -> str:
    """A foot-skating figure (NaN where no foot is ever planted) for the summary."""
    return f"{v:.3f} cm/frame" if np.isfinite(v) else "none (no foot is planted)"


def _require_finite(arrays, what: str) -> None:
    """A dance with a NaN or infinite value is never returned (nor written): KeydanceError."""
    if not all(np.isfinite(a).all() for a in arrays):
        raise KeydanceError(f"{what} is not finite (NaN or infinite positions): the controls are beyond what the "
                            "model can follow; nothing was written")


def _target_factors(clip_factors: np.ndarray | None, stats: Mapping, T: int,
                    part_factors: Mapping[str, float] | None, velocity_curve: str | os.PathLike | None,
                    velocity_scale: float, part_scale: Mapping[str, float] | None) -> np.ndarray:
    """(T, 5) cm/frame: the clip's factors (else the training median), then the constant part
    factors, the velocity curve and the scales (see ``synthesize``)."""
    if clip_factors is not None:
        base = clip_factors
    else:
        median = np.asarray(stats.get("velocity_factor_median", np.ones(NUM_PARTS)), float)
        base = np.broadcast_to(median, (T, NUM_PARTS)).copy()
    for name, v in controls.check_parts(part_factors, "part factors", controls.FACTOR).items():
        base[:, PART_NAMES.index(name)] = v
    if velocity_curve is not None:
        base = controls.read_velocity_curve(velocity_curve, T, base)
    return controls.scale_factors(base, velocity_scale, part_scale)


def _generate(net, skel: Skeleton, keys: list[Keyframe], key_frames: np.ndarray, plans, device,
              follow: bool = True, path_mode: str = "exact", factor_mode: str = "curve") -> list[np.ndarray]:
    """Every segment of every candidate in one ``generate`` call; (T, J, 3) per candidate. The
    controls' forms (``keydance.synthesis.levels``) say what each segment reads of a plan: with
    no path, only the straight line between its keys' roots; with speeds, each part's mean."""
    import torch

    from keydance.synthesis.inference import Request, generate
    from keydance.synthesis.levels import straight_line

    reqs = []
    r = skel.root_index
    for traj, fac in plans:
        for i in range(len(keys) - 1):
            f0, f1 = int(key_frames[i]), int(key_frames[i + 1])
            seg = traj[f0:f1 + 1] if path_mode != "none" else straight_line(keys[i].pose[r], keys[i + 1].pose[r], f1 - f0)
            sf = fac[f0:f1 + 1]
            if factor_mode == "segment":
                sf = np.broadcast_to(sf[1:].mean(0), sf.shape).copy()
            reqs.append(Request(key1=keys[i].pose, key2=keys[i + 1].pose, trajectory=seg, factors=sf,
                                before=keys[i].before, path_mode=path_mode, factor_mode=factor_mode))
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


def _request_controls(net, keys: list[Keyframe], key_frames: np.ndarray, lengths: list[int], skel: Skeleton,
                      key_facing: np.ndarray, trajectory: str | None, stats: Mapping, factor_options: tuple,
                      level: str | None):
    """The request's controls resolved in one pass (``levels.resolve_request``): its path, target
    factors (``_target_factors``) and their forms; a ``level`` the network cannot serve refused."""
    if level is not None:
        check_serves(net, level)
    clip_path, clip_factors = clip_controls(keys, key_frames, lengths, skel)
    factors = _target_factors(clip_factors, stats, int(key_frames[-1]) + 1, *factor_options)
    return resolve_request(keys, key_frames, skel, key_facing, trajectory, clip_path, factors,
                           clip_factors is not None, factor_options, serves(net, "keys"), level)


def _candidates(net, skel: Skeleton, keys: list[Keyframe], key_frames: np.ndarray, key_facing: np.ndarray,
                c, variants: int, seed: int, lateral_cm: float, factor_fraction: float, device, follow: bool):
    """(the network's (T, J, 3) output per candidate, each candidate's (path, factors) plan). The
    first candidate has the controls as given; the others perturb them (``variants_.perturb``).
    Where the model chose the path or the speeds, the others vary its own choice (its root path
    followed roughly, its speeds per segment), so that the candidates differ."""
    rng = np.random.default_rng(seed)
    path, factors = c.path, c.factors
    first = _generate(net, skel, keys, key_frames, [(path, factors)], device, follow, c.path_mode, c.factor_mode)
    modes = (c.path_mode, c.factor_mode)
    if c.path_mode == "none":
        path, modes = first[0][:, skel.root_index], ("rough", modes[1])
    if c.factor_mode == "none":
        factors, modes = velocity_factors(velocities(first[0]), skel), (modes[0], "segment")
    plans = [(path, factors)] + [variants_.perturb(path, factors, key_frames, key_facing, rng, lateral_cm,
                                                   factor_fraction) for _ in range(variants - 1)]
    rest = _generate(net, skel, keys, key_frames, plans[1:], device, follow, *modes) if variants > 1 else []
    return first + rest, plans


def _check_variants(variants) -> None:
    if isinstance(variants, bool) or not isinstance(variants, (int, np.integer)) or variants < 1:
        raise KeydanceError(f"variants must be a whole number of at least 1, got {variants!r}")
    if variants > MAX_VARIANTS:
        raise KeydanceError(f"variants {variants} is more than {MAX_VARIANTS}; generate in several calls")


def _post_process(raw: np.ndarray, traj: np.ndarray, fac: np.ndarray, key_frames: np.ndarray, skel: Skeleton,
                  rig, reference: np.ndarray | None, lock: bool, fps: float) -> Candidate:
    """One candidate from the network's (T, J, 3) output: IK onto the rig (rotation skeletons),
    contact labels and foot skating, and with ``lock`` the feet pinned and the IK solved again."""
    # Lock after IK: the two-bone solve keeps the IK skeleton's bone lengths, so the second IK
    # reproduces the locked feet instead of moving them by the network's bone-length noise.
    motion, final = export_motion(raw, skel, rig, reference, fps)
    ik_err = None if rig is None else float(np.linalg.norm(final - raw, axis=-1).mean())
    contacts = foot_contacts(final, skel)
    before = float(foot_skating(final, contacts, skel))
    after = None
    if lock:
        motion, final = export_motion(ik.foot_lock(final, contacts, skel, key_frames), skel, rig, reference, fps)
        after = float(foot_skating(final, contacts, skel))
    return Candidate(positions=final, raw_positions=raw, trajectory=traj, target_factors=fac,
                     generated_factors=velocity_factors(velocities(final), skel), motion=motion, contacts=contacts,
                     foot_skating_before=before, foot_skating_after=after, ik_error=ik_err)


def _keyframe_error(candidates: list[Candidate], keys: list[Keyframe], key_frames: np.ndarray,
                    messages: list[str]) -> float:
    """The largest cm between a keyframe's pose and its exported frame; warns (and adds to
    ``messages``) above ``KEY_TOLERANCE``."""
    poses = np.stack([k.pose for k in keys])
    key_err = max(float(np.linalg.norm(c.positions[key_frames] - poses, axis=-1).max()) for c in candidates)
    if key_err > KEY_TOLERANCE:
        msg = (f"keyframes are reproduced only within {key_err:.2f} cm: the exported skeleton has the bone "
               f"lengths of keyframe {keys[0].label}, and other keyframes' clips differ from it")
        controls.warn(msg)
        messages.append(msg)
    return key_err


def _variant_spread(candidates: list[Candidate]) -> float | None:
    """Mean per-joint cm between candidates over all pairs; None for one candidate."""
    if len(candidates) < 2:
        return None
    d = [np.linalg.norm(a.positions - b.positions, axis=-1).mean()
         for i, a in enumerate(candidates) for b in candidates[i + 1:]]
    return float(np.mean(d))


def summary_lines(result: Synthesis) -> list[str]:
    """Human-readable facts about a result, one per line."""
    c0 = result.candidates[0]
    lines = [(f"{result.num_frames} frames at {result.fps:g} fps through {len(result.keyframes)} keyframes "
              f"(frames {', '.join(map(str, result.key_frames.tolist()))}), trajectory {result.trajectory_spec}")]
    gen = result.generated_factors[1:].mean(axis=0)
    tgt = result.target_factors[1:].mean(axis=0)
    lines.append("mean velocity factors target / generated (cm/frame): " + ", ".join(
        f"{p} {t:.2f}/{g:.2f}" for p, t, g in zip(PART_NAMES, tgt, gen)))
    root_err = np.linalg.norm(result.generated_trajectory - result.trajectory, axis=-1).mean()
    if result.path_mode == "none":
        lines.append("root path: predicted by the model from the keys")
    else:
        lines.append(f"root path: mean {root_err:.1f} cm from the target"
                     + (" (followed roughly: its height is the model's)" if result.path_mode == "rough" else ""))
    if result.factor_mode == "none":
        lines.append("velocity factors: chosen by the model (none given)")
    # How far the last generated frame of each segment was from the keyframe it arrives at.
    step = np.linalg.norm(np.diff(result.positions, axis=0), axis=-1).mean(axis=1)  # (T-1,) cm per joint
    arrive = step[result.key_frames[1:] - 1]
    typical = np.median(np.delete(step, result.key_frames[1:] - 1)) if len(step) > len(arrive) else 0.0
    lines.append("step onto each keyframe (mean per joint): " + ", ".join(f"{a:.1f}" for a in arrive)
                 + f" cm; typical step {typical:.1f} cm")
    if c0.foot_skating_after is not None:
        lines.append("foot skating (mean horizontal speed of contact-labelled feet): "
                     + "; ".join(f"{_skating(c.foot_skating_before)} -> {_skating(c.foot_skating_after)}"
                                 for c in result.candidates))
    else:
        lines.append(f"foot skating: {_skating(c0.foot_skating_before)}")
    if c0.ik_error is not None:
        lines.append(f"inverse kinematics onto the keyframes' skeleton moved joints by {c0.ik_error:.2f} cm on "
                     f"average; keyframes within {result.keyframe_error:.3f} cm")
    if result.variant_spread is not None:
        lines.append(f"{len(result.candidates)} variants differ by {result.variant_spread:.1f} cm per joint on "
                     f"average (pairwise)")
    return lines
