"""The training loop: length curriculum, scheduled sampling, validation, checkpoints, DDP.

It knows nothing of the network's insides: a batch goes in, the losses come out. Every random
draw of step s is a function of (seed, rank, s) alone, so a resumed run continues exactly as
the uninterrupted run would have.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from keydance.checkpoint import load_checkpoint, save_checkpoint
from keydance.data.cache import load_clips, prepare, read_index
from keydance.data.windows import WindowSampler, canonical, gather, to_torch, window_stats
from keydance.errors import KeydanceError, atomic_write
from keydance.features import FEATURE_VERSION
from keydance.losses import compute_losses
from keydance.model import KeydanceNet, RunConfig
from keydance.skeleton import Skeleton

log = logging.getLogger(__name__)


def set_seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def resolve_data(paths: list[str], run_dir: Path, skeleton: str | None = None) -> Path:
    """A prepared cache for the given data: the path itself if it is one, else RUN/cache."""
    if len(paths) == 1 and (Path(paths[0]) / "index.json").is_file():
        return Path(paths[0])
    cache = run_dir / "cache"
    prepare(paths, cache, skeleton=skeleton, progress=False)
    return cache


def machine() -> str:
    return f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, torch {torch.__version__}".strip()


class Curriculum:
    """min_len and max_len start at 5; max_len +1 per epoch, min_len +4 every 5 epochs."""

    def __init__(self, cfg):
        if cfg.lr_schedule not in ("constant", "cosine"):
            raise KeydanceError(f"train.lr_schedule must be constant or cosine, not {cfg.lr_schedule!r}")
        self.cfg = cfg

    def lengths(self, epoch: int) -> tuple[int, int]:
        c = self.cfg
        if c.steps:  # a step budget: the lengths stay at the curriculum's last ones
            epoch = min(epoch, (c.max_len_stop - c.max_len_start) // max(c.max_len_growth, 1))
        max_len = c.max_len_start + c.max_len_growth * epoch
        min_len = min(c.min_len_start + c.min_len_growth * (epoch // c.min_len_every), max_len)
        return min_len, max_len

    def done(self, epoch: int, step: int = 0) -> bool:
        if self.cfg.steps:
            return step >= self.cfg.steps
        return self.lengths(epoch)[1] > self.cfg.max_len_stop

    def lr(self, step: int) -> float:
        """Learning rate of step ``step`` (0-based): warm-up, then constant or cosine."""
        c = self.cfg
        if c.warmup_steps and step < c.warmup_steps:
            return c.lr * (step + 1) / c.warmup_steps
        if c.lr_schedule == "constant" or not c.steps:
            return c.lr
        t = min(1.0, (step - c.warmup_steps) / max(c.steps - c.warmup_steps, 1))
        return c.lr * (c.lr_final + (1 - c.lr_final) * 0.5 * (1 + math.cos(math.pi * t)))

    def beta(self, epoch: int) -> float:
        return max(self.cfg.ss_min, self.cfg.ss_decay ** epoch)


@dataclass(frozen=True)
class Method:
    """What the loop needs to know of a model: how to read its config, build it, optimise it
    and score it. The loop itself is the same for every method (Pan et al., RMI)."""

    config_from_dict: Callable[[dict], Any]
    build_net: Callable[[Any, Skeleton], torch.nn.Module]
    optimizer: Callable[[Any, Any], torch.optim.Optimizer]  # (parameters, config)
    losses: Callable[[dict, dict, torch.nn.Module, Any], dict]  # (pred, batch, net, config)
    beta: Callable[[Any, "Curriculum", int], float]  # scheduled-sampling probability at an epoch
    name: str = "train"


PAN = Method(
    config_from_dict=RunConfig.from_dict,
    build_net=lambda cfg, skel: KeydanceNet(cfg.model, skel),
    optimizer=lambda params, cfg: torch.optim.Adam(params, lr=cfg.train.lr),
    losses=lambda pred, batch, net, cfg: compute_losses(pred, batch, net, cfg.loss, batch["bones"],
                                                        use_key=not cfg.train.no_key_loss),
    beta=lambda cfg, cur, epoch: cur.beta(epoch),
)


def validation_windows(clips, lengths, stride: int, cap: int):
    """Fixed (clip, k1) picks per length, SPEC 7's protocol, evenly thinned to at most ``cap``."""
    out = {}
    for N in lengths:
        picks = [(c, k) for c, clip in enumerate(clips) for k in range(0, clip.features.num_frames - N - 1, stride)]
        if len(picks) > cap:
            keep = np.linspace(0, len(picks) - 1, cap).round().astype(int)
            picks = [picks[i] for i in keep]
        if picks:
            out[N] = picks
    return out


