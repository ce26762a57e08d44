"""Generation speed: milliseconds per generated frame at batch 1 (and the marginal cost of one
more frame) and frames per second at batch 256, on CPU (and on CUDA when available), for one or
more checkpoints in one run (default: the shipped melody models, both families),
through ``keydance.synthesis.inference.generate`` on real requests, with and without the
velocity-factor following step (on by default in keydance). The paper reports 8.5 ms per frame
on an RTX 2080 Ti.

    .venv/bin/python benchmarks/bench_generate.py [--checkpoint CK ...] [--length 50] [--long 150]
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
#: The shipped melody models: the default and the paper's network beside it.
DEFAULT_CHECKPOINTS = (REPO / "checkpoints" / "melody.pt", REPO / "checkpoints" / "melody-paper-network.pt")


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


def family_rows(ck_path: str, devices, args) -> None:
    """One checkpoint's rows: per device, batch and following step, ms per frame, frames/s and at
    batch 1 the marginal cost of a frame (the time of N = --long less that of N = --length, per
    extra frame)."""
    ck = load_checkpoint(ck_path)
    kind = ck["config"].get("kind", "keydance")
    for dev in devices:
        net, _, skel = build_model(ck)
        net.to(dev)
        name = torch.cuda.get_device_name() if dev.type == "cuda" else "cpu"
        for B in (1, 256):
            reqs = real_requests(skel, B, args.length, Path(args.clip))
            longer = real_requests(skel, B, args.long, Path(args.clip)) if B == 1 else None
            for follow in (False, True):
                dt = time_generation(net, skel, reqs, dev, args.repeats, follow)
                marginal = "-"
                if longer is not None:
                    dt_long = time_generation(net, skel, longer, dev, args.repeats, follow)
                    marginal = f"{(dt_long - dt) / (args.long - args.length) * 1000:.3f}"
                print(f"| {Path(ck_path).name} ({kind}) | {name} | {B} | {'on' if follow else 'off'} | "
                      f"{dt / (B * args.length) * 1000:.3f} | {marginal} | {B * args.length / dt:,.0f} |", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", nargs="+", default=[str(p) for p in DEFAULT_CHECKPOINTS if p.is_file()],
                    help="one or more checkpoints, each its own rows (default: the shipped melody models)")
    ap.add_argument("--length", type=int, default=50)
    ap.add_argument("--long", type=int, default=150, help="the longer transition of the marginal cost")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--clip", default=str(REPO.parent / "shared" / "data" / "melody" / "DANCE_W_11"),
                    help="a clip of the checkpoint's skeleton to cut the requests from")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {platform.machine()} {platform.processor()} {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    print(f"requests: N = {args.length} (and {args.long} for the marginal cost) transitions of {args.clip}")
    print("| checkpoint | device | batch | following step | ms per frame | marginal ms per frame | frames/s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for path in args.checkpoint:
        family_rows(path, devices, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
