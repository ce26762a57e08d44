"""A training run's data: the prepared cache, its training and validation clips, the window
sampler, and what every checkpoint records of them (split, excluded stretches, statistics, the
demo's example clip)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from keydance.data.cache import load_clips, prepare, read_index
from keydance.data.windows import WindowSampler
from keydance.errors import KeydanceError
from keydance.skeleton import Skeleton
from keydance.training.distributed import Distributed

log = logging.getLogger(__name__)


def resolve_data(paths: list[str], run_dir: Path, skeleton: str | None = None) -> Path:
    """A prepared cache for the given data: the path itself if it is one, else RUN/cache."""
    if len(paths) == 1 and (Path(paths[0]) / "index.json").is_file():
        return Path(paths[0])
    cache = run_dir / "cache"
    prepare(paths, cache, skeleton=skeleton, progress=False)
    return cache


@dataclass
class TrainingData:
    index: dict  # the cache's index.json
    skeleton: Skeleton
    train_clips: list
    val_clips: list  # the 'val' split's, never 'test'
    sampler: WindowSampler

    @property
    def split(self) -> dict[str, str]:
        """{clip: 'train' | 'val' | 'test'}, as every checkpoint stores it."""
        return {c["name"]: c["split"] for c in self.index["clips"]}

    @property
    def excluded(self) -> dict[str, list[list[int]]]:
        """{training clip: [[first, last + 1], ...]}: the frames training leaves out (shared with
        a validation or test clip, or repeating another training clip), as every checkpoint stores it."""
        return {c["name"]: c["excluded"] for c in self.index["clips"] if c.get("excluded")}


def load_training_data(tc, data: list[str], run: Path, skeleton: str | None, dist: Distributed) -> TrainingData:
    """The prepared cache (rank 0 prepares it; the others are told where), split into training
    clips and validation clips, and the training window sampler."""
    if dist.ddp:
        import torch.distributed as tdist

        tdist.barrier()  # rank 0 made the folder and prepared nothing yet
        cache = resolve_data(data, run, skeleton) if dist.main else None
        obj = [str(cache) if cache else None]
        tdist.broadcast_object_list(obj, src=0)
        cache = Path(obj[0])
    else:
        cache = resolve_data(data, run, skeleton)
    index = read_index(cache)
    skel = Skeleton.from_dict(index["skeleton"])
    train_clips = load_clips(cache, index, split="train")
    val_clips = load_clips(cache, index, split="val")  # never the test clips
    if not val_clips and dist.main:
        log.warning("the data has no validation clips (prepare --val-fraction); training without validation")
    if not train_clips:
        raise KeydanceError("no training clips in the data", cache)
    sampler = WindowSampler(train_clips, skel, mirror=tc.mirror)
    if sampler.lengths.max() < tc.min_len_start + 2:
        raise KeydanceError("every training clip is shorter than the shortest transition", cache)
    return TrainingData(index, skel, train_clips, val_clips, sampler)


def control_stats(index: dict) -> dict:
    """What synthesis needs to pick defaults and warn about out-of-range controls."""
    s = index["stats"]
    keys = ("velocity_factor_median", "velocity_factor_p99", "root_speed_p99", "root_height_range")
    return {k: s[k] for k in keys if k in s}


def examples(clips, skel: Skeleton, index: dict, frames: int = 300) -> dict:
    """A short stretch of one training clip (global cm), for the demo's keyframes and controls."""
    from keydance.features import positions_from_features

    c = max(clips, key=lambda c: c.features.num_frames)
    f = c.features
    n = min(frames, f.num_frames)
    pos = positions_from_features(f.root_position[:n].astype(np.float64), f.facing_angle[:n].astype(np.float64),
                                  f.local_positions[:n].astype(np.float64), skel.root_index)
    fps = next((float(e["fps"]) for e in index["clips"] if e["name"] == c.name and "fps" in e), 30.0)
    start = c.piece[0] if c.piece else 0
    return {"name": c.name, "split": "train", "start": start, "positions": torch.tensor(pos, dtype=torch.float32),
            "fps": fps}
