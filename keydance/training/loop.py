"""The training loop: length curriculum, scheduled sampling, validation, checkpoints, DDP.

It knows nothing of the network's insides: a batch goes in, the losses come out. Every random
draw of step s is a function of (seed, rank, s) alone, so a resumed run continues exactly as
the uninterrupted run would have.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from keydance.checkpoint import save_checkpoint
from keydance.data.augment import scale_factor_controls
from keydance.data.windows import to_torch
from keydance.errors import KeydanceError
from keydance.features import FEATURE_VERSION
from keydance.model.registry import ModelFamily, family_of
from keydance.training.curriculum import Curriculum
from keydance.training.data import TrainingData, control_stats, examples, load_training_data
from keydance.training.distil import Teacher, check_resumed_teacher, check_teacher
from keydance.training.distributed import Distributed, setup_distributed
from keydance.training.runs import machine, open_run, start_run_logs
from keydance.training.state import Progress, build_network, initial_weights, restore, set_seed
from keydance.training.validation import validate, validation_windows

log = logging.getLogger(__name__)


def train(cfg, data: list[str], out: str, max_steps: int | None = None, resume: bool = False,
          device: str = "cpu", progress: bool = True, skeleton: str | None = None,
          family: ModelFamily | None = None, no_compile: bool = False,
          max_minutes: float | None = None, teacher: Teacher | None = None) -> dict:
    """Train (or resume) a run in ``out``; returns a summary. Under torchrun, uses DDP.

    ``max_minutes`` stops this process after that much wall clock (the step in flight finishes,
    checkpoint-last is saved, ``--resume`` goes on from there): for time-limited machines.

    ``family`` defaults to the registry's for ``cfg``'s kind (``keydance.model.registry``).
    ``no_compile`` turns ``train.compile`` off, a resumed run's too (the numbers are the same to
    float tolerance; a resumed compiled run recompiles for every new shape at first).

    ``teacher``: the control-augmented windows' teacher, passed exactly when the config sets
    ``train.vfac_teacher`` (``keydance.synthesis.teacher.FollowTeacher``; ``keydance train``
    builds it)."""
    family = family or family_of(cfg.to_dict())
    dist = setup_distributed(device)
    run, lock, ck = open_run(out, resume, dist)
    if ck is not None:
        cfg = family.config_from_dict(ck["config"])
    check_teacher(cfg, teacher)
    if no_compile and hasattr(cfg.train, "compile"):
        cfg.train.compile = False
    set_seed(cfg.train.seed)
    td = load_training_data(cfg.train, data, run, skeleton, dist)
    if ck is not None and ck.get("split") and (ck["split"] != td.split or ck.get("excluded", {}) != td.excluded):
        raise KeydanceError("--resume: the data's train/validation/test split (or the stretches it leaves out of "
                            "training) is not the run's (prepare it with the run's split settings)", run)
    init = None
    if ck is None and getattr(cfg.train, "init_from", ""):
        init = initial_weights(cfg, td, family)
    net, model = build_network(family, cfg, td, ck or init, dist)
    opt = family.optimizer([p for p in net.parameters() if p.requires_grad], cfg)
    loop = TrainingLoop(family, cfg, dist, run, td, net, model, opt, restore(ck, opt, run / "checkpoint-last.pt"),
                        [str(d) for d in data], teacher)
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


def train_rmi(data: list[str] | str, out: str, max_steps: int | None = None, preset: str = "cpu",
              config=None, resume: bool = False, device: str = "cpu",
              progress: bool = True, skeleton: str | None = None, max_minutes: float | None = None) -> dict:
    """Train (or resume) an RMI run in ``out`` with the main model's loop and curriculum (same
    per-step random draws, same meaning of ``max_steps`` and ``max_minutes``); returns a summary.

    ``config`` (a ``keydance.baselines.rmi.RMIConfig``) overrides ``preset``. Writes RUN/config.json, RUN/metrics.jsonl and
    RUN/checkpoint-{last,best}.pt (``ck["config"]["kind"] == "rmi"``).
    """
    from keydance.baselines.rmi import FAMILY, rmi_preset

    data = [str(data)] if isinstance(data, (str, Path)) else [str(d) for d in data]
    cfg = config if config is not None else rmi_preset(preset)
    return train(cfg, data, out, max_steps=max_steps, resume=resume, device=device, progress=progress,
                 skeleton=skeleton, family=FAMILY, max_minutes=max_minutes)



class TrainingLoop:
    """The steps of one training process, with logging, validation and checkpoints (rank 0)."""

    def __init__(self, family: ModelFamily, cfg, dist: Distributed, run: Path, data: TrainingData, net, model, opt,
                 progress: Progress, data_paths: list[str], teacher: Teacher | None = None):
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
        self.teacher = teacher
        if teacher is not None:
            teacher.attach(data.skeleton, dist.device)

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
            "data_stats": control_stats(index),
            "examples": examples(self.data.train_clips, self.data.skeleton, index),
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
            fast = self.data.sampler.sample_fast(rng, n_fast, length, tc.fast_top)
            arrays = {k: np.concatenate([fast[k], v[n_fast:]]) for k, v in arrays.items()}
        if tc.vfac_aug:
            arrays = scale_factor_controls(arrays, rng, tc.vfac_aug, tuple(tc.vfac_aug_scale), tc.vfac_aug_arrival)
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
