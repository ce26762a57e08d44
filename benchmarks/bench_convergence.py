"""Time to quality: the shipped model's training recipe against the fast one, on this machine.

Both runs train the same `cpu` preset network (topology and widths unchanged) on the same
prepared data with the same seed, one thread each, side by side on the two cores (so each sees
the same machine; ``--sequential`` runs them one after the other instead). The baseline is the
recipe the shipped `melody.pt` was trained with (``configs/melody-prior.json``: the full length
curriculum of 66 epochs of 16 batches of 64, constant lr 1e-3, validation after every epoch)
on the plain step (``--reference-step``). The target is the baseline's validation LRP at N = 50
after its last step (1,056); the time of each run is the training wall clock, validation
included, at its first validation at or below the target.

    .venv/bin/python benchmarks/bench_convergence.py [--data ../shared/data/melody] [--out runs/convergence]

Prints both curves (step, seconds, validation LRP at N = 50) and the two times with their ratio;
writes OUT/convergence.png. About 40 minutes on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def curve(run: Path, length: str = "50") -> list[tuple[int, float, float]]:
    """(step, wall seconds, validation LRP at N = length) of every validation of a run."""
    out = []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if "validation" in rec and length in rec["validation"]:
            out.append((rec["step"], rec["wall_s"], rec["validation"][length]["LRP"]))
    return out


def first_at(points, target: float):
    return next(((s, t, v) for s, t, v in points if v <= target), None)


def launch(name: str, config: str, cache: Path, out: Path, seed: int, extra: list[str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "keydance", "train", "--preset", "cpu", "--config", config, "--data", str(cache),
           "--out", str(out / name), "--threads", "1", "--seed", str(seed), "--quiet", *extra]
    print(f"{name}: {' '.join(cmd[1:])}", flush=True)
    log = open(out / f"{name}.log", "w")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)


def plot(runs: dict, target: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, pts in runs.items():
        ax.plot([t / 60 for _, t, _ in pts], [v for _, _, v in pts], "o-", ms=2, label=name)
    ax.axhline(target, color="grey", ls="--", lw=1, label=f"target {target:.2f} cm")
    ax.set_xlabel("training wall clock (min, one thread)")
    ax.set_ylabel("validation LRP at N = 50 (cm)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "melody"))
    ap.add_argument("--out", default=str(REPO / "runs" / "convergence"))
    ap.add_argument("--baseline-config", default=str(REPO / "configs" / "melody-prior.json"))
    ap.add_argument("--config", default=str(REPO / "configs" / "melody-fast.json"), help="the new recipe")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sequential", action="store_true", help="one run after the other, not side by side")
    args = ap.parse_args()
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        sys.exit(f"bench_convergence: {out} is not empty; choose a new --out")
    out.mkdir(parents=True, exist_ok=True)
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, python {platform.python_version()}")
    cache = out / "cache"
    subprocess.run([sys.executable, "-m", "keydance", "prepare", args.data, "-o", str(cache), "--quiet"],
                   check=True, cwd=REPO)
    arms = {"baseline": (args.baseline_config, ["--reference-step"]), "new": (args.config, [])}
    wall = {}
    if args.sequential:
        for name, (config, extra) in arms.items():
            t = time.time()
            if launch(name, config, cache, out, args.seed, extra).wait():
                sys.exit(f"bench_convergence: the {name} run failed; see {out / (name + '.log')}")
            wall[name] = time.time() - t
    else:
        t = time.time()
        procs = {name: launch(name, config, cache, out, args.seed, extra) for name, (config, extra) in arms.items()}
        for name, p in procs.items():
            if p.wait():
                sys.exit(f"bench_convergence: the {name} run failed; see {out / (name + '.log')}")
            wall[name] = time.time() - t
    runs = {name: curve(out / name) for name in arms}
    target = runs["baseline"][-1][2]
    for name, pts in runs.items():
        print(f"\n{name} ({arms[name][0]}): step, training s, validation LRP@50")
        for s, t, v in pts:
            print(f"  {s:5d} {t:8.1f} {v:7.2f}")
        print(f"  whole process: {wall[name]:.0f} s")
    base, new = first_at(runs["baseline"], target), first_at(runs["new"], target)
    print(f"\ntarget: validation LRP@50 {target:.2f} cm (the baseline after step {runs['baseline'][-1][0]})")
    print(f"baseline reaches it at step {base[0]} after {base[1]:.0f} s")
    if new is None:
        best = min(v for _, _, v in runs["new"])
        print(f"new recipe: does not reach it (best {best:.2f} cm); ratio < 1")
        code = 1
    else:
        print(f"new recipe reaches it at step {new[0]} after {new[1]:.0f} s")
        print(f"ratio (baseline time / new time): {base[1] / new[1]:.2f}")
        code = 0
    plot(runs, target, out / "convergence.png")
    print(f"curves: {out / 'convergence.png'}")
    return code


if __name__ == "__main__":
    sys.exit(main())
