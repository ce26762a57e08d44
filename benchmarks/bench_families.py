"""The model families side by side: the paper's recurrent network ("keydance") and the whole-window
Transformer ("transformer"), each trained from scratch for the same wall-clock time on the same
prepared data, each with its own shipped recipe's first stage and its fastest process layout on
the cores given (``--cores K``, all of them by default: the paper's network as K DDP processes of
one thread, as configs/melody/train.sh runs it on 2 cores; the Transformer as one process of K
threads). Prints validation LRP at N = 10 / 50 / 150
against elapsed seconds for both (the training loop's own validation: the same validation
windows for both), and draws it.

    .venv/bin/python benchmarks/bench_families.py --data cache/melody [--minutes 10]
        [--cores K] [--out runs/families] [--plot runs/families/families.png]
        [--families keydance transformer]

The runs are kept in --out (their metrics.jsonl and checkpoints); a family whose run there is
already complete is read, not trained again.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LENGTHS = ("10", "50", "150")

#: family -> (the recipe's config, extra train flags, validation every so many steps, whether it
#: runs as one DDP process per core)
RECIPES = {
    "keydance": (REPO / "configs" / "melody" / "1-curriculum.json", ["--ablation", "no_key_loss"], 48, True),
    "transformer": (REPO / "configs" / "transformer" / "melody.json", ["--method", "transformer"], 200, False),
}


def train(family: str, data: str, run: Path, minutes: float, cores: int) -> None:
    """Train ``family`` from scratch into ``run`` for ``minutes`` of wall clock on ``cores`` cores
    (its validation made more frequent so that the curve has points)."""
    config, flags, every, ddp = RECIPES[family]
    procs = cores if ddp else 1
    cfg = json.loads(config.read_text())
    cfg.setdefault("train", {})["val_every"] = every
    cfg["train"]["val_lengths"] = [int(n) for n in LENGTHS]
    run.mkdir(parents=True, exist_ok=True)
    cfg_file = run.parent / f"{family}.json"
    cfg_file.write_text(json.dumps(cfg))
    keydance = [sys.executable, "-m", "keydance"]
    threads = max(cores // procs, 1)
    if procs > 1:
        keydance = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs),
                    "-m", "keydance"]
    cmd = keydance + ["train", "--preset", "cpu", "--config", str(cfg_file), "--data", data, "--out", str(run),
                      "--max-minutes", str(minutes), "--threads", str(threads), "--quiet", *flags]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(REPO))
    print(f"training {family} for {minutes:g} min: {' '.join(cmd[1:])}", flush=True)
    subprocess.run(cmd, check=True, env=env)
    (run / "done").write_text(f"{minutes}\n")


def curve(run: Path) -> list[dict]:
    """The run's validation records: elapsed seconds, step and LRP per length."""
    out = []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if "validation" in rec:
            out.append({"wall_s": rec["wall_s"], "step": rec["step"],
                        **{n: rec["validation"][n]["LRP"] for n in LENGTHS}})
    return out


def plot(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(LENGTHS), figsize=(4 * len(LENGTHS), 3.4), sharex=True)
    for ax, n in zip(axes, LENGTHS):
        for family, pts in curves.items():
            ax.plot([p["wall_s"] / 60 for p in pts], [p[n] for p in pts], marker=".", label=family)
        ax.set_title(f"N = {n}")
        ax.set_xlabel("minutes of training")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("validation LRP (cm)")
    axes[0].legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a prepared cache (keydance prepare) or data folders")
    ap.add_argument("--minutes", type=float, default=10.0, help="wall clock per family")
    ap.add_argument("--out", default=str(REPO / "runs" / "families"))
    ap.add_argument("--plot", help="PNG (default OUT/families.png)")
    ap.add_argument("--families", nargs="+", choices=tuple(RECIPES), default=list(RECIPES))
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 1, help="cores each family trains on")
    args = ap.parse_args()
    out = Path(args.out)
    curves = {}
    for family in args.families:
        run = out / family
        if not (run / "done").is_file():
            if run.exists() and any(run.iterdir()):
                print(f"{run} holds an unfinished run: remove it first", file=sys.stderr)
                return 2
            train(family, args.data, run, args.minutes, args.cores)
        curves[family] = curve(run)
    print(f"\nvalidation LRP (cm) against elapsed training time, {args.minutes:g} min per family on {args.cores} "
          f"core(s) of {os.cpu_count()}")
    print("| family | elapsed s | step | N = 10 | N = 50 | N = 150 |")
    print("| --- | --- | --- | --- | --- | --- |")
    for family, pts in curves.items():
        for p in pts:
            print(f"| {family} | {p['wall_s']:.0f} | {p['step']} | " + " | ".join(f"{p[n]:.2f}" for n in LENGTHS) + " |")
    print("\nat the end:")
    for family, pts in curves.items():
        if pts:
            p = pts[-1]
            print(f"  {family}: " + ", ".join(f"N = {n}: {p[n]:.2f}" for n in LENGTHS) + f" (step {p['step']})")
    path = Path(args.plot) if args.plot else out / "families.png"
    plot(curves, path)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
