"""A project's stitched dance: the segments on one timeline, the JSON the page draws, and the
picked candidate exported (``Synthesis.save``: .bvh, .npz or .json)."""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keydance.skeleton import Skeleton
from keydance.studio.project import Project
from keydance.studio.segment import SegmentResult


@dataclass
class Dance:
    """A project's stitched dance."""

    candidates: list[np.ndarray]  # (T, J, 3) each
    trajectories: list[np.ndarray]  # (T, 3)
    target_factors: list[np.ndarray]  # (T, 5)
    key_frames: np.ndarray
    keyframes: list
    lengths: list[int]
    skeleton: Skeleton
    fps: float
    pick: int
    segments: list[dict]
    warnings: list[str]
    ms: float

    def to_json(self) -> dict:
        from keydance.kinematics import velocities, velocity_factors

        pick = self.candidates[self.pick]
        gen = velocity_factors(velocities(pick), self.skeleton)
        gen[0] = gen[1]
        return {"frames": int(len(pick)), "fps": self.fps, "skeleton": self.skeleton.name,
                "key_frames": self.key_frames.tolist(), "pick": self.pick,
                "candidates": [np.round(c.reshape(len(c), -1), 1).tolist() for c in self.candidates],
                "trajectory": np.round(self.trajectories[self.pick], 1).tolist(),
                "target_factors": np.round(self.target_factors[self.pick], 2).tolist(),
                "generated_factors": np.round(gen, 2).tolist(),
                "segments": self.segments, "warnings": self.warnings, "ms": round(self.ms, 1),
                "generated": sum(1 for s in self.segments if not s["cached"]),
                "reused": sum(1 for s in self.segments if s["cached"])}

    def synthesis(self):
        """The dance as a ``keydance.synthesis.pipeline.Synthesis`` (what ``save`` writes), the
        picked candidate first."""
        from keydance.kinematics import foot_contacts, velocities, velocity_factors
        from keydance.synthesis.export import export_motion, rig_from_keyframes
        from keydance.synthesis.pipeline import Candidate, Synthesis

        skel = self.skeleton
        rig, reference = rig_from_keyframes(self.keyframes, skel, self.key_frames, self.fps)
        order = [self.pick] + [k for k in range(len(self.candidates)) if k != self.pick]
        cands = []
        for k in order:
            motion, final = export_motion(self.candidates[k], skel, rig, reference, self.fps)
            cands.append(Candidate(positions=final, raw_positions=self.candidates[k],
                                   trajectory=self.trajectories[k], target_factors=self.target_factors[k],
                                   generated_factors=velocity_factors(velocities(final), skel), motion=motion,
                                   contacts=foot_contacts(final, skel), foot_skating_before=float("nan"),
                                   foot_skating_after=None, ik_error=None))
        return Synthesis(candidates=cands, key_frames=self.key_frames, keyframes=self.keyframes,
                         lengths=self.lengths, skeleton=skel, fps=self.fps, trajectory_spec="studio",
                         warnings=list(self.warnings))


def stitch(project: Project, model, times, results: list[SegmentResult], cached, modes, ms) -> Dance:
    """The segments' results on one timeline (each segment after the first without its first
    frame, the previous segment's last), with each segment's report and the warnings."""
    K = project.variants
    cands, trajs, facs = [], [], []
    for c in range(K):
        cands.append(np.concatenate([results[0].positions[c]] + [r.positions[c][1:] for r in results[1:]]))
        trajs.append(np.concatenate([results[0].trajectories[c]] + [r.trajectories[c][1:] for r in results[1:]]))
        facs.append(np.concatenate([results[0].target_factors[c]] + [r.target_factors[c][1:] for r in results[1:]]))
    keyframes = [r.keyframes[0] for r in results] + [results[-1].keyframes[1]]
    segments = [{"index": i, "cached": bool(cached[i]), "ms": round(r.ms, 1), "path": modes[i],
                 "path_mode": r.path_mode, "factor_mode": r.factor_mode, "warnings": r.warnings}
                for i, r in enumerate(results)]
    msgs = list(dict.fromkeys(f"segment {i + 1}: {w}" for i, r in enumerate(results) for w in r.warnings))
    return Dance(candidates=cands, trajectories=trajs, target_factors=facs, key_frames=times.astype(int),
                 keyframes=keyframes, lengths=np.diff(times).astype(int).tolist(), skeleton=model.skeleton,
                 fps=results[0].fps, pick=project.pick, segments=segments, warnings=msgs, ms=ms)


def save_dance(dance: Dance, fmt: str) -> tuple[bytes, str]:
    """The dance's picked candidate as ``fmt`` (bvh, npz or json) bytes, and a file name (written
    to a temporary folder, removed after)."""
    tmp = Path(tempfile.mkdtemp(prefix="keydance-studio-export-"))
    try:
        path = dance.synthesis().save(tmp / f"dance.{fmt}")
        return path.read_bytes(), f"dance.{fmt}"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
