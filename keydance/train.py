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
import random
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import keydance.losses  # noqa: F401  (registers the "keydance" model family)
from keydance.checkpoint import load_checkpoint, save_checkpoint
from keydance.curriculum import Curriculum
from keydance.data.cache import load_clips, prepare, read_index
from keydance.data.augment import scale_factor_controls
from keydance.data.windows import WindowSampler, to_torch, window_stats
from keydance.distil import FollowTeacher, check_resumed_teacher
from keydance.errors import KeydanceError
from keydance.features import FEATURE_VERSION
from keydance.model.registry import ModelFamily, family_of
from keydance.runs import hold_run_lock, machine, start_run_logs
from keydance.skeleton import Skeleton
from keydance.validation import validate, validation_windows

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


@dataclass
class Distributed:
    """This process's place in a torchrun job (world 1, rank 0 without one)."""

    world: int
    rank: int
    device: torch.device
    host_group: object = None  # a gloo group for host-side flags when the main group is nccl

    @property
    def ddp(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str) -> Distributed:
    """Join the torchrun process group if there is one (nccl on GPUs, gloo on CPUs). On GPUs a
    second, gloo group carries the per-step stop flags, so agreeing on a stop is a host-to-host
    exchange and never a device sync."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    host_group = None
    if device == "cuda" and not torch.cuda.is_available():
        raise KeydanceError("--device cuda was asked for but no CUDA GPU is available")
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device == "cuda" else "gloo")
        if device == "cuda":
            torch.cuda.set_device(local)
            host_group = dist.new_group(backend="gloo")
    return Distributed(world, rank, torch.device(device if device != "cuda" else f"cuda:{local}"), host_group)


def open_run(out: str, resume: bool, dist: Distributed):
    """(run folder, its lock or None, the checkpoint to resume or None). Rank 0 makes the folder,
    holds its lock and clears half-written temporaries; a fresh run refuses a used folder."""
    run = Path(out)
    lock = None
    if dist.main:
        from keydance.outputs import check_new_folder

        if run.exists() and not run.is_dir():
            raise KeydanceError("--out names an existing file; a run is a folder (choose a new name)", run)
        check_new_folder(run)  # its nearest existing folder can be written: nothing is made before
        try:
            run.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise KeydanceError(f"cannot make the run folder ({err.strerror or err})", run) from None
        lock = hold_run_lock(run)
        for stale in run.glob(".checkpoint-*.pt.*.tmp"):  # half-written by a killed run
            stale.unlink(missing_ok=True)
    last_path = run / "checkpoint-last.pt"
    if resume:
        if not last_path.is_file():
            raise KeydanceError("--resume: no checkpoint-last.pt to resume from", run)
        return run, lock, load_checkpoint(last_path)
    if last_path.exists() and dist.main:
        raise KeydanceError("run folder already has a checkpoint; pass --resume or choose a new --out", run)
    return run, lock, None


@dataclass
class TrainingData:
    index: dict  # the cache's index.json
    skeleton: Skeleton
    train_clips: list  # with the tempo copies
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
    clips (with their tempo copies) and validation clips, and the training window sampler."""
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
    if tc.tempo:
        from dataclasses import replace

        from keydance.data.augment import retime_features

        train_clips = train_clips + [replace(c, name=f"{c.name}@x{s:g}", features=retime_features(c.features, skel, s))
                                     for s in tc.tempo for c in train_clips]
    sampler = WindowSampler(train_clips, skel, mirror=tc.mirror)
    if sampler.lengths.max() < tc.min_len_start + 2:
        raise KeydanceError("every training clip is shorter than the shortest transition", cache)
    return TrainingData(index, skel, train_clips, val_clips, sampler)


def initial_weights(cfg, data: TrainingData) -> dict:
    """The checkpoint of ``train.init_from`` (a fine-tune's start), refused unless its network
    config, skeleton and train/validation/test split are the run's."""
    from keydance.checkpoint import load_checkpoint

    path = cfg.train.init_from
    ck = load_checkpoint(path)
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
    freeze_except(net, cfg.train.trainable, cfg.source)  # before DDP, which then leaves the frozen weights out
    if cfg.train.compile:
        from keydance.model.compiled import compile_per_frame

        compile_per_frame(net)
    if not dist.ddp:
        return net, net
    from torch.nn.parallel import DistributedDataParallel

    return net, DistributedDataParallel(net, device_ids=[dist.device.index] if dist.device.type == "cuda" else None)


