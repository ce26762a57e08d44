"""The studio's work, without the web: the segment cache, and a project turned into a dance.

A project's dance is generated one segment at a time, each segment one
``keydance.synthesize`` call with its two keys and its own controls (a trajectory CSV, the
part scales, a velocity-curve CSV, the variants), and the segments are stitched on one
timeline. A segment is generated again only when what it depends on changed: its cache key is a
digest of the checkpoint, both keys (clip, frame, mirror and the pose and the frame before it:
a key's velocity comes from its clip's previous frame, so a chained segment depends on the
previous key's "before" frame), its length, the resolved controls (the trajectory it is handed,
point by point, the speeds and the curve), the variants, the seed and the following step.

The "keys" path is a cubic Hermite spline through the keys' roots with Catmull-Rom tangents in
frame time, so a key's move changes the paths of the two segments on either side of it and of
their neighbours, and no others (``keydance.synthesis.paths.spline_path``, a natural spline, moves
everywhere when one key moves, which would regenerate every segment).

The parts it is built from: ``keydance.studio.clips`` (the clips and uploads, and the guards that
keep reads under the folders named on the command line), ``keydance.studio.checkpoints``,
``keydance.studio.paths`` (mirrored poses, the "keys" and drawn paths),
``keydance.studio.segment`` (one segment's ``synthesize`` call) and ``keydance.studio.dance``
(the stitched dance, its JSON and its export). Their names are importable from here too.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from keydance.motion import Motion
from keydance.skeleton import Skeleton
from keydance.studio.checkpoints import CheckpointEntry, Checkpoints, skeleton_info
from keydance.studio.clips import (CLIP_SUFFIXES, DEFAULT_MAX_UPLOAD, MAX_UPLOADS, SCAN_DEPTH, SCAN_LIMIT,
                                   ClipEntry, Clips, is_clip_path)
from keydance.studio.dance import Dance, save_dance, stitch
from keydance.studio.errors import Cancelled, StudioError
from keydance.studio.hosts import os_is_loopback
from keydance.studio.paths import drawn_path, hermite_path, mirror_pose
from keydance.studio.project import Key, Project, check_project
from keydance.studio.segment import SegmentResult, run_segment

__all__ = ["CACHE_SEGMENTS", "CLIP_SUFFIXES", "DEFAULT_MAX_UPLOAD", "MAX_UPLOADS", "SCAN_DEPTH", "SCAN_LIMIT",
           "Cancelled", "CheckpointEntry", "Checkpoints", "ClipEntry", "Clips", "Dance", "Engine", "ResolvedKey",
           "SegmentResult", "StudioError", "drawn_path", "hermite_path", "is_clip_path", "mirror_pose",
           "os_is_loopback", "run_segment", "skeleton_info"]

log = logging.getLogger(__name__)

#: Segments kept in the cache (least recently used dropped first).
CACHE_SEGMENTS = 512


@dataclass
class ResolvedKey:
    source: tuple  # (Motion, frame): what synthesize is handed
    pose: np.ndarray  # (J, 3) checkpoint skeleton order
    clip: str | None  # the clip id when it comes straight from an open clip (not mirrored)
    frame: int
    digest: str


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(np.ascontiguousarray(p, np.float64).tobytes())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"|")
    return h.hexdigest()


class Engine:
    """Clips, checkpoints and the segment cache, shared by every page the server serves."""

    def __init__(self, clips: Clips, checkpoints: Checkpoints, cache_segments: int = CACHE_SEGMENTS):
        self.clips = clips
        self.checkpoints = checkpoints
        self.cache: OrderedDict[str, SegmentResult] = OrderedDict()
        self.cache_segments = cache_segments
        self.cache_lock = threading.Lock()
        self.generate_lock = threading.Lock()  # one network call at a time (2 cores; the model is shared)
        self.stats = {"generated": 0, "reused": 0}

    # ------------------------------------------------------------------ keys
    def resolve_key(self, i: int, key: Key, skel: Skeleton) -> ResolvedKey:
        J = skel.num_joints
        entry = None
        if key.clip is not None:
            try:
                entry = self.clips.get(key.clip)
            except StudioError as err:
                if key.pose is None or err.status == 403:
                    raise StudioError(f"key {i + 1}: {err.message}", err.status) from None
        if entry is not None:
            motion = entry.motion
            missing = [n for n in skel.joints if n not in motion.joints]
            if missing:
                raise StudioError(f"key {i + 1}: clip {entry.name!r} lacks joint(s) {', '.join(missing[:4])} of "
                                  f"skeleton {skel.name!r}")
            if not 0 <= key.frame < motion.num_frames:
                raise StudioError(f"key {i + 1}: frame {key.frame} is outside clip {entry.name!r}'s frames "
                                  f"0..{motion.num_frames - 1}")
            pos = entry.positions(skel.joints)
            pose = pos[key.frame]
            before = pos[key.frame - 1] if key.frame > 0 else None
            if not key.mirror:
                return ResolvedKey((motion, key.frame), pose, entry.id, key.frame,
                                   _digest("clip", entry.id, key.frame, pose, before if before is not None else "-"))
            fps = motion.fps
        else:
            pose = np.asarray(key.pose, float)
            if pose.shape != (J, 3):
                raise StudioError(f"key {i + 1}: its pose has {len(pose)} joints; skeleton {skel.name!r} has {J}")
            before = None if key.before is None else np.asarray(key.before, float)
            from keydance.synthesis.pipeline import DEFAULT_FPS, FALLBACK_FPS

            fps = DEFAULT_FPS.get(skel.name, FALLBACK_FPS)
        if key.mirror:
            before = None if before is None else mirror_pose(before, skel, plane_of=pose)
            pose = mirror_pose(pose, skel)
        frames = [pose] if before is None else [before, pose]
        m = Motion.from_positions(np.stack(frames), skel.joints, skel.parents, fps, skeleton=skel,
                                  source=f"{key.clip or 'pose'}@{key.frame}{' mirrored' if key.mirror else ''}")
        return ResolvedKey((m, len(frames) - 1), pose, None, key.frame,
                           _digest("pose", pose, before if before is not None else "none"))

    # ------------------------------------------------------------------ segments
    def _segment_plan(self, i: int, project: Project, keys: list[ResolvedKey], times: np.ndarray, model) -> tuple:
        """(cache key, synthesize keyword arguments, path mode name) of segment i."""
        from keydance.synthesis.levels import serves

        a, b = keys[i], keys[i + 1]
        seg = project.keys[i].segment
        N = int(times[i + 1] - times[i])
        skel = model.skeleton
        r = skel.root_index
        one_clip = a.clip is not None and a.clip == b.clip and b.frame > a.frame
        mode = seg.path
        if mode == "auto":
            mode = "clip" if one_clip else ("predicted" if serves(model.net, "keys") else "keys")
        if mode == "clip" and not one_clip:
            raise StudioError(f"segment {i + 1}: the clip's own path needs both keys from one clip, in increasing "
                              "frame order and not mirrored")
        if mode == "predicted" and not serves(model.net, "keys"):
            raise StudioError(f"segment {i + 1}: checkpoint {project.checkpoint!r} cannot predict the path "
                              "(it was not trained with every control optional); follow the keys or draw it")
        src_a, src_b = a.source, b.source
        trajectory = None
        if mode == "predicted" and one_clip:
            # one clip would hand the model the clip's path: give it the two poses alone
            src_a, src_b = self._alone(a, skel), self._alone(b, skel)
        if mode == "keys":
            roots = np.stack([k.pose[r] for k in keys])
            trajectory = hermite_path(roots, times, i)
        elif mode == "drawn":
            trajectory = drawn_path(a.pose[r], b.pose[r], seg.points, N)
        speeds = {p: float(v) for p, v in seg.speeds.items() if abs(v - 1.0) > 1e-9}
        curve = None if seg.curve is None or all(abs(c - 1.0) < 1e-9 for c in seg.curve) else list(seg.curve)
        key = _digest("segment", project.checkpoint, a.digest, b.digest, N, mode,
                      np.round(trajectory, 3) if trajectory is not None else "none",
                      sorted(speeds.items()), curve, project.variants, project.seed, project.follow)
        kwargs = dict(keyframes=[src_a, src_b], lengths=[N], trajectory=trajectory, part_scale=speeds or None,
                      curve=curve, variants=project.variants, seed=project.seed, follow=project.follow)
        return key, kwargs, mode

    @staticmethod
    def _alone(k: ResolvedKey, skel: Skeleton) -> tuple:
        m, f = k.source
        pos = m.select(skel.joints)
        frames = [pos[f]] if f == 0 else [pos[f - 1], pos[f]]
        alone = Motion.from_positions(np.stack(frames), skel.joints, skel.parents, m.fps, skeleton=skel)
        return alone, len(frames) - 1

    def _run_segment(self, model, kwargs: dict) -> SegmentResult:
        """One ``synthesize`` call for one segment (``keydance.studio.segment.run_segment``)."""
        return run_segment(model, kwargs)

    def _cached(self, key: str) -> SegmentResult | None:
        with self.cache_lock:
            hit = self.cache.get(key)
            if hit is not None:
                self.cache.move_to_end(key)
            return hit

    def _store(self, key: str, result: SegmentResult) -> None:
        with self.cache_lock:
            self.cache[key] = result
            self.cache.move_to_end(key)
            while len(self.cache) > self.cache_segments:
                self.cache.popitem(last=False)

    def plan(self, project: Project):
        """(model, keys, times, [(cache key, kwargs, mode)]) of a checked project."""
        project = check_project(project)
        model = self.checkpoints.get(project.checkpoint)
        skel = model.skeleton
        keys = [self.resolve_key(i, k, skel) for i, k in enumerate(project.keys)]
        times = np.array([k.time for k in project.keys])
        plans = [self._segment_plan(i, project, keys, times, model) for i in range(len(keys) - 1)]
        return project, model, keys, times, plans

    def pending(self, project: Project) -> tuple[int, int]:
        """(segments to generate, segments in the cache) of a project."""
        _, _, _, _, plans = self.plan(project)
        hits = sum(1 for key, _, _ in plans if self._cached(key) is not None)
        return len(plans) - hits, hits

    def dance(self, project: Project, progress: Callable[[int, int, int], None] | None = None,
              cancelled: Callable[[], bool] | None = None) -> Dance:
        """The project's dance: cached segments reused, the others generated one by one
        (``progress(done, total, reused)`` after each; ``cancelled()`` checked before each)."""
        t0 = time.perf_counter()
        project, model, keys, times, plans = self.plan(project)
        results: list[SegmentResult | None] = []
        cached_flags = []
        for key, _, _ in plans:
            hit = self._cached(key)
            results.append(hit)
            cached_flags.append(hit is not None)
        total, reused = len(plans), sum(cached_flags)
        done = reused
        if progress:
            progress(done, total, reused)
        for i, (key, kwargs, mode) in enumerate(plans):
            if results[i] is not None:
                continue
            if cancelled is not None and cancelled():
                raise Cancelled()
            with self.generate_lock:
                hit = self._cached(key)  # another page may have made it meanwhile
                if hit is None:
                    hit = self._run_segment(model, kwargs)
                    self._store(key, hit)
                    self.stats["generated"] += 1
                else:
                    cached_flags[i] = True
            results[i] = hit
            done += 1
            if progress:
                progress(done, total, reused)
        self.stats["reused"] += sum(cached_flags)
        return stitch(project, model, times, results, cached_flags, [m for _, _, m in plans],
                      (time.perf_counter() - t0) * 1000)

    def export(self, project: Project, fmt: str) -> tuple[bytes, str]:
        """The picked candidate as .bvh, .npz or .json bytes (``Synthesis.save``), and a file name."""
        fmt = fmt.lower().lstrip(".")
        if fmt not in ("bvh", "npz", "json"):
            raise StudioError(f"unknown export format {fmt[:20]!r}; choose bvh, npz or json")
        return save_dance(self.dance(project), fmt)

    def clip_payload(self, clip_id: str, checkpoint: str) -> dict:
        entry = self.clips.get(clip_id)
        skel = self.checkpoints.get(checkpoint).skeleton
        m = entry.motion
        missing = [n for n in skel.joints if n not in m.joints]
        if missing:
            raise StudioError(f"clip {entry.name!r} lacks joint(s) {', '.join(missing[:4])} of checkpoint "
                              f"{checkpoint!r}'s skeleton {skel.name!r}")
        pos = entry.positions(skel.joints)
        return {"id": entry.id, "name": entry.name, "frames": int(m.num_frames), "fps": float(m.fps),
                "checkpoint": checkpoint, "positions": np.round(pos.reshape(len(pos), -1), 2).tolist()}
