"""One segment of a studio dance: one ``keydance.synthesize`` call with its two keys and its
own controls (the trajectory and the velocity curve handed over as CSV files), and its result."""

from __future__ import annotations

import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keydance.skeleton import NUM_PARTS, PART_NAMES


@dataclass
class SegmentResult:
    positions: list[np.ndarray]  # per candidate (N+1, J, 3)
    trajectories: list[np.ndarray]  # per candidate (N+1, 3) target root path
    target_factors: list[np.ndarray]  # per candidate (N+1, 5)
    keyframes: list  # the two keydance.synthesis.keyframes.Keyframe
    fps: float
    path_mode: str
    factor_mode: str
    spec: str
    warnings: list[str]
    ms: float


def run_segment(model, kwargs: dict) -> SegmentResult:
    """One ``synthesize`` call for one segment (the trajectory and the curve as CSV files in a
    temporary folder, removed after)."""
    from keydance.synthesis.controls import ControlWarning
    from keydance.synthesis.keyframes import clip_controls, normalise_keyframes
    from keydance.synthesis.pipeline import synthesize

    t0 = time.perf_counter()
    N = kwargs["lengths"][0]
    tmp = Path(tempfile.mkdtemp(prefix="keydance-studio-seg-"))
    try:
        traj_csv = curve_csv = None
        if kwargs["trajectory"] is not None:
            traj_csv = tmp / "trajectory.csv"
            rows = ["frame,x,y,z"] + [f"{f},{x:.4f},{y:.4f},{z:.4f}"
                                      for f, (x, y, z) in enumerate(kwargs["trajectory"])]
            traj_csv.write_text("\n".join(rows) + "\n")
        if kwargs["curve"] is not None:
            skel = model.skeleton
            keys = normalise_keyframes(kwargs["keyframes"], skel)
            _, base = clip_controls(keys, np.array([0, N]), [N], skel)
            if base is None:
                med = np.asarray(model.checkpoint.get("data_stats", {}).get("velocity_factor_median",
                                                                           np.ones(NUM_PARTS)), float)
                base = np.broadcast_to(med, (N + 1, NUM_PARTS))
            c = np.asarray(kwargs["curve"], float)
            mult = np.interp(np.arange(N + 1) / N, np.linspace(0, 1, len(c)), c)
            fac = np.asarray(base, float) * mult[:, None]
            curve_csv = tmp / "velocity.csv"
            rows = ["frame," + ",".join(PART_NAMES)] + [f"{f}," + ",".join(f"{v:.4f}" for v in fac[f])
                                                        for f in range(N + 1)]
            curve_csv.write_text("\n".join(rows) + "\n")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ControlWarning)
            result = synthesize(model, kwargs["keyframes"], kwargs["lengths"],
                                trajectory=None if traj_csv is None else str(traj_csv),
                                part_scale=kwargs["part_scale"],
                                velocity_curve=None if curve_csv is None else str(curve_csv),
                                variants=kwargs["variants"], seed=kwargs["seed"], follow=kwargs["follow"])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    msgs = list(dict.fromkeys([str(w.message).replace(str(tmp), "") for w in caught
                               if issubclass(w.category, ControlWarning)] + list(result.warnings)))
    return SegmentResult(positions=[c.positions for c in result.candidates],
                         trajectories=[c.trajectory for c in result.candidates],
                         target_factors=[c.target_factors for c in result.candidates],
                         keyframes=list(result.keyframes), fps=result.fps, path_mode=result.path_mode,
                         factor_mode=result.factor_mode, spec=result.trajectory_spec, warnings=msgs,
                         ms=(time.perf_counter() - t0) * 1000)
