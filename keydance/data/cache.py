"""Prepared feature caches, seeded clip splits and normalisation statistics.

``prepare(paths, cache)`` writes one ``clips/<name>.npz`` of features per clip and an
``index.json`` (skeleton, split, statistics, fingerprints); a rerun reuses every clip whose
source file is unchanged (size and modification time) and whose feature version matches.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from keydance.data import overlap
from keydance.errors import KeydanceError, atomic_write
from keydance.settings import Range
from keydance.features import FEATURE_VERSION, Features, motion_features
from keydance.kinematics import median_bone_lengths

log = logging.getLogger(__name__)
INDEX = "index.json"


def find_clips(paths: list[str | os.PathLike]) -> list[Path]:
    """Every motion file under the given files/folders: .bvh, .npz, melody folders."""
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise KeydanceError("no such file or folder", p)
        if p.is_file():
            found.append(p)
        elif (p / "skeletons.json").is_file():
            found.append(p)
        else:
            seen = set()
            for root, dirs, files in os.walk(p, followlinks=True):  # a linked clip folder counts
                dirs.sort()
                rootp = Path(root)
                if rootp.resolve() in seen:  # a link back up the tree
                    dirs[:] = []
                    continue
                seen.add(rootp.resolve())
                if "skeletons.json" in files:
                    found.append(rootp)
                    dirs[:] = []
                    continue
                found += [rootp / f for f in sorted(files) if f.lower().endswith((".bvh", ".npz"))]
    if not found:
        raise KeydanceError(f"no motion clips (.bvh, .npz, melody folders) found in {', '.join(map(str, paths))}")
    return found


def _fingerprint(path: Path) -> str:
    f = path / "skeletons.json" if path.is_dir() else path
    st = f.stat()
    return f"{f.resolve()}|{st.st_size}|{st.st_mtime_ns}|v{FEATURE_VERSION}"


def clip_stem(path: str | os.PathLike) -> str:
    """A clip's name as the splits record it: a folder's name, a file's stem."""
    path = Path(path)
    return path.name if path.is_dir() else path.stem


def split_stems(ck: dict, which: str) -> set[str]:
    """The stems (as ``--data`` holds them) of the clips a loaded checkpoint assigns to ``which``
    ("train", "val" or "test"). Older checkpoints name cache clips with a short path hash
    (DANCE_C_2-32fdcd); it is dropped."""
    return {re.sub(r"-[0-9a-f]{6}$", "", n) for n, sp in (ck.get("split") or {}).items() if sp == which}


def split_clips(ck: dict, data: Sequence[str | os.PathLike], which: str = "test") -> list[Path]:
    """The clips under ``data`` that a loaded checkpoint assigns to ``which`` ("train", "val" or
    "test", by ``split_stems``); none is an error naming the folders."""
    stems = split_stems(ck, which)
    files = [f for f in find_clips(list(data)) if clip_stem(f) in stems]
    if not files:
        name = {"val": "validation"}.get(which, which)
        raise KeydanceError(f"none of the checkpoint's {name} clips is in {', '.join(map(str, data))}")
    return files


def _clip_name(path: Path, taken: set[str]) -> str:
    """The clip's file (or melody folder) name; a short hash of its path only on a clash, so the
    seeded split depends on clip names alone, not on where the data folder sits."""
    stem = clip_stem(path)
    if stem not in taken:
        return stem
    return f"{stem}-{hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:6]}"


@dataclass
class Clip:
    name: str
    source: str
    split: str
    features: Features
    bone_lengths: np.ndarray  # (B,) median per bone over the clip, cm
    piece: tuple[int, int] | None = None  # (first, last + 1) frames of the clip, for a training piece


FEATURE_KEYS = ("root_position", "facing_angle", "local_positions", "velocities", "contacts", "velocity_factors")


def _stats(clips: list[Clip]) -> dict[str, list]:
    out = {}
    for key in FEATURE_KEYS:
        cat = np.concatenate([getattr(c.features, key) for c in clips], axis=0)
        out[key + "_mean"] = cat.mean(axis=0).tolist()
        out[key + "_std"] = cat.std(axis=0).tolist()
    fac = np.concatenate([c.features.velocity_factors for c in clips])
    out["velocity_factor_median"] = np.median(fac, axis=0).tolist()
    out["velocity_factor_p99"] = np.percentile(fac, 99, axis=0).tolist()
    speed = np.concatenate([np.linalg.norm(np.diff(c.features.root_position[:, [0, 2]], axis=0), axis=-1)
                            for c in clips])
    out["root_speed_p99"] = float(np.percentile(speed, 99))
    heights = np.concatenate([c.features.root_position[:, 1] for c in clips])
    out["root_height_range"] = [float(heights.min()), float(heights.max())]
    return out


