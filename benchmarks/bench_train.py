"""Training throughput on this machine: frames per second of forward + backward + Adam for both
presets, and the wall time of one curriculum epoch of the cpu preset (its mean length).

    .venv/bin/python benchmarks/bench_train.py [--data ../shared/data/melody] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from keydance.data.cache import load_clips, prepare
from keydance.data.windows import WindowSampler, to_torch, window_stats
from keydance.training.losses import compute_losses
from keydance.model import KeydanceNet, preset
from keydance.skeleton import Skeleton
from keydance.training.curriculum import Curriculum

REPO = Path(__file__).resolve().parents[1]


def step_time(cfg, net, sampler, rng, length: int, repeats: int) -> float:
    opt = torch.optim.Adam(net.parameters(), lr=cfg.train.lr)
    times = []
    for r in range(repeats + 1):
        batch = to_torch(sampler.sample(rng, cfg.train.batch_size, length))
        t = time.perf_counter()
        pred = net(batch, beta=0.5)
        loss = compute_losses(pred, batch, net, cfg.loss, batch["bones"])["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if r:  # the first step warms up
            times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "melody"))
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {platform.machine()} {platform.processor()} {os.cpu_count()} cores, "
          f"python {platform.python_version()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    with tempfile.TemporaryDirectory() as tmp:
        index = prepare([args.data], Path(tmp) / "cache", progress=False)
        skel = Skeleton.from_dict(index["skeleton"])
        clips = load_clips(Path(tmp) / "cache", index, split="train")
    sampler = WindowSampler(clips, skel)
    rng = np.random.default_rng(0)
    stats = window_stats(sampler, rng, preset("cpu").model.window // 2)
    print("| preset | parameters | batch | length | s/step | frames/s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in ("cpu", "paper"):
        cfg = preset(name)
        torch.manual_seed(0)
        net = KeydanceNet(cfg.model, skel)
        net.set_stats(stats)
        dt = step_time(cfg, net, sampler, rng, args.length, args.repeats if name == "cpu" else 1)
        fps = cfg.train.batch_size * args.length / dt
        params = sum(p.numel() for p in net.parameters())
        print(f"| {name} | {params:,} | {cfg.train.batch_size} | {args.length} | {dt:.2f} | {fps:,.0f} |")
        if name == "cpu":
            cur = Curriculum(cfg.train)
            epochs = [e for e in range(200) if not cur.done(e)]
            mean_len = np.mean([np.mean(cur.lengths(e)) for e in epochs])
            t_epoch = cfg.train.batches_per_epoch * cfg.train.batch_size * mean_len / fps
            print(f"cpu preset: {len(epochs)} curriculum epochs of {cfg.train.batches_per_epoch} batches, mean "
                  f"length {mean_len:.1f}: about {t_epoch:.0f} s per epoch, {t_epoch * len(epochs) / 60:.0f} min "
                  f"for the whole curriculum (at this throughput, without validation)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
