"""Choosing motion matching's K on validation clips (``keydance.baselines.matching``): every K
scored with the evaluation protocol, the lowest mean LRP kept. The default K of the baseline was
chosen this way (docs/evaluation.md, "Motion matching")."""

from __future__ import annotations

import os
from collections.abc import Sequence

from keydance.baselines.matching import MotionMatching
from keydance.data.cache import split_clips
from keydance.evaluate.protocol import _prepare, evaluate_method
from keydance.io import load_motion
from keydance.motion import Motion
from keydance.skeleton import Skeleton


def choose_k(matcher: MotionMatching, clips: Sequence[Motion], ks: Sequence[int] = (1, 2, 4, 8, 16),
             lengths: Sequence[int] = (10, 50, 100), stride: int = 50, level: str = "recorded"):
    """Score each K on ``clips`` (validation clips: never the test clips) with
    ``keydance.evaluate.protocol.evaluate_method``; returns (the K of the lowest mean LRP over
    ``lengths``, {K: result}). LRP is root-relative in each motion's facing frame, so it does not
    depend on the level's root path; ART does."""
    prepared = [_prepare(c) for c in clips]
    results = {}
    keep = matcher.k
    try:
        for k in ks:
            matcher.k = int(k)
            results[int(k)] = evaluate_method(matcher.predict_fn(level), prepared, lengths, stride=stride)
    finally:
        matcher.k = keep
    best = min(results, key=lambda k: results[k]["average"]["LRP"])
    return best, results


def validation_clips(ck: dict, data_paths: Sequence[str | os.PathLike]) -> list[Motion]:
    """The checkpoint's validation clips (split "val") under ``data_paths``, loaded on its skeleton."""
    skel = Skeleton.from_dict(ck["skeleton"])
    return [load_motion(f, skeleton=skel) for f in split_clips(ck, data_paths, "val")]