def freeze_except(net: torch.nn.Module, trainable: tuple[str, ...], source: str | None = None) -> None:
    """Leave only the top-level modules named in ``trainable`` to train (all when it is empty).
    A name that is not one of the network's modules with weights is refused, naming ``source``
    (the config file it came from), so that a typo cannot freeze the whole network."""
    if not trainable:
        return
    modules = {name for name, m in net.named_children() if any(True for _ in m.parameters())}
    unknown = [name for name in trainable if name not in modules]
    if unknown:
        raise KeydanceError(f"train.trainable: {', '.join(map(repr, unknown))} is not a part of this network "
                            f"with weights; choose from {', '.join(sorted(modules))}", source)
    for name, p in net.named_parameters():
        p.requires_grad_(name.split(".", 1)[0] in trainable)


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


def train(cfg, data: list[str], out: str, max_steps: int | None = None, resume: bool = False,
          device: str = "cpu", progress: bool = True, skeleton: str | None = None,
          family: ModelFamily | None = None, no_compile: bool = False,
          max_minutes: float | None = None) -> dict:
    """Train (or resume) a run in ``out``; returns a summary. Under torchrun, uses DDP.

    ``max_minutes`` stops this process after that much wall clock (the step in flight finishes,
    checkpoint-last is saved, ``--resume`` goes on from there): for time-limited machines.

    ``family`` defaults to the registry's for ``cfg``'s kind (``keydance.model.registry``).
    ``no_compile`` turns ``train.compile`` off, a resumed run's too (the numbers are the same to
    float tolerance; a resumed compiled run recompiles for every new shape at first)."""
    family = family or family_of(cfg.to_dict())
    dist = setup_distributed(device)
    run, lock, ck = open_run(out, resume, dist)
    if ck is not None:
        cfg = family.config_from_dict(ck["config"])
    if no_compile and hasattr(cfg.train, "compile"):
        cfg.train.compile = False
    set_seed(cfg.train.seed)
    td = load_training_data(cfg.train, data, run, skeleton, dist)
    if ck is not None and ck.get("split") and (ck["split"] != td.split or ck.get("excluded", {}) != td.excluded):
        raise KeydanceError("--resume: the data's train/validation/test split (or the stretches it leaves out of "
                            "training) is not the run's (prepare it with the run's split settings)", run)
    init = None
    if ck is None and getattr(cfg.train, "init_from", ""):
        init = initial_weights(cfg, td)
    net, model = build_network(family, cfg, td, ck or init, dist)
    opt = family.optimizer([p for p in net.parameters() if p.requires_grad], cfg)
    loop = TrainingLoop(family, cfg, dist, run, td, net, model, opt, restore(ck, opt, run / "checkpoint-last.pt"),
                        [str(d) for d in data])
    if ck is not None:
        check_resumed_teacher(ck, loop.teacher)
    if dist.main:
        start_run_logs(run, cfg, None if ck is None else loop.progress.step)
    loop.run(max_steps, progress, max_minutes)
    if dist.ddp:
        import torch.distributed as tdist

        tdist.barrier()
        tdist.destroy_process_group()
    if lock is not None:
        lock.close()
    p = loop.progress
    return {"step": p.step, "epoch": p.epoch, "best_val": p.best, "run": str(run)}


