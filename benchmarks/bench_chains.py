"""The chain protocol (SPEC 7b, ``keydance.evaluate.chains``): keys every G frames over windows
of 241 frames, the in-between frames scored, for interpolation, the C1 spline and checkpoints.

    .venv/bin/python benchmarks/bench_chains.py --checkpoint CK [CK ...] \
        [--data ../shared/data/melody] [--gaps 10 30 60] [--level keys] [--follow] [--json OUT]

Rows: per-segment interpolation, the C1 Catmull-Rom spline through the keys, then each
checkpoint at its level (``--level`` gives one level for all, or one per checkpoint), network
only unless ``--follow``. The clips are the first checkpoint's test clips. A checkpoint that
cannot serve its level is refused, in one line, before anything is scored. Printed: the
Markdown table (LRP, world-position error and root error in cm per G) and the seconds each row
took.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", nargs="+", default=[str(REPO / "checkpoints" / "melody.pt")])
    ap.add_argument("--data", nargs="+", default=[str(REPO.parent / "shared" / "data" / "melody")])
    ap.add_argument("--gaps", type=int, nargs="+", default=[10, 30, 60])
    ap.add_argument("--level", nargs="+", default=["keys"], help="one level, or one per checkpoint")
    ap.add_argument("--follow", action="store_true", help="the velocity-factor following step (no effect at keys)")
    ap.add_argument("--window", type=int, default=241)
    ap.add_argument("--step", type=int, default=120)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()

    import torch

    from keydance.checkpoint import build_model, load_checkpoint
    from keydance.errors import KeydanceError
    from keydance.evaluate.chains import format_chains, interpolation_fill, model_fill, score_chains, spline_fill
    from keydance.data.cache import split_clips
    from keydance.io import load_motion

    torch.set_num_threads(args.threads)
    levels = args.level * len(args.checkpoint) if len(args.level) == 1 else args.level
    if len(levels) != len(args.checkpoint):
        sys.exit(f"bench_chains: --level gives {len(levels)} levels for {len(args.checkpoint)} checkpoints")
    models = []
    where = ""
    try:
        for path, level in zip(args.checkpoint, levels):
            where = f"{path}: "
            ck = load_checkpoint(path)
            net, _, skel = build_model(ck)
            models.append((f"{Path(path).name} at {level}", model_fill(net, skel, level, follow=args.follow), ck, skel))
        first_ck, skel = models[0][2], models[0][3]
        if any(m[3].name != skel.name for m in models):
            raise KeydanceError("the checkpoints have different skeletons")
        where = ""
        files = split_clips(first_ck, args.data, "test")
        clips = [load_motion(f, skeleton=skel) for f in files]
    except KeydanceError as err:
        sys.exit(f"bench_chains: {where}{err}")

    print(f"test clips of {Path(args.checkpoint[0]).name}: {', '.join(f.name for f in files)}; "
          f"windows of {args.window} frames every {args.step}, keys every {' / '.join(map(str, args.gaps))} frames")
    rows = [("Interpolation", interpolation_fill), ("C1 spline", spline_fill)] + [(m[0], m[1]) for m in models]
    results, seconds = {}, {}
    for name, fn in rows:
        t0 = time.perf_counter()
        results[name] = score_chains(fn, clips, args.gaps, window=args.window, step=args.step)
        seconds[name] = time.perf_counter() - t0
    print()
    print(format_chains(results))
    print()
    print("seconds: " + ", ".join(f"{n} {s:.1f}" for n, s in seconds.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"clips": [str(f) for f in files], "levels": levels,
                                               "follow": args.follow, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
