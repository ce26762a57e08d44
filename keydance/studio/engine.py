"""The studio's work, without the web: clips, checkpoints, the segment cache, and a project
turned into a dance.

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
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
import tempfile
import threading
import time
import warnings
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError
from keydance.motion import Motion
from keydance.skeleton import NUM_PARTS, PART_NAMES, Skeleton
from keydance.studio.project import Key, Project, check_project

log = logging.getLogger(__name__)

#: Motion files a clip folder is searched for (a melody clip is a folder with skeletons.json).
CLIP_SUFFIXES = (".bvh", ".npz")
#: How deep and how many entries a folder named on the command line is searched.
SCAN_DEPTH = 3
SCAN_LIMIT = 2000
#: Segments kept in the cache (least recently used dropped first).
CACHE_SEGMENTS = 512
#: Uploaded clips kept (oldest dropped first).
MAX_UPLOADS = 32
DEFAULT_MAX_UPLOAD = 64 * 1024 * 1024


class StudioError(KeydanceError):
    """A KeydanceError with the HTTP status it is answered with."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


class Cancelled(Exception):
    """A newer edit of the same page replaced the job."""


# ----------------------------------------------------------------------------- clips

@dataclass
class ClipEntry:
    id: str
    name: str
    path: Path | None  # where it was read (None for an upload, read from a temporary copy)
    motion: Motion | None = None
    selected: dict = field(default_factory=dict)  # joint names -> (T, J, 3) positions in that order

    def positions(self, joints) -> np.ndarray:
        """The clip's positions of ``joints`` (read once per joint list)."""
        key = tuple(joints)
        if key not in self.selected:
            self.selected[key] = self.motion.select(list(joints))
        return self.selected[key]


def _safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", text).strip("._") or "clip"


def _inside(path: Path, root: Path) -> bool:
    """Whether ``path``, links resolved, is ``root`` or under it."""
    try:
        target = Path(path).resolve()
    except (OSError, RuntimeError):
        return False
    return target == root or root in target.parents


def is_clip_path(p: Path) -> bool:
    return (p.is_dir() and (p / "skeletons.json").is_file()) or (p.is_file() and p.suffix.lower() in CLIP_SUFFIXES)


