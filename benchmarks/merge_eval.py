"""Merge the results.json of several ``keydance evaluate --out DIR`` runs made on the same clips
with the same protocol (e.g. run in parallel, one per core) into one report.

    python benchmarks/merge_eval.py OUT_DIR RUN_DIR [RUN_DIR ...]

Writes OUT_DIR/results.json and OUT_DIR/results.md (rows in the order given) and prints the
Markdown. Refuses runs whose clips or protocol differ.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path


def _restore(res: dict) -> dict:
    """JSON -> the in-memory layout: integer lengths, NaN for null."""
    fix = lambda m: {k: (math.nan if v is None else v) for k, v in m.items()}  # noqa: E731
    return {"lengths": {int(n): fix(m) for n, m in res["lengths"].items()}, "average": fix(res["average"])}


def main(argv: list[str]) -> int:
    from keydance.errors import atomic_write
    from keydance.evaluate.report import format_markdown, to_json

    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    out, runs = Path(argv[0]), [Path(a) for a in argv[1:]]
    merged: dict = {}
    clips = protocol = None
    for run in runs:
        doc = json.loads((run / "results.json").read_text())
        if clips is None:
            clips, protocol = doc["clips"], doc["protocol"]
        elif doc["clips"] != clips or doc["protocol"] != protocol:
            print(f"merge_eval: {run} was made on other clips or with another protocol", file=sys.stderr)
            return 2
        for name, res in doc["results"].items():
            if name in merged:
                continue  # a row two runs share (e.g. interpolation): keep the first
            merged[name] = _restore(res)
    out.mkdir(parents=True, exist_ok=True)
    md = format_markdown(merged)
    with atomic_write(out / "results.json", "w") as fh:
        fh.write(to_json(merged, clips=clips, protocol=protocol))
    with atomic_write(out / "results.md", "w") as fh:
        fh.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
