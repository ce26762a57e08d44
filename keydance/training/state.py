"""A run's starting point and its saved progress: seeding, the network's first weights (fresh,
resumed or a fine-tune's ``init_from``), and the optimiser, progress and RNG a checkpoint restores."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from keydance.checkpoint import load_checkpoint
from keydance.data.windows import window_stats
from keydance.errors import KeydanceError
from keydance.model.registry import ModelFamily
from keydance.training.data import TrainingData
from keydance.training.distributed import Distributed


def set_seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def initial_weights(cfg, data: TrainingData, family: ModelFamily | None = None) -> dict:
    """The checkpoint of ``train.init_from`` (a fine-tune's start), refused unless its network
    config, skeleton and train/validation/test split are the run's (or the family's
    ``adapt_init`` grows its weights into the run's network)."""
    path = cfg.train.init_from
    ck = load_checkpoint(path)
    if family is not None and family.adapt_init is not None and ck["config"].get("model") != cfg.to_dict()["model"]:
        state = family.adapt_init(ck, cfg)
        if state is not ck["model"]:
            ck = {**ck, "model": state, "config": {**ck["config"], "model": cfg.to_dict()["model"]}}
    if ck["config"].get("model") != cfg.to_dict()["model"]:
        raise KeydanceError("train.init_from: the checkpoint's network config is not the run's (same preset, "
                            "same model options)", path)
    if ck["skeleton"].get("name") != data.skeleton.name:
        raise KeydanceError(f"train.init_from: the checkpoint is on skeleton {ck['skeleton'].get('name')!r}, "
                            f"the data on {data.skeleton.name!r}", path)
    if ck.get("split") != data.split or ck.get("excluded", {}) != data.excluded:
        raise KeydanceError("train.init_from: the checkpoint's train/validation/test split (or the stretches "
                            "it left out of training) is not the data's (test motion could slip into training)", path)
    return ck


def build_network(family: ModelFamily, cfg, data: TrainingData, ck: dict | None, dist: Distributed):
    """(net, the module to call: net or its DDP wrapper): a resumed run's weights, or fresh
    weights with normalisation statistics measured on training windows."""
    net = family.build_net(cfg, data.skeleton).to(dist.device)
    if ck is not None:
        net.load_state_dict(ck["model"])
    else:
        window = getattr(cfg.model, "window", None)  # the controllers' (a family without them has none)
        stats = window_stats(data.sampler, np.random.default_rng([cfg.train.seed, 12345]),
                             None if window is None else window // 2)
        net.set_stats(stats)
        net.to(dist.device)
    if cfg.train.compile:
        from keydance.model.compiled import compile_per_frame

        compile_per_frame(net)
    if not dist.ddp:
        return net, net
    from torch.nn.parallel import DistributedDataParallel

    return net, DistributedDataParallel(net, device_ids=[dist.device.index] if dist.device.type == "cuda" else None)


@dataclass
class Progress:
    """Where training is: saved in every checkpoint, restored on resume."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    best: float = math.inf  # best mean validation LRP so far
    wall: float = 0.0  # seconds trained by the processes before this one


def restore(ck: dict | None, opt, path: Path) -> Progress:
    """The optimiser state, progress and torch RNG of a checkpoint (nothing without one)."""
    if ck is None:
        return Progress()
    if "optimizer" not in ck:
        raise KeydanceError("this checkpoint has no optimiser state (a slimmed, shipped model); "
                            "it cannot be resumed", path)
    opt.load_state_dict(ck["optimizer"])
    torch.set_rng_state(ck["rng"]["torch"])
    return Progress(ck["step"], ck["epoch"], ck["curriculum"]["batch_in_epoch"], ck.get("best_val") or math.inf,
                    ck.get("wall_time_s") or 0.0)