#: the ranges of the split's settings (``prepare``'s and ``overlap``'s flags use them as types)
HELD_SHARE = Range(0, 1, hi_open=True)  # --test-fraction, --val-fraction (and their sum)
THRESHOLD = Range(0, None, lo_open=True)  # cm
MIN_RUN = Range(1, None, integer=True)  # frames
MARGIN = Range(0, None, integer=True)  # frames
MIN_PIECE = Range(1, None, integer=True)  # frames
CANDIDATES = Range(1, 100000, integer=True)


@dataclass
class SplitSettings:
    """How ``prepare`` splits the clips (``keydance.data.overlap``; docs/data.md); checked on
    creation, so the library refuses what the command line refuses."""

    test_fraction: float = 0.2
    val_fraction: float = 0.1
    seed: int = 0
    threshold: float = overlap.THRESHOLD_CM
    min_run: int = overlap.MIN_RUN
    margin: int = overlap.MARGIN
    min_piece: int = overlap.MIN_PIECE
    style_pattern: str | None = overlap.STYLE_PATTERN
    candidates: int = overlap.CANDIDATES

    def __post_init__(self) -> None:
        for name, rng in (("test_fraction", HELD_SHARE), ("val_fraction", HELD_SHARE), ("threshold", THRESHOLD),
                          ("min_run", MIN_RUN), ("margin", MARGIN), ("min_piece", MIN_PIECE),
                          ("candidates", CANDIDATES)):
            rng.check(_FLAGS[name], getattr(self, name))
        if not self.test_fraction + self.val_fraction < 1:
            raise KeydanceError(f"--test-fraction and --val-fraction must sum to less than 1, got "
                                f"{self.test_fraction + self.val_fraction:g}")
        if self.style_pattern:
            import re

            try:
                re.compile(self.style_pattern)
            except re.error as err:
                raise KeydanceError(f"--style-pattern is not a regular expression ({err})") from None


#: each setting's command-line flag, the name its messages use
_FLAGS = dict(test_fraction="--test-fraction", val_fraction="--val-fraction", threshold="--overlap-threshold",
              min_run="--min-run", margin="--margin", min_piece="--min-piece", candidates="--split-candidates")


def prepare(paths: list[str | os.PathLike], cache: str | os.PathLike, skeleton: str | None = None,
            test_fraction: float = 0.2, seed: int = 0, progress: bool = True, val_fraction: float = 0.1,
            settings: SplitSettings | None = None) -> dict:
    """Features for every clip under ``paths`` into ``cache``, the motion the clips share, and a
    split without leaks; returns the index. ``settings`` overrides the split's fractions and seed."""
    settings = settings or SplitSettings(test_fraction, val_fraction, seed)
    cache = Path(cache)
    if cache.exists() and not cache.is_dir():
        raise KeydanceError("cache path exists and is not a folder", cache)
    made = [d for d in (cache, cache / "clips") if not d.exists()]
    (cache / "clips").mkdir(parents=True, exist_ok=True)
    try:
        entries, reused, skel = _clip_entries(paths, cache, skeleton, progress)
    except BaseException:
        for d in reversed(made):  # a failed first run leaves no empty cache behind
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        raise
    clips = load_clips(cache, dict(clips=entries))
    poses = [overlap.pose_vectors(c.features.local_positions) for c in clips]
    ov = _cached_overlap(cache, entries, poses, settings)
    sp = overlap.leak_free_split(ov, poses, settings.test_fraction, settings.val_fraction, settings.seed,
                                 settings.style_pattern, settings.margin, settings.min_piece, settings.candidates)
    for e in entries:
        e["split"] = sp.split[e["name"]]
        if e["name"] in sp.excluded:
            e["excluded"] = sp.excluded[e["name"]]
        else:
            e.pop("excluded", None)
    pairs = overlap.shared_pairs(ov)
    index = dict(feature_version=FEATURE_VERSION, skeleton=skel.to_dict(), seed=settings.seed,
                 test_fraction=settings.test_fraction, val_fraction=settings.val_fraction,
                 split_settings=asdict(settings), clips=entries,
                 split_summary=dict(sp.summary(), pairs=sum(p.a < p.b for p in pairs),
                                    largest_group=max(len(g) for g in overlap.linked_groups(ov, pairs))))
    train = [p for c, e in zip(clips, entries) if e["split"] == "train" for p in _pieces(c, e.get("excluded"))]
    index["stats"] = _stats(train or clips)  # the clips read above, not read again
    with atomic_write(cache / INDEX, "w") as fh:
        json.dump(index, fh, indent=1)
    log.info("prepared %d clips (%d reused) in %s", len(entries), reused, cache)
    index["_reused"] = reused
    return index


