"""Every fine-tune candidate that docs/training.md scored on the validation clips, as mean LRP
(N = 10 / 50 / 100 / 150, network only) against factor response: where the levers tried so far
put the trade between accuracy and following the velocity-factor control.

    .venv/bin/python benchmarks/plot_frontier.py [--doc docs/training.md] [-o docs/response-frontier.png]

It reads the candidate tables of the document as written (rows of the form
``| name | a / b / c / d | mean | response | k of 5 |``), keeps each distinct model
once (named by its section and row where it first appears), prints them sorted by mean LRP with the ones no other
candidate beats in both (the frontier), and draws them. Nothing is recomputed: the numbers are
the ones each session's choice was made on.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROW = re.compile(r"^\| (?P<name>[^|]+?) \| (?P<lrp>[\d.]+ / [\d.]+ / [\d.]+ / [\d.]+) \| (?P<mean>[\d.]+) "
                 r"\| (?P<resp>0\.\d+) \| (?P<musts>\d) of 5 \|$")


def read_candidates(text: str) -> list[dict]:
    """The distinct candidate rows of a training log, in the order they first appear, each named
    by its section and its row. A model that appears in several tables (its four LRPs the same)
    is kept once, with the response given to the most decimals."""
    rows, section = {}, ""
    for line in text.splitlines():
        if line.startswith("## "):
            section = line[3:].strip()
        m = ROW.match(line.strip())
        if not m:
            continue
        decimals = len(m["resp"]) - 2
        old = rows.get(m["lrp"])
        if old is not None and old["decimals"] >= decimals:
            continue
        rows[m["lrp"]] = dict(name=(old or {}).get("name") or f"{section}: {m['name'].replace('**', '').strip()}",
                              lrp=m["lrp"], mean=float(m["mean"]), response=float(m["resp"]),
                              musts=int(m["musts"]), decimals=decimals)
    return list(rows.values())


def frontier(rows: list[dict]) -> list[dict]:
    """The rows that no other row beats in both: a lower (or equal) mean and a higher (or equal) response."""
    return [r for r in rows if not any(o["mean"] <= r["mean"] and o["response"] >= r["response"]
                                       and (o["mean"], o["response"]) != (r["mean"], r["response"]) for o in rows)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--doc", default=str(REPO / "docs" / "training.md"))
    ap.add_argument("-o", "--output", default=str(REPO / "docs" / "response-frontier.png"))
    args = ap.parse_args()
    rows = read_candidates(Path(args.doc).read_text())
    if not rows:
        sys.exit(f"plot_frontier: {args.doc}: no candidate table rows found")
    front = frontier(rows)
    print(f"{len(rows)} distinct candidates in {args.doc} (validation, network only); * = on the frontier")
    print("| mean LRP (cm) | response | Musts | LRP 10 / 50 / 100 / 150 | candidate |")
    print("| --- | --- | --- | --- | --- |")
    for r in sorted(rows, key=lambda r: r["mean"]):
        star = " *" if r in front else ""
        print(f"| {r['mean']:.2f}{star} | {r['response']:.{r['decimals']}f} | {r['musts']} of 5 | {r['lrp']} | {r['name']} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    for musts, style in ((5, dict(c="tab:blue", label="5 of 5 Musts on validation")),
                         (4, dict(c="tab:orange", label="4 of 5")), (3, dict(c="tab:red", label="3 of 5"))):
        pts = [r for r in rows if r["musts"] == musts]
        if pts:
            ax.scatter([r["mean"] for r in pts], [r["response"] for r in pts], s=28, **style)
    f = sorted(front, key=lambda r: r["mean"])
    ax.plot([r["mean"] for r in f], [r["response"] for r in f], "k--", lw=0.8, label="frontier")
    ax.axhline(0.5, color="gray", lw=0.8)
    ax.text(ax.get_xlim()[0], 0.5, " the Must's 0.5", va="bottom", fontsize=8, color="gray")
    ax.set_xlabel("mean validation LRP over N = 10 / 50 / 100 / 150 (cm, network only; lower is better)")
    ax.set_ylabel("factor response on validation (slope, 0.5 to 1.5)")
    ax.set_title("Every fine-tune candidate of docs/training.md")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    out = Path(args.output)
    tmp = out.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(out)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
