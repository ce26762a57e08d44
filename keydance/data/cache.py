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
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write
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
            for root, dirs, files in os.walk(p):
                dirs.sort()
                rootp = Path(root)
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


def _clip_name(path: Path, taken: set[str]) -> str:
    """The clip's file (or melody folder) name; a short hash of its path only on a clash, so the
    seeded split depends on clip names alone, not on where the data folder sits."""
    stem = path.name if path.is_dir() else path.stem
    if stem not in taken:
        return stem
    return f"{stem}-{hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:6]}"


def split_clips(names: list[str], test_fraction: float, seed: int, val_fraction: float = 0.0) -> dict[str, str]:
    """Seeded split by clip: name -> 'train' | 'val' | 'test'.

    The test clips are the first of one seeded shuffle and the validation clips the next, so
    adding a validation share leaves the test clips as they were. At least one clip stays in
    training, and a non-zero share gets at least one clip where there are enough.
    """
    order = sorted(names)
    random.Random(seed).shuffle(order)

    def share(fraction: float, available: int) -> int:
        n = int(round(len(order) * fraction))
        if fraction > 0 and available >= 2:
            n = max(n, 1)
        return min(n, max(available - 1, 0))

    n_test = share(test_fraction, len(order))
    n_val = share(val_fraction, len(order) - n_test)
    return {n: ("test" if i < n_test else "val" if i < n_test + n_val else "train") for i, n in enumerate(order)}


@dataclass
class Clip:
    name: str
    source: str
    split: str
    features: Features
    bone_lengths: np.ndarray  # (B,) median per bone over the clip, cm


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


def prepare(paths: list[str | os.PathLike], cache: str | os.PathLike, skeleton: str | None = None,
            test_fraction: float = 0.2, seed: int = 0, progress: bool = True, val_fraction: float = 0.1) -> dict:
    """Features for every clip under ``paths`` into ``cache``; returns the index."""
    from keydance.io import load_motion, require_skeleton
    from keydance.skeleton import get_skeleton

    cache = Path(cache)
    if cache.exists() and not cache.is_dir():
        raise KeydanceError("cache path exists and is not a folder", cache)
    (cache / "clips").mkdir(parents=True, exist_ok=True)
    old = {}
    if (cache / INDEX).is_file():
        try:
            old = {c["fingerprint"]: c for c in json.loads((cache / INDEX).read_text())["clips"]}
        except (ValueError, KeyError):
            old = {}
    files = find_clips(paths)
    skel_obj = get_skeleton(skeleton) if skeleton else None
    entries, clips = [], []
    reused = 0
    try:
        from tqdm import tqdm

        it = tqdm(files, desc="prepare", unit="clip", disable=not progress)
    except ImportError:  # pragma: no cover
        it = files
    taken: set[str] = set()
    for f in it:
        fp = _fingerprint(f)
        name = _clip_name(f, taken)
        taken.add(name)
        target = cache / "clips" / f"{name}.npz"
        if (fp in old and old[fp]["name"] == name and target.is_file()
                and (skel_obj is None or old[fp]["skeleton"] == skel_obj.name)):
            entry = old[fp]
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
    from keydance.skeleton import get_skeleton as _get

    skel = skel_obj or _get(skel_names[0])
    split = split_clips([e["name"] for e in entries], test_fraction, seed, val_fraction)
    for e in entries:
        e["split"] = split[e["name"]]
    index = dict(feature_version=FEATURE_VERSION, skeleton=skel.to_dict(), seed=seed,
                 test_fraction=test_fraction, val_fraction=val_fraction, clips=entries)
    clips = load_clips(cache, index, split="train") or load_clips(cache, index)
    index["stats"] = _stats(clips)
    with atomic_write(cache / INDEX, "w") as fh:
        json.dump(index, fh, indent=1)
    log.info("prepared %d clips (%d reused) in %s", len(entries), reused, cache)
    index["_reused"] = reused
    return index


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
    cache = Path(cache)
    index = index or read_index(cache)
    out = []
    for e in index["clips"]:
        if split is not None and e.get("split") != split:
            continue
        with np.load(cache / e["file"]) as z:
            feats = Features(**{k: np.asarray(z[k], np.float32) for k in FEATURE_KEYS})
            out.append(Clip(e["name"], e["source"], e.get("split", "train"), feats, np.asarray(z["bone_lengths"])))
    return out
