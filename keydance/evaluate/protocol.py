"""Evaluation protocol of SPEC section 7: test windows, metrics per length, and the methods scored.

For every clip and every transition length N in ``LENGTHS``, keyframe k1 runs over 0, ``STRIDE``,
2 ``STRIDE``, ... while ``k1 + N + 1 < T`` (T = the clip's frames), and k2 = k1 + N. A method is
given the clip (its keyframe poses and, as controls, its own root trajectory and velocity
factors) and returns the global positions of frames k1..k2; ``keydance.metrics`` scores
them. The transitions of one length are pooled over all clips, then LRP is their mean and AVF /
ART the shares under ``DELTA_V`` cm/frame / ``DELTA_R`` cm; the "avg" column is the plain mean
over the lengths (as in the paper's tables). Why these choices: docs/evaluation.md.

A method plugs in as a ``PredictFn``: ``predict_fn(motion, requests) -> (B, N+1, J, 3)``, where
requests are (k1, N) pairs that all share one N, and the result holds global cm positions of
frames k1..k1+N in ``motion.skeleton.joints`` order. ``predict_fn_for`` makes one from a method
name (``METHODS``); ``evaluate_checkpoints`` scores trained checkpoints beside the baselines.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keydance.data.cache import clip_stem, split_clips, split_stems  # noqa: F401 - split_clips: this module's API
from keydance.errors import KeydanceError
from keydance.evaluate import DEFAULT_METHODS, FOLLOW_CHOICES, LENGTHS, METHODS, SPLITS, STRIDE
from keydance.metrics import DELTA_R, DELTA_V, aggregate, concat, transition_metrics
from keydance.evaluate.report import format_markdown, save_report
from keydance.kinematics import foot_contacts, median_bone_lengths
from keydance.motion import Motion
from keydance.synthesis.controls import MAX_LENGTH, MIN_LENGTH
from keydance.synthesis.levels import DEFAULT_LEVEL, check_level, check_serves

log = logging.getLogger(__name__)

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
    contacts: np.ndarray  # (T, 4) 0/1, whole-clip labels (the features' rule)
    bones: np.ndarray  # (n_bones,) cm, median over the clip


def _prepare(motion: Motion) -> _Clip:
    skel = motion.skeleton
    if skel is None:
        raise KeydanceError("cannot tell this clip's skeleton; load it with a skeleton name", motion.source)
    pos = motion.select(skel.joints)
    return _Clip(motion, pos, foot_contacts(pos, skel), median_bone_lengths(pos, skel))


def evaluate_method(predict_fn: PredictFn, clips: Sequence[Motion], lengths: Sequence[int] = LENGTHS, *,
                    stride: int = STRIDE, batch_size: int = 256, keep_transitions: bool = False,
                    delta_v: float = DELTA_V, delta_r: float = DELTA_R, groups: Sequence[str] | None = None) -> dict:
    """Score one method on clips at each transition length.

    Returns ``{"lengths": {N: metrics}, "average": metrics}`` where metrics is
    ``keydance.metrics.aggregate``'s dict (LRP, AVF, ART, mpjpe, foot_skate, foot_skate_gt,
    bone_error, key_error, g_v, g_r, count); "average" is the mean over lengths (count summed).
    With ``keep_transitions`` also ``"transitions": {N: {"clip": (n,), "k1": (n,), metric: (n,)}}``.
    ``groups`` (a label per clip) adds ``"groups": {label: {"lengths", "average"}}``, the same
    metrics pooled over that group's transitions.
    """
    prepared = [c if isinstance(c, _Clip) else _prepare(c) for c in clips]
    per_length: dict[int, dict] = {}
    kept: dict[int, dict] = {}
    by_group: dict[str, dict[int, dict]] = {g: {} for g in sorted(set(groups or []))}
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
        ids = np.concatenate(clip_ids) if clip_ids else np.zeros(0, int)
        for g in by_group:
            mask = np.isin(ids, [i for i, label in enumerate(groups) if label == g])
            by_group[g][n] = aggregate({k: v[mask] for k, v in pooled.items()}, delta_v, delta_r)
        log.info("N=%d: %d transitions, LRP %.2f, AVF %.3f, ART %.3f", n, per_length[n]["count"],
                 per_length[n]["LRP"], per_length[n]["AVF"], per_length[n]["ART"])
        if keep_transitions:
            kept[n] = {"clip": np.concatenate(clip_ids) if clip_ids else np.zeros(0, int),
                       "k1": np.concatenate(starts) if starts else np.zeros(0, int), **pooled}
    out: dict = {"lengths": per_length, "average": _average(per_length)}
    if by_group:
        out["groups"] = {g: {"lengths": pl, "average": _average(pl)} for g, pl in by_group.items()}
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


# ----- methods by name, and whole runs -----

def predict_fn_for(method: str, checkpoint: str | os.PathLike | None = None, follow: bool = True,
                   level: str = DEFAULT_LEVEL, data: Sequence[str | os.PathLike] | None = None):
    """(predict_fn, skeleton or None) for a name of ``METHODS`` given the controls of ``level``:
    the interpolation baseline (with the velocity-factor following step for
    ``interpolation+follow``), motion matching over the training clips of ``checkpoint`` found
    in ``data`` (default: the folders the checkpoint trained from), or the model / RMI of
    ``checkpoint`` (``follow``: the model's following step; the skeleton is the checkpoint's).
    A level the method cannot serve is refused."""
    check_level(level)
    if method in ("interpolation", "interpolation+follow"):
        from keydance.baselines.interpolation import predict_at

        if method == "interpolation+follow":
            if level != DEFAULT_LEVEL:
                raise KeydanceError("interpolation+follow serves only the recorded control level")
            from keydance.synthesis.follow import following

            return following(predict_at(level), None), None
        return predict_at(level), None
    if checkpoint is None:
        raise KeydanceError(f"--method {method} needs --checkpoint")
    from keydance.checkpoint import build_model, load_checkpoint

    ck = load_checkpoint(checkpoint)
    if method == "matching":
        from keydance.baselines.matching import MotionMatching

        mm = MotionMatching.from_checkpoint(ck, [str(d) for d in (data or ck.get("data") or [])])
        return mm.predict_fn(level), mm.skeleton
    if method == "rmi":
        from keydance.baselines.rmi import predict_fn_from_checkpoint

        if level != DEFAULT_LEVEL:
            raise KeydanceError("an RMI checkpoint serves only the recorded control level", checkpoint)
        return predict_fn_from_checkpoint(ck)
    from keydance.synthesis.inference import model_predict_fn

    net, _, skel = build_model(ck)
    check_serves(net, level, checkpoint)
    return model_predict_fn(net, skel, follow=follow, level=level), skel


def _checkpoint_labels(paths: Sequence[str | os.PathLike]) -> list[str]:
    """A row label per checkpoint: the run folder of ``.../RUN/checkpoint-*.pt``, else the file's
    stem; where two would share one (a run's checkpoint-best and checkpoint-last), "RUN/STEM",
    then the whole path. The same file twice is an error, never a row silently lost."""
    ps = [Path(p) for p in paths]
    short = [p.parent.name if p.stem.startswith("checkpoint") else p.stem for p in ps]
    longer = [f"{p.parent.name}/{p.stem}" for p in ps]
    labels = [s if short.count(s) == 1 else lg if longer.count(lg) == 1 else str(p)
              for s, lg, p in zip(short, longer, paths)]
    for i, label in enumerate(labels):
        if label in labels[:i]:
            raise KeydanceError("checkpoint given twice", paths[i])
    return labels


def _checkpoint_rows(checkpoints: Sequence[str | os.PathLike], follow: str, split: str,
                     levels: Sequence[str] = (DEFAULT_LEVEL,)):
    """({row label: predict_fn}, their common skeleton or None, the stems of the clips every
    checkpoint assigned to ``split`` ("test" or "val"), or None for ``split="all"``). With
    ``levels`` other than the recorded one alone, every row is given each level's controls and
    its label ends in " @ LEVEL"; a level a checkpoint cannot serve is refused."""
    rows: dict[str, PredictFn] = {}
    skeleton = kept = None
    for path, label in zip(checkpoints, _checkpoint_labels(checkpoints)):
        from keydance.checkpoint import build_model, load_checkpoint
        from keydance.synthesis.inference import model_predict_fn

        ck = load_checkpoint(path)
        if ck["config"].get("kind") == "rmi":
            from keydance.baselines.rmi import predict_fn_from_checkpoint

            if any(lv != DEFAULT_LEVEL for lv in levels):
                raise KeydanceError("an RMI checkpoint serves only the recorded control level", path)
            fn, skel = predict_fn_from_checkpoint(ck)
            rows[f"RMI ({label})"] = fn  # the baseline as published
            if follow == "both":
                from keydance.synthesis.follow import following

                rows[f"RMI ({label}) + follow"] = following(fn, skel)
        else:
            net, _, skel = build_model(ck)
            for level in levels:
                check_serves(net, level, path)
                at = level_suffix(level, levels)
                if follow in ("off", "both"):
                    rows[f"{label} (network only){at}"] = model_predict_fn(net, skel, follow=False, level=level)
                if follow in ("on", "both"):
                    rows[f"{label}{at}"] = model_predict_fn(net, skel, follow=True, level=level)
        if skeleton is not None and skel.name != skeleton.name:
            raise KeydanceError("checkpoints of different skeletons", path)
        skeleton = skel
        if split != "all":
            stems = split_stems(ck, split)
            kept = stems if kept is None else kept & stems
    return rows, skeleton, kept


def level_suffix(level: str, levels: Sequence[str]) -> str:
    """A row label's " @ LEVEL", or nothing where the run scores the recorded level alone."""
    return "" if tuple(levels) == (DEFAULT_LEVEL,) else f" @ {level}"


def clip_groups(files: Sequence[Path], pattern: str) -> list[str]:
    """Each clip's group under ``--group-by``: the pattern's first group (or whole match) in the
    clip's name; a clip it does not match is an error, never silently pooled elsewhere."""
    try:
        rx = re.compile(pattern)
    except re.error as err:
        raise KeydanceError(f"--group-by is not a regular expression ({err})") from None
    out = []
    for f in files:
        m = rx.search(clip_stem(f))
        if m is None:
            raise KeydanceError(f"--group-by {pattern!r} does not match this clip's name", f)
        out.append(m.group(1) if m.groups() else m.group(0))
    return out


def _score_files(files: Sequence[Path], methods: Mapping[str, PredictFn], lengths: Sequence[int], stride: int,
                 protocol: dict, group_by: str | None = None, **load) -> dict:
    """Load the clips (``load``: load_motion's skeleton, drop_joints), score every method: a run.
    With ``group_by`` every method also gets a row per group of clips, "NAME [GROUP]"."""
    from keydance.io import load_motion

    groups = clip_groups(files, group_by) if group_by else None
    clips = [load_motion(f, **load) for f in files]
    longest = max((c.num_frames for c in clips), default=0)
    for n in lengths:
        if len(window_starts(longest, int(n), stride)) == 0:
            raise KeydanceError(f"--lengths {n}: no transition of {n} frames fits in the {len(clips)} clip(s) given "
                                f"(the longest has {longest} frames; a transition needs {int(n) + 2})")
    scored = evaluate_methods(methods, clips, lengths, stride=stride, groups=groups)
    results = {}
    for name, res in scored.items():
        results[name] = {k: v for k, v in res.items() if k != "groups"}
        for g, gres in res.get("groups", {}).items():
            results[f"{name} [{g}]"] = gres
    return {"clips": [str(f) for f in files], "protocol": protocol, "results": results,
            "markdown": format_markdown(results)}


def evaluate_checkpoints(data: Sequence[str | os.PathLike], checkpoints: Sequence[str | os.PathLike] = (),
                         methods: Sequence[str] = DEFAULT_METHODS, lengths: Sequence[int] = LENGTHS, *,
                         stride: int = STRIDE, split: str = "test", follow: str = "on",
                         group_by: str | None = None, controls: Sequence[str] = (DEFAULT_LEVEL,),
                         matching_k: int | None = None) -> dict:
    """Score checkpoints and the interpolation baselines on the clips under ``data``.

    Rows: "Interpolation" and "Interpolation + follow" where ``methods`` names them, then per
    checkpoint (labelled by its run folder) the model with the following step ("LABEL",
    ``follow="on"``), without it ("LABEL (network only)", ``"off"``) or both; an RMI checkpoint
    gives "RMI (LABEL)", and with ``"both"`` also "RMI (LABEL) + follow". ``split="test"`` keeps
    only the clips every checkpoint held out for testing, ``"val"`` its validation clips (where
    checkpoints and recipes are chosen), ``"all"`` every clip. Returns the run
    ``{"clips", "protocol": {lengths, stride, split}, "results", "markdown"}``. ``group_by`` (a
    regular expression on clip names) adds a row per group beside each overall row.

    ``controls``: the control levels (``keydance.synthesis.levels``) every row is given, each
    row once per level, labelled "ROW @ LEVEL" unless the level is the recorded one alone.
    ``matching`` (a method) is motion matching over the first checkpoint's training clips, found
    in ``data`` (``keydance.baselines.matching``; ``matching_k`` its K, else the default).
    """
    for level in controls:
        check_level(level)
    if not controls:
        raise KeydanceError("--controls names no level")
    check_protocol(lengths, stride)
    for name in methods:
        if name not in METHODS:
            raise KeydanceError(f"unknown method {name!r}; choose {', '.join(METHODS)}")
    if follow not in FOLLOW_CHOICES:
        raise KeydanceError(f"follow must be one of {', '.join(FOLLOW_CHOICES)}, got {follow!r}")
    if split not in SPLITS:
        raise KeydanceError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    rows, skeleton, kept = _checkpoint_rows(checkpoints, follow, split, controls)
    rows = _baseline_rows(methods, checkpoints, data, controls, matching_k) | rows
    if not rows:
        raise KeydanceError("nothing to evaluate: give --checkpoint and/or --methods interpolation")
    from keydance.data.cache import find_clips

    files = find_clips(list(data))
    if kept is not None:
        files = [f for f in files if clip_stem(f) in kept]
        if not files:
            which = "test" if split == "test" else "validation"
            raise KeydanceError(f"none of the checkpoint's {which} clips is in --data (use --split all)")
    protocol = {"lengths": list(lengths), "stride": stride, "split": split, "group_by": group_by,
                "controls": list(controls)}
    return _score_files(files, rows, lengths, stride, protocol, group_by, skeleton=skeleton)


def _baseline_rows(methods: Sequence[str], checkpoints, data, controls: Sequence[str],
                   matching_k: int | None) -> dict[str, PredictFn]:
    """The rows of the baselines ``methods`` names, interpolation first, at every level."""
    rows: dict[str, PredictFn] = {}
    if "interpolation" in methods:
        from keydance.baselines.interpolation import predict_at

        rows |= {f"Interpolation{level_suffix(lv, controls)}": predict_at(lv) for lv in controls}
    if "interpolation+follow" in methods:
        rows["Interpolation + follow"] = predict_fn_for("interpolation+follow")[0]
    if "matching" in methods:
        if not checkpoints:
            raise KeydanceError("--methods matching needs --checkpoint (its training clips are the database)")
        from keydance.baselines.matching import MotionMatching
        from keydance.checkpoint import load_checkpoint

        mm = MotionMatching.from_checkpoint(load_checkpoint(checkpoints[0]), [str(d) for d in data],
                                            **({} if matching_k is None else {"k": matching_k}))
        rows |= {f"Motion matching{level_suffix(lv, controls)}": mm.predict_fn(lv) for lv in controls}
    return rows


def check_protocol(lengths: Sequence[int], stride: int) -> None:
    """Refuse lengths and strides no transition can be cut with."""
    if stride < 1:
        raise KeydanceError(f"--stride must be at least 1, got {stride}")
    if not lengths:
        raise KeydanceError("--lengths names no length")
    for n in lengths:
        if not MIN_LENGTH <= n <= MAX_LENGTH:
            raise KeydanceError(f"--lengths {n}: a transition is {MIN_LENGTH} to {MAX_LENGTH} frames")


def run_evaluation(paths: Sequence[str | os.PathLike], methods: Mapping[str, PredictFn] | None = None,
                   lengths: Sequence[int] = LENGTHS, *, skeleton=None, drop_joints: str | None = None,
                   stride: int = STRIDE, json_path: str | os.PathLike | None = None,
                   markdown_path: str | os.PathLike | None = None) -> dict:
    """Load every clip under ``paths``, score each method (default: the baselines) and optionally
    write the JSON and Markdown reports. Returns {"clips", "protocol", "results", "markdown"}."""
    from keydance.baselines import BASELINES
    from keydance.data.cache import find_clips

    files = find_clips(list(paths))
    methods = dict(BASELINES) if methods is None else dict(methods)
    protocol = {"lengths": list(map(int, lengths)), "stride": stride, "delta_v": DELTA_V, "delta_r": DELTA_R}
    run = _score_files(files, methods, lengths, stride, protocol, skeleton=skeleton, drop_joints=drop_joints)
    save_report(run, json_path=json_path, markdown_path=markdown_path)
    return run