class Clips:
    """The clips named on the command line (files or folders searched for clips) and uploads.

    Only files under the named paths are read: a clip id is ``ROOT/relative/path``, refused
    when it has a ``..`` part, is absolute, or resolves (through links) outside its root."""

    def __init__(self, paths=(), max_upload: int = DEFAULT_MAX_UPLOAD):
        self.roots: dict[str, Path] = {}
        self.entries: dict[str, ClipEntry] = {}
        self.max_upload = int(max_upload)
        self.lock = threading.RLock()
        self._uploads: list[str] = []
        for p in paths:
            p = Path(p)
            if not p.exists():
                raise KeydanceError("clip or folder not found", p)
            name = _safe_id(p.resolve().name)
            base, n = name, 2
            while name in self.roots:
                name, n = f"{base}-{n}", n + 1
            self.roots[name] = p.resolve()
            if is_clip_path(p):
                self.entries[name] = ClipEntry(name, p.name if p.is_dir() else p.stem, p.resolve())
            elif p.is_dir():
                for rel in self._scan(p.resolve()):
                    cid = f"{name}/{rel.as_posix()}"
                    self.entries[cid] = ClipEntry(cid, rel.name if rel.suffix == "" else rel.stem,
                                                  p.resolve() / rel)
            else:
                raise KeydanceError("not a clip (expected .bvh, .npz, a melody folder or a folder of clips)", p)

    @staticmethod
    def _scan(root: Path) -> list[Path]:
        found: list[Path] = []
        stack = [(root, 0)]
        seen = 0
        while stack and seen < SCAN_LIMIT:
            d, depth = stack.pop()
            try:
                children = sorted(d.iterdir())
            except OSError:
                continue
            for c in children:
                seen += 1
                if c.name.startswith("."):
                    continue
                if not _inside(c, root):
                    continue  # a link out of the folder named on the command line
                if is_clip_path(c):
                    found.append(c.relative_to(root))
                elif c.is_dir() and depth + 1 < SCAN_DEPTH:
                    stack.append((c, depth + 1))
        return sorted(found)

    def list(self) -> list[dict]:
        with self.lock:
            return [{"id": e.id, "name": e.name, "loaded": e.motion is not None,
                     "frames": e.motion.num_frames if e.motion is not None else None,
                     "upload": e.path is None}
                    for e in self.entries.values()]

    def resolve_path(self, clip_id: str) -> Path:
        """The file a clip id names under a root; 403 for anything outside the roots."""
        if "\x00" in clip_id or "\\" in clip_id:
            raise StudioError("clip id has a forbidden character", 403)
        parts = clip_id.split("/")
        if clip_id.startswith("/") or any(p in ("..", ".") for p in parts) or re.match(r"^[A-Za-z]:", clip_id):
            raise StudioError("path is outside the folders named on the command line", 403)
        root = self.roots.get(parts[0])
        if root is None:
            raise StudioError(f"unknown clip {clip_id[:80]!r}", 404)
        target = root.joinpath(*parts[1:])
        if not _inside(target, root):
            raise StudioError("path is outside the folders named on the command line", 403)
        target = target.resolve()
        if not target.exists():
            raise StudioError(f"unknown clip {clip_id[:80]!r}", 404)
        if not is_clip_path(target):
            raise StudioError(f"{clip_id[:80]!r} is not a clip (.bvh, .npz or a melody folder)", 400)
        return target

    def get(self, clip_id: str) -> ClipEntry:
        """The entry of a clip id, read on first use."""
        with self.lock:
            entry = self.entries.get(clip_id)
            if entry is None:
                if clip_id.startswith("upload/"):
                    raise StudioError(f"unknown clip {clip_id[:80]!r} (uploads last while the server runs)", 404)
                path = self.resolve_path(clip_id)
                entry = ClipEntry(clip_id, path.name if path.is_dir() else path.stem, path)
                self.entries[clip_id] = entry
            if entry.motion is None:
                from keydance.io import load_motion

                root = self.roots.get(clip_id.split("/")[0])
                if root is None or not _inside(entry.path, root):
                    raise StudioError("path is outside the folders named on the command line", 403)
                entry.motion = load_motion(entry.path)
            return entry

    def add_upload(self, filename: str, data: bytes) -> ClipEntry:
        """A clip from uploaded bytes: .bvh, .npz, or a .zip of a melody folder (or of one .bvh
        or .npz). Read from a temporary folder, removed after."""
        from keydance.io import load_motion

        if len(data) > self.max_upload:
            raise StudioError(f"upload is {len(data)} bytes; the studio takes up to {self.max_upload}", 413)
        name = Path(filename or "clip").name
        suffix = Path(name).suffix.lower()
        if suffix not in (".bvh", ".npz", ".zip"):
            raise StudioError("upload a .bvh, a .npz, or a .zip of a melody folder", 400)
        digest = hashlib.sha256(data).hexdigest()[:10]
        tmp = Path(tempfile.mkdtemp(prefix="keydance-studio-"))
        try:
            if suffix == ".zip":
                src = self._unzip(data, tmp)
            else:
                src = tmp / _safe_id(name)
                src.write_bytes(data)
            motion = load_motion(src)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        motion.source = name
        stem = _safe_id(Path(name).stem)
        cid = f"upload/{stem}-{digest}"
        with self.lock:
            self.entries[cid] = ClipEntry(cid, Path(name).stem, None, motion)
            if cid in self._uploads:
                self._uploads.remove(cid)
            self._uploads.append(cid)
            while len(self._uploads) > MAX_UPLOADS:
                self.entries.pop(self._uploads.pop(0), None)
            return self.entries[cid]

    def _unzip(self, data: bytes, into: Path) -> Path:
        import io

        try:
            zf = zipfile.ZipFile(io.BytesIO(data))
        except zipfile.BadZipFile:
            raise StudioError("upload is not a zip file", 400) from None
        with zf:
            infos = zf.infolist()
            if len(infos) > SCAN_LIMIT:
                raise StudioError(f"zip has {len(infos)} entries; the studio takes up to {SCAN_LIMIT}", 413)
            total = sum(i.file_size for i in infos)
            if total > 4 * self.max_upload:
                raise StudioError(f"zip unpacks to {total} bytes; the studio takes up to {4 * self.max_upload}", 413)
            for info in infos:
                parts = Path(info.filename.replace("\\", "/")).parts
                if info.filename.startswith("/") or ".." in parts or (parts and ":" in parts[0]):
                    raise StudioError("zip entry has a path outside the archive", 400)
            zf.extractall(into)
        candidates = sorted(p.parent for p in into.rglob("skeletons.json"))
        if candidates:
            return candidates[0]
        files = sorted(p for p in into.rglob("*") if p.is_file() and p.suffix.lower() in CLIP_SUFFIXES)
        if len(files) == 1:
            return files[0]
        raise StudioError("zip holds no melody folder (skeletons.json) and not exactly one .bvh or .npz", 400)


