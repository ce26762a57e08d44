"""Generation speed: milliseconds per generated frame at batch 1 and frames per second at batch
256, on CPU (and on CUDA when available), for a checkpoint (default: the shipped melody model),
through ``keydance.synthesis.inference.generate`` on real requests, with and without the
velocity-factor following step (on by default in keydance). The paper reports 8.5 ms per frame
on an RTX 2080 Ti.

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


def real_requests(skel, B: int, N: int, data: Path) -> list:
    """B transitions of N frames from one held-out melody clip, its own controls (SPEC 7)."""
    from keydance.features import motion_features
    from keydance.synthesis.inference import requests_from_motion
    from keydance.io import load_motion

    m = load_motion(data, skeleton=skel)
    pos = m.select(skel.joints)
    k1 = [(25 * i) % (len(pos) - N - 1) for i in range(B)]
    return requests_from_motion(pos, motion_features(m, skel), k1, N)


def time_generation(net, skel, reqs, device, repeats: int, follow: bool) -> float:
    """Best wall time of ``inference.generate`` (canonical frame, network, keyframe ramp and,
    with ``follow``, the velocity-factor following step) over ``repeats`` calls."""
    from keydance.synthesis.inference import generate

    generate(net, reqs, skel, device=device, follow=follow)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        generate(net, reqs, skel, device=device, follow=follow)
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
    ap.add_argument("--clip", default=str(REPO.parent / "shared" / "data" / "melody" / "DANCE_W_11"),
                    help="a clip of the checkpoint's skeleton to cut the requests from")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    ck = load_checkpoint(args.checkpoint)
    print(f"machine: {platform.machine()} {platform.processor()} {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; checkpoint {args.checkpoint} (preset {ck['config']['preset']})")
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    print(f"requests: N = {args.length} transitions of {args.clip}")
    print("| device | batch | following step | ms per frame | frames/s |")
    print("| --- | --- | --- | --- | --- |")
    for dev in devices:
        net, _, skel = build_model(ck)
        net.to(dev)
        name = torch.cuda.get_device_name() if dev.type == "cuda" else "cpu"
        for B in (1, 256):
            reqs = real_requests(skel, B, args.length, Path(args.clip))
            for follow in (False, True):
                dt = time_generation(net, skel, reqs, dev, args.repeats, follow)
                print(f"| {name} | {B} | {'on' if follow else 'off'} | {dt / (B * args.length) * 1000:.3f} | "
                      f"{B * args.length / dt:,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
