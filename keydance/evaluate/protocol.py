"""Evaluation protocol of SPEC section 7: test windows, metrics per length, tables.

Protocol. For every clip and every transition length N in (10, 50, 100, 150), keyframe k1 runs
over 0, 25, 50, ... while ``k1 + N + 1 < T`` (T = the clip's frames), and k2 = k1 + N. A method
is given the clip (its keyframe poses and, as controls, its own root trajectory and velocity
factors) and returns the global positions of frames k1..k2; ``keydance.evaluate.metrics`` scores them.
The transitions of one length are pooled over all clips, then LRP is their mean and AVF / ART
the shares under 1.0 cm/frame / 7.0 cm; the "avg" column is the plain mean over the lengths
(as in the paper's tables).

Which choices reproduce the independent scorer's figures (SPEC 7, interpolation on the three
``cyprus/authors-23joint`` clips: LRP 16.99 / 81.20 / 106.21 / 115.74, AVF 0.72 / 0.29 / 0.17 /
0.10, ART 1.0 at N = 10 / 50 / 100 / 150), measured with ``tests/test_interpolation_golden.py``:

- frames averaged: the N frames k1+1..k2 (keyframe k2 included, k1 not), as in the paper's sums.
  Averaging k1+1..k2-1 instead gives LRP 18.88 / 82.85 / 107.28 / 116.51 (11% off at N = 10).
- LRP: root-relative positions of the 23 non-root joints, each pose rotated into its own facing
  frame (facing from hips and shoulders, ``features.facing_angle``), the 69-vector's L2 norm.
- g_v: velocity factors of both motions from backward differences inside the window, so the
  first predicted frame's velocity is taken against keyframe k1; all N frames and 5 parts
  averaged. Dropping the first frame gives AVF 0.72 / 0.29 / 0.18 / 0.10, dropping the last
  0.73 / 0.29 / 0.18 / 0.10 (N = 100 off by 7%).
- pooling: all transitions of a length over the three clips (89 / 84 / 78 / 72 windows) before
  averaging. Averaging per clip first gives LRP 17.12 / 80.66 / 104.80 / 113.59 and
  AVF 0.72 / 0.26 / 0.15 / 0.08.
- interpolation: slerp of every joint's local rotation (root included), root on the true
  trajectory (see ``keydance.baselines.interpolation``).

With these choices the figures come out as 16.99 / 81.20 / 106.21 / 115.74 and
0.719 / 0.286 / 0.167 / 0.097, ART 1.0: all four LRPs to the printed two decimals.

A method plugs in as a ``PredictFn``: ``predict_fn(motion, requests) -> (B, N+1, J, 3)``, where
requests are (k1, N) pairs that all share one N, and the result holds global cm positions of
frames k1..k1+N in ``motion.skeleton.joints`` order. The interpolation baseline's is
``keydance.baselines.interpolation.predict``; a neural model wraps its sampler the same way.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write
from keydance.evaluate.metrics import DELTA_R, DELTA_V, aggregate, bone_lengths, concat, transition_metrics
from keydance.features import foot_contacts, velocities
from keydance.motion import Motion

log = logging.getLogger(__name__)

LENGTHS = (10, 50, 100, 150)
STRIDE = 25

#: predict_fn(motion, [(k1, N), ...] all with one N) -> (B, N+1, J, 3) global cm, frames k1..k1+N.
PredictFn = Callable[[Motion, Sequence[tuple[int, int]]], np.ndarray]


def window_starts(num_frames: int, length: int, stride: int = STRIDE) -> np.ndarray:
    """k1 = 0, stride, 2 stride, ... while k1 + length + 1 < num_frames."""
    return np.arange(0, max(num_frames - length - 1, 0), stride, dtype=int)


@dataclass
class _Clip:
    """Ground truth of one clip, computed once for all lengths and methods."""

    motion: Motion
    positions: np.ndarray  # (T, J, 3) cm, skeleton joint order
    contacts: np.ndarray  # (T, 4) 0/1, whole-clip labels (as in the features)
    bones: np.ndarray  # (n_bones,) cm, median over the clip


def _prepare(motion: Motion) -> _Clip:
    skel = motion.skeleton
    if skel is None:
        raise KeydanceError("cannot tell this clip's skeleton; load it with a skeleton name", motion.source)
    pos = motion.select(skel.joints)
    return _Clip(motion, pos, foot_contacts(pos, velocities(pos), skel),
                 np.median(bone_lengths(pos, skel), axis=0))


def evaluate_method(predict_fn: PredictFn, clips: Sequence[Motion], lengths: Sequence[int] = LENGTHS, *,
                    stride: int = STRIDE, batch_size: int = 256, keep_transitions: bool = False,
                    delta_v: float = DELTA_V, delta_r: float = DELTA_R) -> dict:
    """Score one method on clips at each transition length.

    Returns ``{"lengths": {N: metrics}, "average": metrics}`` where metrics is
    ``keydance.metrics.aggregate``'s dict (LRP, AVF, ART, mpjpe, foot_skate, foot_skate_gt,
    bone_error, key_error, g_v, g_r, count); "average" is the mean over lengths (count summed).
    With ``keep_transitions`` also ``"transitions": {N: {"clip": (n,), "k1": (n,), metric: (n,)}}``.
    """
    prepared = [c if isinstance(c, _Clip) else _prepare(c) for c in clips]
    per_length: dict[int, dict] = {}
    kept: dict[int, dict] = {}
    for n in map(int, lengths):
        parts, clip_ids, starts = [], [], []
        for ci, clip in enumerate(prepared):
            k1_all = window_starts(len(clip.positions), n, stride)
            for b0 in range(0, len(k1_all), batch_size):
                k1 = k1_all[b0 : b0 + batch_size]
                pred = np.asarray(predict_fn(clip.motion, [(int(k), n) for k in k1]), np.float64)
                frames = k1[:, None] + np.arange(n + 1)  # (B, N+1)
                gt = clip.positions[frames]
                if pred.shape != gt.shape:
                    raise KeydanceError(f"the method returned shape {pred.shape} for {len(k1)} transitions "
                                        f"of N={n}; expected {gt.shape}", clip.motion.source)
                parts.append(transition_metrics(pred, gt, clip.motion.skeleton,
                                                gt_contacts=clip.contacts[frames],
                                                reference_bone_lengths=clip.bones))
                clip_ids.append(np.full(len(k1), ci))
                starts.append(k1)
        pooled = concat(parts)
        per_length[n] = aggregate(pooled, delta_v, delta_r)
        log.info("N=%d: %d transitions, LRP %.2f, AVF %.3f, ART %.3f", n, per_length[n]["count"],
                 per_length[n]["LRP"], per_length[n]["AVF"], per_length[n]["ART"])
        if keep_transitions:
            kept[n] = {"clip": np.concatenate(clip_ids) if clip_ids else np.zeros(0, int),
                       "k1": np.concatenate(starts) if starts else np.zeros(0, int), **pooled}
    out: dict = {"lengths": per_length, "average": _average(per_length)}
    if keep_transitions:
        out["transitions"] = kept
    return out


def _average(per_length: Mapping[int, Mapping[str, float]]) -> dict[str, float]:
    if not per_length:
        return {}
    keys = next(iter(per_length.values())).keys()
    avg: dict = {}
    for k in keys:
        vals = [m[k] for m in per_length.values()]
        if k == "count":
            avg[k] = int(sum(vals))
        else:
            finite = [v for v in vals if not math.isnan(v)]
            avg[k] = float(np.mean(finite)) if finite else float("nan")
    return avg


def evaluate_methods(methods: Mapping[str, PredictFn], clips: Sequence[Motion],
                     lengths: Sequence[int] = LENGTHS, **kw) -> dict[str, dict]:
    """``evaluate_method`` for each named method on the same clips: {name: result}."""
    prepared = [_prepare(c) for c in clips]
    return {name: evaluate_method(fn, prepared, lengths, **kw) for name, fn in methods.items()}


# ----- reports -----

_FORMATS = {"LRP": ("LRP (cm)", "{:.2f}"), "AVF": ("AVF", "{:.2f}"), "ART": ("ART", "{:.2f}"),
            "mpjpe": ("Mean joint error (cm)", "{:.2f}"), "foot_skate": ("Foot skating (cm/frame)", "{:.3f}"),
            "foot_skate_gt": ("Foot skating of the ground truth (cm/frame)", "{:.3f}"),
            "bone_error": ("Bone-length error (cm)", "{:.3f}"),
            "key_error": ("Keyframe k2 error (cm)", "{:.2f}"),
            "g_v": ("g_v (cm/frame)", "{:.3f}"), "g_r": ("g_r (cm)", "{:.2f}")}
DEFAULT_TABLES = ("LRP", "AVF", "ART", "mpjpe", "foot_skate", "bone_error", "key_error")


def format_markdown(results: Mapping[str, Mapping], metrics: Sequence[str] = DEFAULT_TABLES) -> str:
    """One Markdown table per metric, rows = methods, columns = lengths and avg (the paper's
    layout). ``results`` is ``{method: evaluate_method(...)}``."""
    if not results:
        return ""
    lengths = list(next(iter(results.values()))["lengths"])
    blocks = []
    for metric in metrics:
        title, fmt = _FORMATS.get(metric, (metric, "{:.3f}"))
        lines = [f"| {title} | " + " | ".join(str(n) for n in lengths) + " | avg |",
                 "| --- |" + " --- |" * (len(lengths) + 1)]
        for name, res in results.items():
            cells = [res["lengths"][n][metric] for n in lengths] + [res["average"][metric]]
            text = ["-" if math.isnan(v) else fmt.format(v) for v in cells]
            lines.append(f"| {name} | " + " | ".join(text) + " |")
        blocks.append("\n".join(lines))
    counts = next(iter(results.values()))["lengths"]
    blocks.append("Transitions per length: " + ", ".join(f"N={n}: {counts[n]['count']}" for n in lengths))
    return "\n\n".join(blocks) + "\n"


def _plain(x):
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if math.isnan(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def to_json(results: Mapping, **extra) -> str:
    """JSON text of results (NaN as null), with any extra top-level fields (clips, protocol)."""
    return json.dumps(_plain({**extra, "results": results}), indent=2) + "\n"


def run_evaluation(paths: Sequence[str | os.PathLike], methods: Mapping[str, PredictFn] | None = None,
                   lengths: Sequence[int] = LENGTHS, *, skeleton=None, drop_joints: str | None = None,
                   stride: int = STRIDE, json_path: str | os.PathLike | None = None,
                   markdown_path: str | os.PathLike | None = None) -> dict:
    """Load every clip under ``paths``, score each method (default: the baselines) and optionally
    write the JSON and Markdown reports. Returns {"clips", "protocol", "results", "markdown"}."""
    from keydance.baselines import BASELINES
    from keydance.data.cache import find_clips
    from keydance.io import load_motion

    files = find_clips(list(paths))
    clips = [load_motion(f, skeleton=skeleton, drop_joints=drop_joints) for f in files]
    methods = dict(BASELINES) if methods is None else dict(methods)
    results = evaluate_methods(methods, clips, lengths, stride=stride)
    protocol = {"lengths": list(map(int, lengths)), "stride": stride, "delta_v": DELTA_V, "delta_r": DELTA_R}
    markdown = format_markdown(results)
    clip_names = [str(f) for f in files]
    if json_path is not None:
        with atomic_write(Path(json_path), "w") as fh:
            fh.write(to_json(results, clips=clip_names, protocol=protocol))
    if markdown_path is not None:
        with atomic_write(Path(markdown_path), "w") as fh:
            fh.write(markdown)
    return {"clips": clip_names, "protocol": protocol, "results": results, "markdown": markdown}
