"""Where in a transition a model's error lies: the mean joint error (global positions, cm, against
the recorded motion) over each tenth of the in-between frames, pooled over transitions of one
length on a checkpoint's validation (or test) clips, the network alone by default.

    .venv/bin/python benchmarks/bench_error_over_time.py CK [CK ...] [--split val] [--length 150]
        [--per-clip 6] [--stride 100] [--follow]

Each transition runs from keyframe k to keyframe k + N of a held-out clip, on the clip's own root
path and factors (starts every ``--stride`` frames, at most ``--per-clip`` a clip). A model whose
error grows towards k + N more than another's drifts away from its second keyframe. With several
checkpoints, every one after the first is also printed as its difference from the first.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> int:
    from bench_factor_response import _split_clips, add_transition_args, transitions

    from keydance.checkpoint import load_checkpoint
    from keydance.synthesis.pipeline import synthesize

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    add_transition_args(ap, split="val", length=150, per_clip=6)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    N, rows, names, motions = args.length, [], [], {}  # motions: each clip read once, for every checkpoint
    for path in args.checkpoints:
        ck = load_checkpoint(path)
        clips = _split_clips(ck, args.data, args.split)
        if not clips:
            sys.exit(f"bench_error_over_time: none of {path}'s {args.split} clips is in {args.data}")
        _, jobs = transitions(clips, N, args.stride, args.per_clip, motions)
        per_frame = []
        for p, k in jobs:
            r = synthesize(ck, [f"{p}@{k}", f"{p}@{k + N}"], [N], follow=args.follow)
            per_frame.append(np.linalg.norm(r.candidates[0].positions - motions[p][k:k + N + 1], axis=-1).mean(-1))
        e = np.mean(per_frame, axis=0)[1:N]  # the in-between frames 1..N-1
        rows.append([float(t.mean()) for t in np.array_split(e, 10)])
        names.append(f"{path} ({len(per_frame)} transitions)")
    print(f"mean joint error (cm) over each tenth of N = {N} on the {args.split} clips, "
          f"{'with' if args.follow else 'without'} the following step\n")
    print("| checkpoint | " + " | ".join(f"{i + 1}/10" for i in range(10)) + " | mean |")
    print("| --- " * 12 + "|")
    for name, row in zip(names, rows):
        print(f"| {name} | " + " | ".join(f"{x:.1f}" for x in row) + f" | {np.mean(row):.2f} |")
    for name, row in zip(names[1:], rows[1:]):
        d = np.subtract(row, rows[0])
        print(f"| {name} - first | " + " | ".join(f"{x:+.1f}" for x in d) + f" | {d.mean():+.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
