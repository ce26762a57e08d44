"""``keydance plot-training RUN``: loss terms and validation curves of a run, to a PNG, and the
convergence rule the shipped models are trained to: validation LRP at N = 50 (its best so far)
improved by less than 1% over the last quarter of the run. A fine-tune (``--init-from``) is one
run with the run it started from: ``--before PREV`` puts PREV's curve first."""

from __future__ import annotations

import json
from pathlib import Path

from keydance.errors import KeydanceError, atomic_write

TERMS = ("total", "rec", "con", "root", "key", "vfac")


def metrics_path(run: str | Path) -> Path:
    """The metrics log of ``run``: a run folder (its metrics.jsonl) or the .jsonl file itself."""
    path = Path(run)
    return path if path.name.endswith(".jsonl") and not path.is_dir() else path / "metrics.jsonl"


def read_metrics(run: str | Path) -> tuple[list[dict], list[dict]]:
    """(training-step records, validation records) of a run folder or of its metrics.jsonl."""
    path = metrics_path(run)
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


def chain(before: tuple[list[dict], list[dict]], after: tuple[list[dict], list[dict]]):
    """One curve of a run and the fine-tune that started from its last weights: the fine-tune's
    steps counted on from the first run's last step."""
    offset = before[0][-1]["step"]
    shifted = tuple([{**r, "step": r["step"] + offset} for r in recs] for recs in after)
    return before[0] + shifted[0], before[1] + shifted[1]


def convergence(vals: list[dict], length: str = "50", fraction: float = 0.25,
                threshold: float = 0.01, unstable: float = 0.05) -> dict | None:
    """The 1% rule on the validation records: the best LRP at N = ``length`` up to the start of
    the run's last ``fraction`` (by step) against the best at its end. A run whose last
    validation is more than ``unstable`` above its best has turned away from it (diverging), so
    it is not converged whatever its best did. None without validations at that length on both
    sides of the cut."""
    pts = [(r["step"], r["validation"][length]["LRP"]) for r in vals if length in r["validation"]]
    if not pts:
        return None
    cut = pts[-1][0] * (1 - fraction)
    before = [v for s, v in pts if s <= cut]
    if not before or len(before) == len(pts):
        return None
    start, end, last = min(before), min(v for _, v in pts), pts[-1][1]
    change, drift = (start - end) / start, (last - end) / end
    return {"length": int(length), "cut_step": int(cut), "last_step": pts[-1][0], "best_at_cut": start,
            "best_at_end": end, "improvement": change, "last": last, "drift": drift,
            "unstable": drift > unstable, "converged": change < threshold and drift <= unstable}


def convergence_line(c: dict | None) -> str:
    if c is None:
        return "convergence: not enough validations to judge"
    verdict = "converged" if c["converged"] else "not converged"
    line = (f"convergence at N = {c['length']}: best validation LRP {c['best_at_cut']:.2f} cm by step "
            f"{c['cut_step']}, {c['best_at_end']:.2f} cm by step {c['last_step']}: "
            f"{100 * c['improvement']:.2f}% over the last quarter ({verdict} by the 1% rule)")
    if c.get("unstable"):
        line += (f"; unstable: the last validation, {c['last']:.2f} cm, is {100 * c['drift']:.0f}% above "
                 "the best")
    return line


def plot_training(run: str | Path, output: str | Path | None = None,
                  before: str | Path | None = None) -> tuple[Path, dict | None]:
    """Draw the run's curves (after ``before``'s, if given) to a PNG; returns its path and the
    convergence rule's figures (``convergence``) of the whole curve."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, vals = read_metrics(run)
    join = None
    if before is not None:
        first = read_metrics(before)
        join = first[0][-1]["step"]
        steps, vals = chain(first, (steps, vals))
    out = Path(output) if output else metrics_path(run).parent / "training.png"  # beside the log
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4))
    x = [r["step"] for r in steps]
    for term in TERMS:
        if term in steps[0]:
            ax1.plot(x, [r[term] for r in steps], label=term, lw=1.2 if term == "total" else 0.8)
    ax1.set_yscale("log")
    ax1.set_xlabel("step")
    ax1.set_title("training losses")
    ax1.legend(fontsize=7)
    c = convergence(vals)
    if vals:
        vx = [r["step"] for r in vals]
        lengths = [k for k in vals[0]["validation"] if k != "mean_LRP"]
        for N in lengths:
            ax2.plot(vx, [r["validation"][N]["LRP"] for r in vals], "o-", ms=2, label=f"N={N}")
            ax3.plot(vx, [r["validation"][N]["AVF"] for r in vals], "o-", ms=2, label=f"AVF N={N}")
            ax3.plot(vx, [r["validation"][N]["ART"] for r in vals], "s--", ms=2, label=f"ART N={N}")
        ax2.set_title("validation LRP (cm, held-out clips)" + (
            "" if c is None else f"\nN = 50: {100 * c['improvement']:.1f}% over the last quarter"), fontsize=10)
        ax3.set_title("validation AVF / ART")
        ax2.set_xlabel("step")
        ax3.set_xlabel("step")
        ax2.legend(fontsize=7)
        ax3.legend(fontsize=6, ncol=2)
    if join is not None:
        for ax in (ax1, ax2, ax3):
            ax.axvline(join, color="grey", lw=0.8, ls=":")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    with atomic_write(out) as fh:
        fh.write(buf.getvalue())
    return out, c
