"""Whole-process wall time of `keydance convert` on a raw Cyprus clip beside an independent BVH
reader (bvhio 1.5.4, `bvhio.readAsHierarchy`) on the same file, in fresh subprocesses (start-up
and imports included), best of several runs. Exits 1 if keydance is not at least 3x faster.

    .venv/bin/python benchmarks/bench_convert.py [--runs N] [BVH]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO.parent / "shared" / "data" / "cyprus" / "raw" / "Andria_Afraid_v1.bvh"
REQUIRED_SPEEDUP = 3.0


def best_time(cmd: list[str], runs: int) -> float:
    best = float("inf")
    for _ in range(runs):
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        elapsed = time.perf_counter() - start
        if proc.returncode != 0:
            sys.exit(f"command failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr}")
        best = min(best, elapsed)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bvh", nargs="?", default=str(DEFAULT))
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    bvh = Path(args.bvh)
    if not bvh.is_file():
        sys.exit(f"no such file: {bvh}")
    script = Path(sys.executable).parent / "keydance"
    keydance = [str(script)] if script.is_file() else [sys.executable, "-m", "keydance"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "tmp.npz"
        kd_cmd = keydance + ["convert", str(bvh), "-o", str(out)]
        bvhio_cmd = [sys.executable, "-c", "import sys, bvhio; bvhio.readAsHierarchy(sys.argv[1])", str(bvh)]
        # one untimed run each warms the OS file cache
        best_time(kd_cmd, 1)
        best_time(bvhio_cmd, 1)
        kd = best_time(kd_cmd, args.runs)
        ref = best_time(bvhio_cmd, args.runs)
    ratio = ref / kd
    print(f"machine:  {platform.platform()}, {platform.machine()}, {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()}")
    print(f"file:     {bvh} ({bvh.stat().st_size / 1e6:.1f} MB)")
    print(f"keydance convert -> .npz        best of {args.runs}: {kd:.3f} s")
    print(f"bvhio.readAsHierarchy (1.5.4)   best of {args.runs}: {ref:.3f} s")
    print(f"ratio:    keydance is {ratio:.2f}x faster (required: {REQUIRED_SPEEDUP:.0f}x)")
    return 0 if ratio >= REQUIRED_SPEEDUP else 1


if __name__ == "__main__":
    sys.exit(main())