# ----------------------------------------------------------------------------- checkpoints

@dataclass
class CheckpointEntry:
    name: str
    path: Path
    model: object | None = None  # keydance.synthesis.pipeline.LoadedModel


class Checkpoints:
    """The checkpoints named on the command line, loaded once each on first use."""

    def __init__(self, paths):
        self.entries: dict[str, CheckpointEntry] = {}
        self.lock = threading.Lock()
        for p in paths:
            p = Path(p)
            if not p.is_file():
                raise KeydanceError("checkpoint not found", p)
            name, n = _safe_id(p.stem), 2
            base = name
            while name in self.entries:
                name, n = f"{base}-{n}", n + 1
            self.entries[name] = CheckpointEntry(name, p.resolve())
        if not self.entries:
            raise KeydanceError("no checkpoint: pass --checkpoint CK")

    @property
    def default(self) -> str:
        return next(iter(self.entries))

    def get(self, name: str):
        entry = self.entries.get(name)
        if entry is None:
            raise StudioError(f"unknown checkpoint {str(name)[:80]!r}; this studio has "
                              f"{', '.join(self.entries)}", 404)
        with self.lock:
            if entry.model is None:
                from keydance.synthesis.pipeline import load_model

                entry.model = load_model(entry.path)
            return entry.model

    def describe(self, name: str) -> dict:
        from keydance.synthesis.levels import serves

        model = self.get(name)
        skel = model.skeleton
        return {"name": name, "file": self.entries[name].path.name, "skeleton": skeleton_info(skel),
                "serves_predicted_path": bool(serves(model.net, "keys"))}


def skeleton_info(skel: Skeleton) -> dict:
    """What the page draws with: joints, bones, each joint's body part, the hips and shoulders."""
    part_of = [-1] * skel.num_joints
    w = skel.part_weights()
    for j in range(skel.num_joints):
        if w[:, j].max() > 0:
            part_of[j] = int(np.argmax(w[:, j]))
    lh, rh, ls, rs = skel.facing_indices
    return {"name": skel.name, "joints": list(skel.joints), "parents": [int(p) for p in skel.parents],
            "root": int(skel.root_index), "part_of": part_of, "parts": list(PART_NAMES),
            "hips": [int(lh), int(rh)], "shoulders": [int(ls), int(rs)],
            "head": [j for j, n in enumerate(skel.joints) if "head" in n.lower()]}


# ----------------------------------------------------------------------------- poses and paths

def mirror_pose(pose: np.ndarray, skel: Skeleton, plane_of: np.ndarray | None = None) -> np.ndarray:
    """(J, 3) pose with left and right swapped: reflected about the vertical plane through the
    root of ``plane_of`` (default the pose itself) along its facing, then the partners swapped."""
    ref = pose if plane_of is None else plane_of
    lh, rh, ls, rs = skel.facing_indices
    across = (ref[lh] - ref[rh]) + (ref[ls] - ref[rs])
    n = np.array([across[0], 0.0, across[2]])
    norm = np.linalg.norm(n)
    n = np.array([1.0, 0.0, 0.0]) if norm < 1e-9 else n / norm
    root = ref[skel.root_index]
    d = (pose - root) @ n
    out = pose - 2.0 * d[:, None] * n[None]
    return out[skel.mirror_indices()]


