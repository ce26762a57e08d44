"""``keydance plot-training RUN``: loss terms and validation curves of a run, to a PNG."""

from __future__ import annotations

import json
from pathlib import Path

from keydance.errors import KeydanceError, atomic_write

TERMS = ("total", "rec", "con", "root", "key", "vfac")


def read_metrics(run: str | Path) -> tuple[list[dict], list[dict]]:
    path = Path(run) / "metrics.jsonl"
    if not path.is_file():
        raise KeydanceError("no metrics.jsonl in the run folder", run)
    steps, vals = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a line cut by a kill mid-write
        (vals if "validation" in rec else steps).append(rec)
    if not steps:
        raise KeydanceError("metrics.jsonl has no training steps yet", path)
    return steps, vals


def plot_training(run: str | Path, output: str | Path | None = None) -> Path:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, vals = read_metrics(run)
    out = Path(output) if output else Path(run) / "training.png"
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4))
    x = [r["step"] for r in steps]
    for term in TERMS:
        if term in steps[0]:
            ax1.plot(x, [r[term] for r in steps], label=term, lw=1.2 if term == "total" else 0.8)
    ax1.set_yscale("log")
    ax1.set_xlabel("step")
    ax1.set_title("training losses")
    ax1.legend(fontsize=7)
    if vals:
        vx = [r["step"] for r in vals]
        lengths = [k for k in vals[0]["validation"] if k != "mean_LRP"]
        for N in lengths:
            ax2.plot(vx, [r["validation"][N]["LRP"] for r in vals], "o-", ms=2, label=f"N={N}")
            ax3.plot(vx, [r["validation"][N]["AVF"] for r in vals], "o-", ms=2, label=f"AVF N={N}")
            ax3.plot(vx, [r["validation"][N]["ART"] for r in vals], "s--", ms=2, label=f"ART N={N}")
        ax2.set_title("validation LRP (cm, held-out clips)")
        ax3.set_title("validation AVF / ART")
        ax2.set_xlabel("step")
        ax3.set_xlabel("step")
        ax2.legend(fontsize=7)
        ax3.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    with atomic_write(out) as fh:
        fh.write(buf.getvalue())
    return out
