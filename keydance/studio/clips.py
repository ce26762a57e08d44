"""The clips the studio reads: those named on the command line (files, melody folders, or
folders searched for clips) and uploads, with the guards that keep every read under the folders
named on the command line (no ``..``, no absolute path, no link out of a root, no zip entry
outside its archive)."""

from __future__ import annotations

import hashlib
import re
import shutil
import tempfile
import threading
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError
from keydance.motion import Motion
from keydance.studio.errors import StudioError

#: Motion files a clip folder is searched for (a melody clip is a folder with skeletons.json).
CLIP_SUFFIXES = (".bvh", ".npz")
#: How deep and how many entries a folder named on the command line is searched.
SCAN_DEPTH = 3
SCAN_LIMIT = 2000
#: Uploaded clips kept (oldest dropped first).
MAX_UPLOADS = 32
DEFAULT_MAX_UPLOAD = 64 * 1024 * 1024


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


def safe_id(text: str) -> str:
    """``text`` as an id: runs of anything but letters, digits, ``_``, ``.`` and ``-`` become ``_``."""
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", text).strip("._") or "clip"


def unique_id(text: str, taken) -> str:
    """``safe_id(text)``, with ``-2``, ``-3``, ... appended while it is in ``taken``."""
    base = name = safe_id(text)
    n = 2
    while name in taken:
        name, n = f"{base}-{n}", n + 1
    return name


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
            name = unique_id(p.resolve().name, self.roots)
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
                src = tmp / safe_id(name)
                src.write_bytes(data)
            motion = load_motion(src)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        motion.source = name
        stem = safe_id(Path(name).stem)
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
