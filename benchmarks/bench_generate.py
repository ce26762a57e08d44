"""Generation speed: milliseconds per generated frame at batch 1 and frames per second at batch
256, on CPU (and on CUDA when available), for a checkpoint (default: the shipped melody model).
The paper reports 8.5 ms per frame on an RTX 2080 Ti.

    .venv/bin/python benchmarks/bench_generate.py [--checkpoint checkpoints/melody.pt] [--length 50]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import torch

from keydance.checkpoint import build_model, load_checkpoint

REPO = Path(__file__).resolve().parents[1]


def random_batch(net, B: int, N: int, device) -> dict:
    g = torch.Generator().manual_seed(0)
    J = net.J
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    b = dict(local=r(B, N + 1, J - 1, 3) * 20 + net.local_mean, root=r(B, N + 1, 3) * 5,
             facing=r(B, N + 1) * 0.1, contacts=torch.zeros(B, N + 1, 4), vel=r(B, N + 1, J, 3),
             vfac=r(B, N + 1, 5).abs())
    return {k: v.to(device) for k, v in b.items()}


@torch.no_grad()
def time_generation(net, B: int, N: int, device, repeats: int) -> float:
    batch = random_batch(net, B, N, device)
    net(batch)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        net(batch)
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=str(REPO / "checkpoints" / "melody.pt"))
    ap.add_argument("--length", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    ck = load_checkpoint(args.checkpoint)
    print(f"machine: {platform.machine()} {platform.processor()} {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; checkpoint {args.checkpoint} (preset {ck['config']['preset']})")
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    print("| device | batch | ms per frame | frames/s |")
    print("| --- | --- | --- | --- |")
    for dev in devices:
        net, _, _ = build_model(ck)
        net.to(dev)
        name = torch.cuda.get_device_name() if dev.type == "cuda" else "cpu"
        for B in (1, 256):
            dt = time_generation(net, B, args.length, dev, args.repeats)
            print(f"| {name} | {B} | {dt / args.length * 1000:.3f} | {B * args.length / dt:,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
