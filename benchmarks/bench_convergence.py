"""Time to quality: the shipped model's training recipe against the fast one, on this machine.

Both runs train the same `cpu` preset network (topology and widths unchanged) on the same
prepared data with the same seed. The baseline is the plain recipe (``configs/melody-prior.json``: the full length curriculum of 66 epochs of 16
batches of 64, constant lr 1e-3, validation after every epoch) on the plain step
(``--reference-step``), one process of one thread. The new recipe
(``configs/melody-fast-compiled.json``): the same curriculum and effective batch of 64, as 2
processes of 32 under DDP (``--new-procs 2``, one thread each: both cores), the fast step with
its frame step compiled (``train.compile``; a fresh inductor cache, so the whole compile is
inside the measured time), learning rate 2e-3 after 48 warm-up steps, L_vfac in 3 cm/frame
(``loss.vfac_unit``), validation every 48 steps shared by the two processes, and after the
curriculum a cosine decay of the learning rate at the last lengths up to step 3,000. With more
than one new process the runs go one after the other, each alone on the machine;
``--new-procs 1`` runs both side by side, one core each (``--sequential`` for one after the
other). ``--config configs/melody-fast-ddp.json`` is the recipe measured at 2.49x before (eager,
lr 1e-3, validation on rank 0 alone).

The target is the baseline's validation LRP at N = 50 after its last step (1,056); the time of
each run is the training wall clock (validation included) at its first validation at or below
the target. The new run is stopped there; ``keydance train --resume --out OUT/new`` continues it.

    .venv/bin/python benchmarks/bench_convergence.py [--data ../shared/data/melody] [--out runs/convergence]

Prints both curves (step, seconds, validation LRP at N = 50) and the two times with their ratio;
writes OUT/convergence.png. About an hour on a 2-core CPU.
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
    log = run / "metrics.jsonl"
    if not log.exists():  # not written yet: a compiled run logs its first step after compiling
        return out
    for line in log.read_text().splitlines():
        rec = json.loads(line)
        if "validation" in rec and length in rec["validation"]:
            out.append((rec["step"], rec["wall_s"], rec["validation"][length]["LRP"]))
    return out


def first_at(points, target: float):
    return next(((s, t, v) for s, t, v in points if v <= target), None)


def launch(name: str, config: str, extra: list[str], cache: Path, out: Path, seed: int,
           procs: int = 1) -> subprocess.Popen:
    """One `keydance train` of one thread per process; procs > 1 runs it under torchrun (DDP)."""
    start = [sys.executable, "-m", "keydance"]
    if procs > 1:
        start = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}",
                 "-m", "keydance"]
    cmd = [*start, "train", "--preset", "cpu", "--config", config, "--data", str(cache),
           "--out", str(out / name), "--threads", "1", "--seed", str(seed), "--quiet", *extra]
    print(f"{name}: {' '.join(cmd[1:])}", flush=True)
    # A fresh inductor cache: a compiled recipe pays its whole compile inside its measured time.
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(out / f"{name}-inductor-cache"), "OMP_NUM_THREADS": "1"}
    with open(out / f"{name}.log", "w") as log:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=env)


def plot(runs: dict, target: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, pts in runs.items():
        ax.plot([t / 60 for _, t, _ in pts], [v for _, _, v in pts], "o-", ms=2, label=name)
    ax.axhline(target, color="grey", ls="--", lw=1, label=f"target {target:.2f} cm")
    ax.set_xlabel("training wall clock (min)")
    ax.set_ylabel("validation LRP at N = 50 (cm)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "melody"))
    ap.add_argument("--out", default=str(REPO / "runs" / "convergence"))
    ap.add_argument("--baseline-config", default=str(REPO / "configs" / "melody-prior.json"))
    ap.add_argument("--config", default=str(REPO / "configs" / "melody-fast-compiled.json"), help="the new recipe")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sequential", action="store_true",
                    help="one run after the other, not side by side (implied by --new-procs > 1)")
    ap.add_argument("--new-procs", type=int, default=2,
                    help="processes of the new run, one thread each (DDP over the cores, after the baseline; "
                         "the config's train.batch_size is the per-process share); 1 = side by side")
    ap.add_argument("--report", action="store_true",
                    help="print the curves, times and ratio of the runs already in --out (a finished or "
                         "interrupted benchmark), training nothing")
    args = ap.parse_args()
    args.sequential = args.sequential or args.new_procs > 1
    out = Path(args.out)
    arms = {"baseline": (args.baseline_config, ["--reference-step"]), "new": (args.config, [])}
    if args.report:
        return report(out, tuple(arms))
    if out.exists() and any(out.iterdir()):
        sys.exit(f"bench_convergence: {out} is not empty; choose a new --out")
    out.mkdir(parents=True, exist_ok=True)
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"baseline: one process of one thread; new: {args.new_procs} process(es) of one thread; "
          f"{'one after the other, each alone on the machine' if args.sequential else 'side by side'}")
    cache = out / "cache"
    subprocess.run([sys.executable, "-m", "keydance", "prepare", args.data, "-o", str(cache), "--quiet"],
                   check=True, cwd=REPO)
    base_proc = launch("baseline", *arms["baseline"], cache, out, args.seed)
    if args.sequential and base_proc.wait():
        sys.exit(f"bench_convergence: the baseline run failed; see {out / 'baseline.log'}")
    new_proc = launch("new", *arms["new"], cache, out, args.seed, procs=args.new_procs)
    # The new recipe may train on past the target (its step budget is the long run's): it is
    # stopped once the baseline has set the target and the new run has reached it, or once it
    # has trained as long as the baseline did without reaching it.
    try:
        while True:
            time.sleep(5)
            if base_proc.poll() not in (None, 0):
                sys.exit(f"bench_convergence: the baseline run failed; see {out / 'baseline.log'}")
            done_new = new_proc.poll() is not None
            if done_new and new_proc.returncode:
                sys.exit(f"bench_convergence: the new run failed; see {out / 'new.log'}")
            if base_proc.poll() is None:
                continue
            base_curve, new_curve = curve(out / "baseline"), curve(out / "new")
            target, base_time = base_curve[-1][2], base_curve[-1][1]
            if done_new or first_at(new_curve, target) or (new_curve and new_curve[-1][1] > base_time):
                break
    except BaseException:  # a failure or ^C here must not leave a run training unwatched
        for proc in (base_proc, new_proc):
            if proc.poll() is None:
                proc.terminate()
        raise
    if not done_new:
        new_proc.terminate()  # its last checkpoint stays: `keydance train --resume --out OUT/new` goes on
        new_proc.wait()
    return report(out, tuple(arms))


def report(out: Path, names: tuple[str, ...]) -> int:
    """Print the curves of the runs OUT/<name> (baseline and new), the target, both times and
    their ratio; draw OUT/convergence.png."""
    runs = {name: curve(out / name) for name in names}
    for name, pts in runs.items():
        print(f"\n{name} (resolved config: {out / name / 'config.json'}): step, training s, validation LRP@50")
        for s_, t, v in pts:
            print(f"  {s_:5d} {t:8.1f} {v:7.2f}")
    if not runs["baseline"] or not runs["new"]:
        print("no curve to compare yet")
        return 1
    target = runs["baseline"][-1][2]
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