class TrainingLoop:
    """The steps of one training process, with logging, validation and checkpoints (rank 0)."""

    def __init__(self, family: ModelFamily, cfg, dist: Distributed, run: Path, data: TrainingData, net, model, opt,
                 progress: Progress, data_paths: list[str]):
        self.family, self.cfg, self.dist, self.data = family, cfg, dist, data
        self.net, self.model, self.opt, self.progress = net, model, opt, progress
        self.data_paths = data_paths
        self.last_path, self.best_path = run / "checkpoint-last.pt", run / "checkpoint-best.pt"
        self.metrics_log = run / "metrics.jsonl"
        tc = cfg.train
        self.curriculum = Curriculum(tc)
        self.per_epoch = tc.batches_per_epoch or max(1, data.sampler.num_windows(
            self.curriculum.lengths(progress.epoch)[1], tc.window_stride) // (tc.batch_size * dist.world))
        # Every rank knows the windows: under DDP the ranks share the validation.
        self.val_windows = validation_windows(data.val_clips, tc.val_lengths, tc.val_stride, tc.val_max_windows)
        self.val_features = [c.features for c in data.val_clips]
        self.t0 = self.t_rate = time.time()  # start of this process's training; of the current rate count
        self.frames_done = 0
        self.bar = None  # the progress bar (rank 0, when asked for)
        self.teacher = FollowTeacher(tc.vfac_teacher, data.skeleton, dist.device) if tc.vfac_teacher else None

    def checkpoint(self) -> dict:
        """Everything a checkpoint holds: weights, optimiser, config, skeleton, progress,
        RNG, data statistics, the demo's example clip, the split."""
        p, tc, index, cur = self.progress, self.cfg.train, self.data.index, self.curriculum
        curriculum = dict(zip(("min_len", "max_len"), cur.lengths(p.epoch)))
        curriculum.update(batch_in_epoch=p.batch_in_epoch, per_epoch=self.per_epoch,
                          beta=self.family.beta(self.cfg, cur, p.epoch))
        return {
            "model": self.net.state_dict(), "optimizer": self.opt.state_dict(), "config": self.cfg.to_dict(),
            "skeleton": self.data.skeleton.to_dict(), "feature_version": FEATURE_VERSION,
            "step": p.step, "epoch": p.epoch, "curriculum": curriculum,
            "rng": {"torch": torch.get_rng_state(), "numpy_seed": tc.seed}, "best_val": p.best,
            "data_stats": _control_stats(index),
            "examples": _examples(self.data.train_clips, self.data.skeleton, index),
            "wall_time_s": self.wall_s(), "machine": machine(), "data": self.data_paths,
            "split": self.data.split, "excluded": self.data.excluded,
            **({} if self.teacher is None else {"teacher_sha256": self.teacher.sha256}),
        }

    def wall_s(self) -> float:
        return self.progress.wall + (time.time() - self.t0)

    def log_line(self, rec: dict) -> None:
        if self.dist.main:
            with open(self.metrics_log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")

    def run(self, max_steps: int | None, progress: bool, max_minutes: float | None = None) -> None:
        """Train until the curriculum (or step budget) ends, ``max_steps`` or ``max_minutes`` of
        wall clock, or a SIGTERM / Ctrl-C arrives (the step in flight finishes); save the last
        checkpoint."""
        p = self.progress
        self.t0 = time.time()
        if self.dist.main and progress:
            from tqdm import tqdm

            self.bar = tqdm(total=max_steps, initial=p.step, desc=self.family.label, unit="step", dynamic_ncols=True)
        self.model.train()
        self.frames_done, self.t_rate = 0, time.time()
        with stop_signals() as stop:
            while not self.curriculum.done(p.epoch, p.step) and (max_steps is None or p.step < max_steps):
                length, beta, losses = self.step()
                self.after_step(length, beta, losses)
                late = max_minutes is not None and time.time() - self.t0 > 60.0 * max_minutes
                why = self.should_stop(late, bool(stop))
                if why:
                    log.info("stopping at step %d: %s (resume with --resume)", p.step,
                             f"--max-minutes {max_minutes:g} reached" if why == "late" else f"{stop[0]} received")
                    break
        if self.dist.main:
            self.save(best=not self.best_path.exists())
        if self.bar is not None:
            self.bar.close()

    def should_stop(self, late: bool, signalled: bool) -> str:
        """"late", "signal" or "": under DDP the ranks agree (rank 0's clock, any rank's signal;
        one small all-reduce a step, on the host: gloo, over ``host_group`` beside nccl), so every
        rank stops after the same step."""
        if self.dist.ddp:
            import torch.distributed as tdist

            flags = torch.tensor([float(late and self.dist.main), float(signalled)])
            tdist.all_reduce(flags, op=tdist.ReduceOp.MAX, group=self.dist.host_group)
            late, signalled = bool(flags[0].item()), bool(flags[1].item())
        return "late" if late else "signal" if signalled else ""

    def step(self) -> tuple[int, float, dict]:
        """One optimiser step on a batch drawn from (seed, rank, step) alone: (length, beta, losses)."""
        p, tc, cfg, dev = self.progress, self.cfg.train, self.cfg, self.dist.device
        min_len, max_len = self.curriculum.lengths(p.epoch)
        rng = np.random.default_rng([tc.seed, self.dist.rank, p.step])
        length = int(rng.integers(min_len, max_len + 1))
        length = int(min(length, self.data.sampler.lengths.max() - 1))
        arrays = self.data.sampler.sample(rng, tc.batch_size, length)
        n_fast = round(tc.fast_share * tc.batch_size)
        if n_fast:
            fast = self.data.sampler.sample_fast(rng, n_fast, length, tc.fast_top, tc.fast_parts)
            arrays = {k: np.concatenate([fast[k], v[n_fast:]]) for k, v in arrays.items()}
        if tc.vfac_aug:
            arrays = scale_factor_controls(arrays, rng, tc.vfac_aug, tuple(tc.vfac_aug_scale), tc.vfac_aug_limbs,
                                           tc.vfac_aug_arrival, tc.vfac_aug_weight)
            if self.teacher is not None:
                arrays = self.teacher(arrays, arrays["gt_weight"] == 0)
        batch = to_torch(arrays, dev)
        gen = torch.Generator(device=dev).manual_seed(int(rng.integers(2**62)))
        beta = self.family.beta(cfg, self.curriculum, p.epoch)
        pred = self.model(batch, beta=beta, generator=gen)
        losses = self.family.losses(pred, batch, self.net, cfg)
        for name, value in sorted(losses.items(), key=lambda kv: kv[0] == "total"):  # name a term first
            if not torch.isfinite(value):
                raise KeydanceError(f"training stopped: loss term {name!r} is not finite at step {p.step + 1}; "
                                    f"the last good checkpoint is kept", self.last_path)
        self.opt.zero_grad(set_to_none=True)
        for group in self.opt.param_groups:
            group["lr"] = self.curriculum.lr(p.step)
        losses["total"].backward()
        if tc.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), tc.grad_clip)
        self.opt.step()
        p.step += 1
        p.batch_in_epoch += 1
        return length, beta, losses

    def after_step(self, length: int, beta: float, losses: dict) -> None:
        """Log, count the epoch, then validate and checkpoint when due."""
        p, tc = self.progress, self.cfg.train
        self.frames_done += tc.batch_size * length * self.dist.world
        if p.step % tc.log_every == 0 or p.step == 1:
            rate = self.frames_done / max(time.time() - self.t_rate, 1e-9)
            self.log_line(dict(step=p.step, epoch=p.epoch, length=length, beta=round(beta, 4),
                               frames_per_s=round(rate, 1),
                               **{k: round(float(v.detach()), 6) for k, v in losses.items()}))
            self.frames_done, self.t_rate = 0, time.time()
            if self.bar is not None:
                self.bar.set_postfix(loss=f"{float(losses['total']):.3f}", ep=p.epoch, len=length, fps=f"{rate:.0f}")
        if self.bar is not None:
            self.bar.update(1)
        epoch_end = p.batch_in_epoch >= self.per_epoch
        if epoch_end:
            p.epoch += 1
            p.batch_in_epoch = 0
        if (p.step % tc.val_every == 0) if tc.val_every else epoch_end:
            self.validate(epoch_end)
        elif p.step % tc.checkpoint_every == 0 and self.dist.main:
            self.save()

    def validate(self, epoch_end: bool) -> None:
        """Validate (when there are validation clips; every rank a share of the windows), log
        it and save last (and best) on rank 0."""
        p = self.progress
        val = None
        if self.val_windows:
            val = validate(self.net, self.data.skeleton, self.val_features, self.val_windows, self.dist.device,
                           self.dist.rank, self.dist.world)
        if val is not None:
            self.log_line({"step": p.step, "epoch": p.epoch - int(epoch_end), "wall_s": round(self.wall_s(), 1),
                           "validation": {str(k): v for k, v in val.items()}})
        if self.dist.main:
            improved = val is not None and val["mean_LRP"] < p.best
            p.best = val["mean_LRP"] if improved else p.best
            self.save(best=improved)

    def save(self, best: bool = False) -> None:
        """RUN/checkpoint-last.pt, and with ``best`` RUN/checkpoint-best.pt too."""
        state = self.checkpoint()
        save_checkpoint(state, self.last_path)
        if best:
            save_checkpoint(state, self.best_path)


@contextmanager
def stop_signals():
    """While training: the first SIGTERM or SIGINT (Ctrl-C) asks for a stop after the step in
    flight, so checkpoint-last holds every step done (a kill would lose up to checkpoint_every
    steps); the list yielded gets the signal's name. A second SIGINT interrupts at once."""
    got: list[str] = []
    if threading.current_thread() is not threading.main_thread():  # only a main thread may set handlers
        yield got
        return

    def ask(signum, frame):
        if got and signum == signal.SIGINT:
            raise KeyboardInterrupt
        got.append(signal.Signals(signum).name)

    old = {sig: signal.signal(sig, ask) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield got
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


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
    start = c.piece[0] if c.piece else 0
    return {"name": c.name, "split": "train", "start": start, "positions": torch.tensor(pos, dtype=torch.float32),
            "fps": fps}
