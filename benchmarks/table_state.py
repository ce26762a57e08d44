"""Carry the full-budget comparison table (``BUDGET=full bash benchmarks/train_table.sh``) across
sessions: its seven rows take about ten hours on the 2-core CPU, more than one session, and a
run folder does not survive a session.

    python benchmarks/table_state.py status  [RUNS_DIR] [--docs DIR] [--tar FILE]
    python benchmarks/table_state.py save    [RUNS_DIR] [--docs DIR] [--tar FILE]
    python benchmarks/table_state.py restore [RUNS_DIR] [--docs DIR] [--tar FILE]

A row is *done* when its scores are in docs/eval-table-full/rows/ROW (``BUDGET=full bash
benchmarks/eval_table.sh`` writes them, with the row's training log in docs/eval-table-full/curves);
*finished* when its training reached the configured steps; else *at step S* or *not started*.
``save`` packs every row that is started and not finished (its checkpoint-last.pt with the
optimiser, its checkpoint-best.pt slimmed, metrics.jsonl, config.json) into one file,
checkpoints/resume/table-full.tar (about 19 MB for one row), replacing the last one, and
removes that file when nothing is left to carry; it refuses a finished row that is not scored
yet. ``restore`` unpacks it into RUNS_DIR (train_table.sh does this itself), never over a row
folder that is already there.
"""

from __future__ import annotations

import argparse
import json
import sys
import tarfile
import tempfile
from pathlib import Path

ROWS = ("whole", "one_lstm", "condition_fc", "one_decoder", "no_vfac", "no_key_loss", "rmi")
TAR = Path("checkpoints/resume/table-full.tar")
DOCS = Path("docs/eval-table-full")
CARRIED = ("checkpoint-last.pt", "checkpoint-best.pt", "metrics.jsonl", "config.json")


def row_state(runs: Path, name: str, docs: Path = DOCS) -> tuple[str, int | None]:
    """("done" | "finished" | "started" | "absent", the step reached or None)."""
    if (docs / "rows" / name / "results.json").is_file():
        return "done", None
    last = runs / name / "checkpoint-last.pt"
    if not last.is_file():
        return "absent", None
    from keydance.checkpoint import load_checkpoint

    ck = load_checkpoint(last)
    step, steps = int(ck["step"]), int(ck["config"]["train"]["steps"])
    return ("finished" if step >= steps else "started"), step


def status(runs: Path, docs: Path, tar: Path) -> int:
    for name in ROWS:
        state, step = row_state(runs, name, docs)
        say = {"done": f"done (scored in {docs / 'rows'})",
               "finished": f"finished at step {step}, not scored yet",
               "started": f"at step {step}", "absent": "not started"}[state]
        print(f"{name}: {say}")
    print(f"resume file: {tar if tar.is_file() else 'none'}")
    return 0


def save(runs: Path, docs: Path, tar: Path) -> int:
    from keydance.checkpoint import slim_checkpoint

    carry, unscored = [], []
    for name in ROWS:
        state, step = row_state(runs, name, docs)
        if state == "finished":
            unscored.append(name)
        elif state == "started":
            if not (runs / name / "checkpoint-best.pt").is_file():
                print(f"table_state: {runs / name} has no checkpoint-best.pt yet (no validation); "
                      "train it past its first validation first", file=sys.stderr)
                return 2
            carry.append((name, step))
    if unscored:
        print(f"table_state: {', '.join(unscored)} finished training but not scored; run "
              "BUDGET=full bash benchmarks/eval_table.sh first", file=sys.stderr)
        return 2
    if not carry:
        tar.unlink(missing_ok=True)
        print(f"nothing to carry; {tar} removed")
        return 0
    tar.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        part = tar.with_name(tar.name + ".part")
        with tarfile.open(part, "w") as pack:
            for name, _ in carry:
                for f in CARRIED:
                    src = runs / name / f
                    if f == "checkpoint-best.pt":  # inference only: the optimiser state is not needed
                        src = Path(tmp) / f"{name}-best.pt"
                        slim_checkpoint(runs / name / f, src)
                    pack.add(src, arcname=f"{name}/{f}")
        part.replace(tar)
    rows = ", ".join(f"{n} at step {s}" for n, s in carry)
    print(f"{tar}: {rows} ({tar.stat().st_size / 1e6:.1f} MB)")
    return 0


def restore(runs: Path, docs: Path, tar_path: Path) -> int:
    if not tar_path.is_file():
        print(f"no {tar_path}: nothing to restore")
        return 0
    with tarfile.open(tar_path) as tar:
        members = tar.getmembers()
        names = sorted({Path(m.name).parts[0] for m in members})
        for m in members:
            parts = Path(m.name).parts
            if not m.isfile() or len(parts) != 2 or parts[0] not in ROWS or parts[1] not in CARRIED:
                print(f"table_state: {tar_path} holds an unexpected entry {m.name!r}", file=sys.stderr)
                return 2
        for name in names:
            if (runs / name).exists():
                print(f"{runs / name} is already there; kept (not restored from {tar_path})")
                continue
            (runs / name).mkdir(parents=True)
            for m in members:
                if Path(m.name).parts[0] == name:
                    (runs / m.name).write_bytes(tar.extractfile(m).read())
            step = json.loads((runs / name / "metrics.jsonl").read_text().splitlines()[-1]).get("step")
            print(f"restored {runs / name} (log to step {step})")
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", choices=("status", "save", "restore"))
    ap.add_argument("runs", nargs="?", default="runs/table-full", type=Path)
    ap.add_argument("--docs", default=DOCS, type=Path, help=f"where rows are scored (default {DOCS})")
    ap.add_argument("--tar", default=TAR, type=Path, help=f"the resume file (default {TAR})")
    a = ap.parse_args(argv)
    return {"status": status, "save": save, "restore": restore}[a.command](a.runs, a.docs, a.tar)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