def hermite_path(roots: np.ndarray, times: np.ndarray, i: int) -> np.ndarray:
    """(N+1, 3): segment i of a C1 spline through the keys' roots (x, z: cubic Hermite with
    Catmull-Rom tangents in frame time; height linear), frames times[i]..times[i+1]."""
    t = np.asarray(times, float)
    P = np.asarray(roots, float)[:, [0, 2]]
    K = len(P)

    def tangent(k: int) -> np.ndarray:
        if K < 2:
            return np.zeros(2)
        a, b = max(k - 1, 0), min(k + 1, K - 1)
        return (P[b] - P[a]) / (t[b] - t[a])

    N = int(t[i + 1] - t[i])
    s = np.arange(N + 1) / N
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    xz = (h00[:, None] * P[i] + h10[:, None] * N * tangent(i) + h01[:, None] * P[i + 1]
          + h11[:, None] * N * tangent(i + 1))
    out = np.empty((N + 1, 3))
    out[:, 0], out[:, 2] = xz[:, 0], xz[:, 1]
    out[:, 1] = roots[i][1] + s * (roots[i + 1][1] - roots[i][1])
    return out


def drawn_path(root1: np.ndarray, root2: np.ndarray, points, N: int) -> np.ndarray:
    """(N+1, 3): from root1 through the drawn (x, z) points to root2 at constant speed (a
    Catmull-Rom curve through them, resampled by arc length); height linear."""
    P = np.array([[root1[0], root1[2]]] + [list(p) for p in points] + [[root2[0], root2[2]]], float)
    if len(P) > 2:
        ext = np.concatenate([2 * P[:1] - P[1:2], P, 2 * P[-1:] - P[-2:-1]])
        dense = []
        u = np.linspace(0, 1, 24, endpoint=False)[:, None]
        for k in range(1, len(ext) - 2):
            p0, p1, p2, p3 = ext[k - 1], ext[k], ext[k + 1], ext[k + 2]
            dense.append(0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2
                                + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3))
        dense.append(P[-1:])
        P = np.concatenate(dense)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    a = np.arange(N + 1) / N
    target = a * s[-1] if s[-1] > 1e-9 else np.zeros(N + 1)
    out = np.empty((N + 1, 3))
    if s[-1] > 1e-9:
        out[:, 0] = np.interp(target, s, P[:, 0])
        out[:, 2] = np.interp(target, s, P[:, 1])
    else:
        out[:, 0], out[:, 2] = P[0, 0], P[0, 1]
    out[:, 1] = root1[1] + a * (root2[1] - root1[1])
    out[0], out[-1] = root1, root2
    return out


# ----------------------------------------------------------------------------- keys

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


# ----------------------------------------------------------------------------- the dance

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
        return self._stitch(project, model, times, results, cached_flags, [m for _, _, m in plans],
                            (time.perf_counter() - t0) * 1000)

    def _stitch(self, project: Project, model, times, results: list[SegmentResult], cached, modes, ms) -> Dance:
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

    def export(self, project: Project, fmt: str) -> tuple[bytes, str]:
        """The picked candidate as .bvh, .npz or .json bytes (``Synthesis.save``), and a file name."""
        fmt = fmt.lower().lstrip(".")
        if fmt not in ("bvh", "npz", "json"):
            raise StudioError(f"unknown export format {fmt[:20]!r}; choose bvh, npz or json")
        dance = self.dance(project)
        tmp = Path(tempfile.mkdtemp(prefix="keydance-studio-export-"))
        try:
            path = dance.synthesis().save(tmp / f"dance.{fmt}")
            return path.read_bytes(), f"dance.{fmt}"
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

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


def os_is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address or name (127.0.0.0/8, ::1, localhost)."""
    import ipaddress

    if host in ("localhost", "localhost.localdomain") or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