def _clip_entries(paths, cache: Path, skeleton: str | None, progress: bool):
    """(index entries, how many were reused, the skeleton): one features file per clip, reusing
    those whose source is unchanged."""
    from keydance.io import load_motion, require_skeleton
    from keydance.skeleton import get_skeleton

    old = {}
    if (cache / INDEX).is_file():
        try:
            old = {c["fingerprint"]: c for c in json.loads((cache / INDEX).read_text())["clips"]}
        except (ValueError, KeyError):
            old = {}
    files = find_clips(paths)
    skel_obj = get_skeleton(skeleton) if skeleton else None
    entries, reused, taken = [], 0, set()
    from tqdm import tqdm

    for f in tqdm(files, desc="prepare", unit="clip", disable=not progress):
        fp = _fingerprint(f)
        name = _clip_name(f, taken)
        taken.add(name)
        target = cache / "clips" / f"{name}.npz"
        if (fp in old and old[fp]["name"] == name and target.is_file()
                and (skel_obj is None or old[fp]["skeleton"] == skel_obj.name)):
            entry = {k: v for k, v in old[fp].items() if k not in ("split", "excluded")}
            reused += 1
        else:
            motion = load_motion(f, skeleton=skel_obj)
            skel = require_skeleton(motion)
            feats = motion_features(motion, skel)
            bl = median_bone_lengths(motion.select(skel.joints), skel)
            with atomic_write(target) as fh:
                np.savez(fh, bone_lengths=bl, **{k: v.astype(np.float32) for k, v in feats.as_dict().items()})
            entry = dict(name=name, source=str(f), fingerprint=fp, file=f"clips/{name}.npz",
                         frames=feats.num_frames, fps=motion.fps, skeleton=skel.name)
        entries.append(entry)
    skel_names = sorted({e["skeleton"] for e in entries})
    if len(skel_names) > 1:
        raise KeydanceError(f"clips of several skeletons ({', '.join(skel_names)}); prepare one at a time "
                            "or pass --skeleton", cache)
    return entries, reused, skel_obj or get_skeleton(skel_names[0])


OVERLAP = "overlap.npz"


def _cached_overlap(cache: Path, entries: list[dict], poses: list[np.ndarray],
                    settings: SplitSettings) -> overlap.Overlap:
    """The clips' shared motion (``overlap.find_overlap``), reused from ``overlap.npz`` while the
    clips, threshold and minimum run are unchanged."""
    key = hashlib.sha1(json.dumps([[e["name"], e["fingerprint"]] for e in entries]
                                  + [settings.threshold, settings.min_run]).encode()).hexdigest()
    path = cache / OVERLAP
    if path.is_file():
        try:
            with np.load(path) as z:
                if str(z["key"]) == key:
                    return overlap.Overlap.from_arrays(z)
        except (OSError, ValueError, KeyError):
            pass
    ov = overlap.find_overlap([e["name"] for e in entries], poses, settings.threshold, settings.min_run)
    with atomic_write(path) as fh:
        np.savez(fh, key=np.array(key), **ov.to_arrays())
    return ov


def read_overlap(cache: str | os.PathLike) -> overlap.Overlap:
    """The shared motion ``prepare`` measured for a cache."""
    path = Path(cache) / OVERLAP
    if not path.is_file():
        raise KeydanceError("no overlap.npz in the cache; run `keydance prepare` again", cache)
    with np.load(path) as z:
        return overlap.Overlap.from_arrays(z)


def read_index(cache: str | os.PathLike) -> dict:
    cache = Path(cache)
    try:
        index = json.loads((cache / INDEX).read_text())
    except FileNotFoundError:
        raise KeydanceError("not a prepared cache (no index.json); run `keydance prepare`", cache) from None
    except ValueError as err:
        raise KeydanceError(f"index.json is not valid JSON ({err})", cache) from None
    if index.get("feature_version") != FEATURE_VERSION:
        raise KeydanceError(f"cache has feature version {index.get('feature_version')}, this keydance "
                            f"needs {FEATURE_VERSION}; run `keydance prepare` again", cache)
    return index


def load_clips(cache: str | os.PathLike, index: dict | None = None, split: str | None = None) -> list[Clip]:
    """The clips of a cache (of one split). A training clip with ``excluded`` ranges comes as its
    pieces: the stretches training uses, each a Clip with its ``piece``."""
    cache = Path(cache)
    index = index or read_index(cache)
    out = []
    for e in index["clips"]:
        if split is not None and e.get("split") != split:
            continue
        with np.load(cache / e["file"]) as z:
            feats = Features(**{k: np.asarray(z[k], np.float32) for k in FEATURE_KEYS})
            bones = np.asarray(z["bone_lengths"])
        clip = Clip(e["name"], e["source"], e.get("split", "train"), feats, bones)
        out += _pieces(clip, e.get("excluded")) if split == "train" else [clip]
    return out


def _pieces(clip: Clip, excluded: list[list[int]] | None) -> list[Clip]:
    """A training clip as the pieces training uses (the clip itself where nothing is excluded)."""
    if not excluded:
        return [clip]
    out = []
    for i, j in overlap.pieces(clip.features.num_frames, excluded):
        sub = Features(**{k: getattr(clip.features, k)[i:j] for k in FEATURE_KEYS})
        out.append(Clip(clip.name, clip.source, "train", sub, clip.bone_lengths, (i, j)))
    return out