@torch.no_grad()
def validate(net: KeydanceNet, skeleton: Skeleton, features, windows: dict, device) -> dict:
    from keydance.evaluate.metrics import aggregate, transition_metrics

    net.eval()
    res = {}
    for N, picks in windows.items():
        parts = []
        for s in range(0, len(picks), 256):
            arr = canonical(gather(features, picks[s:s + 256], N))
            b = to_torch(arr, device)
            pred = net(b)
            gt = net.to_global(b["local"], b["root"], b["facing"])  # (B, N+1, J, 3)
            p = torch.cat([gt[:, :1], pred["positions"]], 1)
            parts.append(transition_metrics(p.cpu().double().numpy(), gt.cpu().double().numpy(), skeleton))
        cat = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
        agg = aggregate(cat)
        res[N] = {k: float(agg[k]) for k in ("LRP", "AVF", "ART")}
    net.train()
    if res:
        res["mean_LRP"] = float(np.mean([v["LRP"] for v in res.values()]))
    return res


def train(cfg, data: list[str], out: str, max_steps: int | None = None, resume: bool = False,
          device: str = "cpu", progress: bool = True, skeleton: str | None = None, method: Method = PAN) -> dict:
    """Train (or resume) a run in ``out``; returns a summary. Under torchrun, uses DDP."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    ddp = world > 1
    if device == "cuda" and not torch.cuda.is_available():
        raise KeydanceError("--device cuda was asked for but no CUDA GPU is available")
    if ddp:
        import torch.distributed as dist

        backend = "nccl" if device == "cuda" else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)
        if device == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dev = torch.device(device if device != "cuda" else f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
    run = Path(out)
    lock = None
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        lock = hold_run_lock(run)
        for stale in run.glob(".checkpoint-*.pt.*.tmp"):  # half-written by a killed run
            stale.unlink(missing_ok=True)
    last_path, best_path = run / "checkpoint-last.pt", run / "checkpoint-best.pt"
    ck = None
    if resume:
        if not last_path.is_file():
            raise KeydanceError("--resume: no checkpoint-last.pt to resume from", run)
        ck = load_checkpoint(last_path)
        cfg = method.config_from_dict(ck["config"])
    elif last_path.exists() and rank == 0:
        raise KeydanceError("run folder already has a checkpoint; pass --resume or choose a new --out", run)
    tc = cfg.train
    set_seed(tc.seed)
    if ddp:
        import torch.distributed as dist

        dist.barrier()  # rank 0 made the folder and prepared nothing yet
        cache = resolve_data(data, run, skeleton) if rank == 0 else None
        obj = [str(cache) if cache else None]
        dist.broadcast_object_list(obj, src=0)
        cache = Path(obj[0])
    else:
        cache = resolve_data(data, run, skeleton)
    index = read_index(cache)
    skel = Skeleton.from_dict(index["skeleton"])
    train_clips = load_clips(cache, index, split="train")
    val_clips = load_clips(cache, index, split="val")  # never the test clips
    if not val_clips and rank == 0:
        log.warning("the data has no validation clips (prepare --val-fraction); training without validation")
    if not train_clips:
        raise KeydanceError("no training clips in the data", cache)
    if tc.tempo:
        from dataclasses import replace

        from keydance.data.augment import retime_features

        train_clips = train_clips + [replace(c, name=f"{c.name}@x{s:g}", features=retime_features(c.features, skel, s))
                                     for s in tc.tempo for c in train_clips]
    sampler = WindowSampler(train_clips, skel, mirror=tc.mirror)
    if sampler.lengths.max() < tc.min_len_start + 2:
        raise KeydanceError("every training clip is shorter than the shortest transition", cache)
    net = method.build_net(cfg, skel).to(dev)
    if ck is not None:
        net.load_state_dict(ck["model"])
    else:
        stats = window_stats(sampler, np.random.default_rng([tc.seed, 12345]))
        net.set_stats(stats)
        net.to(dev)
    model = net
    if ddp:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(net, device_ids=[dev.index] if device == "cuda" else None)
    opt = method.optimizer(net.parameters(), cfg)
    step, epoch, batch_in_epoch, best, wall = 0, 0, 0, math.inf, 0.0
    if ck is not None:
        if "optimizer" not in ck:
            raise KeydanceError("this checkpoint has no optimiser state (a slimmed, shipped model); "
                                "it cannot be resumed", last_path)
        opt.load_state_dict(ck["optimizer"])
        step, epoch, batch_in_epoch = ck["step"], ck["epoch"], ck["curriculum"]["batch_in_epoch"]
        best = ck.get("best_val") or math.inf
        wall = ck.get("wall_time_s") or 0.0
        torch.set_rng_state(ck["rng"]["torch"])
    cur = Curriculum(tc)
    per_epoch = tc.batches_per_epoch or max(1, sampler.num_windows(cur.lengths(epoch)[1], tc.window_stride)
                                            // (tc.batch_size * world))
    val_windows = validation_windows(val_clips, tc.val_lengths, tc.val_stride, tc.val_max_windows) if rank == 0 else {}
    val_features = [c.features for c in val_clips]
    metrics_log = run / "metrics.jsonl"
    if rank == 0:
        with atomic_write(run / "config.json", "w") as fh:
            fh.write(json.dumps(cfg.to_dict(), indent=1))
        if ck is not None and metrics_log.is_file():
            # Steps after the checkpoint are replayed: drop their records (and any line a kill cut).
            keep = []
            for line in metrics_log.read_text().splitlines():
                try:
                    if json.loads(line)["step"] <= step:
                        keep.append(line)
                except (ValueError, KeyError):
                    pass
            with atomic_write(metrics_log, "w") as fh:
                fh.write("".join(x + "\n" for x in keep))

    def state(best_val):
        return dict(
            model=net.state_dict(), optimizer=opt.state_dict(), config=cfg.to_dict(), skeleton=skel.to_dict(),
            feature_version=FEATURE_VERSION, step=step, epoch=epoch,
            curriculum=dict(zip(("min_len", "max_len"), cur.lengths(epoch)), batch_in_epoch=batch_in_epoch,
                            per_epoch=per_epoch, beta=method.beta(cfg, cur, epoch)),
            rng=dict(torch=torch.get_rng_state(), numpy_seed=tc.seed), best_val=best_val,
            data_stats=_control_stats(index), examples=_examples(train_clips, skel, index),
            wall_time_s=wall + (time.time() - t0), machine=machine(), data=[str(d) for d in data],
            split={c["name"]: c["split"] for c in index["clips"]},
        )

    def log_line(rec):
        if rank == 0:
            with open(metrics_log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")

    t0 = time.time()
    bar = None
    if rank == 0 and progress:
        from tqdm import tqdm

        bar = tqdm(total=max_steps, initial=step, desc=method.name, unit="step", dynamic_ncols=True)
    model.train()
    frames_done, t_rate = 0, time.time()
    while not cur.done(epoch, step) and (max_steps is None or step < max_steps):
        min_len, max_len = cur.lengths(epoch)
        rng = np.random.default_rng([tc.seed, rank, step])
        length = int(rng.integers(min_len, max_len + 1))
        length = int(min(length, sampler.lengths.max() - 1))
        arr = sampler.sample(rng, tc.batch_size, length)
        batch = to_torch(arr, dev)
        gen = torch.Generator(device=dev).manual_seed(int(rng.integers(2**62)))
        beta = method.beta(cfg, cur, epoch)
        pred = model(batch, beta=beta, generator=gen)
        losses = method.losses(pred, batch, net, cfg)
        for name, value in sorted(losses.items(), key=lambda kv: kv[0] == "total"):  # name a term first
            if not torch.isfinite(value):
                raise KeydanceError(f"training stopped: loss term {name!r} is not finite at step {step + 1}; "
                                    f"the last good checkpoint is kept", last_path)
        opt.zero_grad(set_to_none=True)
        for group in opt.param_groups:
            group["lr"] = cur.lr(step)
        losses["total"].backward()
        if tc.grad_clip:
            torch.nn.utils.clip_grad_norm_(net.parameters(), tc.grad_clip)
        opt.step()
        step += 1
        batch_in_epoch += 1
        frames_done += tc.batch_size * length * world
        if step % tc.log_every == 0 or step == 1:
            rate = frames_done / max(time.time() - t_rate, 1e-9)
            rec = dict(step=step, epoch=epoch, length=length, beta=round(beta, 4),
                       frames_per_s=round(rate, 1), **{k: round(float(v.detach()), 6) for k, v in losses.items()})
            log_line(rec)
            frames_done, t_rate = 0, time.time()
            if bar is not None:
                bar.set_postfix(loss=f"{float(losses['total']):.3f}", ep=epoch, len=length, fps=f"{rate:.0f}")
        if bar is not None:
            bar.update(1)
        epoch_end = batch_in_epoch >= per_epoch
        if epoch_end:
            epoch += 1
            batch_in_epoch = 0
        if (step % tc.val_every == 0) if tc.val_every else epoch_end:
            val = validate(net, skel, val_features, val_windows, dev) if rank == 0 and val_windows else None
            if val is not None:
                log_line(dict(step=step, epoch=epoch - int(epoch_end), wall_s=round(wall + time.time() - t0, 1),
                              validation={str(k): v for k, v in val.items()}))
            if rank == 0:
                improved = val is not None and val["mean_LRP"] < best
                best = val["mean_LRP"] if improved else best
                save_checkpoint(state(best), last_path)
                if improved:
                    save_checkpoint(state(best), best_path)
        elif step % tc.checkpoint_every == 0 and rank == 0:
            save_checkpoint(state(best), last_path)
    if rank == 0:
        save_checkpoint(state(best), last_path)
        if not best_path.exists():
            save_checkpoint(state(best), best_path)
    if bar is not None:
        bar.close()
    if ddp:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    if lock is not None:
        lock.close()
    return dict(step=step, epoch=epoch, best_val=best, run=str(run))


def hold_run_lock(run: Path):
    """Hold RUN/.lock for as long as this process lives (an fcntl lock, so a killed run leaves
    nothing that blocks the next); a second run on the same folder stops at once, naming the
    process that holds it. Returns the open lock file (keep it referenced)."""
    import fcntl
    import socket

    fh = open(run / ".lock", "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        holder = fh.read().strip() or "another process"
        fh.close()
        raise KeydanceError(f"another training run holds this run folder ({holder}); wait for it or stop it", run) from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
    fh.flush()
    return fh


def _control_stats(index: dict) -> dict:
    """What synthesis needs to pick defaults and warn about out-of-range controls."""
    s = index["stats"]
    keys = ("velocity_factor_median", "velocity_factor_p99", "root_speed_p99", "root_height_range")
    return {k: s[k] for k in keys if k in s}


def _examples(clips, skel: Skeleton, index: dict, frames: int = 300) -> dict:
    """A short stretch of one training clip (global cm), for the demo's keyframes and controls."""
    from keydance.features import positions_from_features

    c = max(clips, key=lambda c: c.features.num_frames)
    f = c.features
    n = min(frames, f.num_frames)
    pos = positions_from_features(f.root_position[:n].astype(np.float64), f.facing_angle[:n].astype(np.float64),
                                  f.local_positions[:n].astype(np.float64), skel.root_index)
    fps = next((float(e["fps"]) for e in index["clips"] if e["name"] == c.name and "fps" in e), 30.0)
    return dict(name=c.name, positions=torch.tensor(pos, dtype=torch.float32), fps=fps)
