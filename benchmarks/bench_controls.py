"""What the synthesis controls do, measured on one held-out request: the numbers the README's
"Synthesize" section quotes.

    .venv/bin/python benchmarks/bench_controls.py [--checkpoint checkpoints/melody.pt]
        [--clip ../shared/data/melody/DANCE_W_4] [--keys 100 200 300]

One request: keyframes at ``--keys`` of ``--clip``, its own root path and velocity factors. The
clip must not be one the checkpoint trained on (its stored split is checked). Printed, with the
following step (the default) and for the network alone (``follow=False``):

- ``--foot-lock``: foot skating (mean horizontal speed of contact-labelled feet, cm/frame)
  before and after, for each of 3 variants;
- ``--variants 3``: the mean per-joint distance between candidates, over pairs (cm);
- ``--velocity-scale 0.5 / 1.0 / 1.5``: the mean generated velocity factor against the mean
  requested one (cm/frame, over the in-between frames and all five parts), and the trunk's alone
  at 0.5 (its factor is mostly the root path's own travel, which the scale leaves as it is);
- ``--trajectory clip+jump:30``: how far the generated root's highest point rises (cm).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCALES = (0.5, 1.0, 1.5)
JUMP_CM = 30.0
UP = 1  # world frame, Y up (keydance.synthesis.controls)


def _inbetween_mask(T: int, key_frames: np.ndarray) -> np.ndarray:
    """True on the frames the network generates (every frame but the keyframes)."""
    mask = np.ones(T, bool)
    mask[key_frames] = False
    return mask


def main() -> int:
    from keydance.checkpoint import load_checkpoint
    from keydance.evaluate.protocol import split_stems
    from keydance.skeleton import PART_NAMES
    from keydance.synthesis.pipeline import synthesize

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=str(REPO / "checkpoints" / "melody.pt"))
    ap.add_argument("--clip", default=str(REPO.parent / "shared" / "data" / "melody" / "DANCE_W_4"))
    ap.add_argument("--keys", type=int, nargs="+", default=[100, 200, 300], help="keyframe frames, increasing")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    warnings.simplefilter("ignore")  # out-of-range control warnings: scaled factors are meant to leave the range

    ck = load_checkpoint(args.checkpoint)
    clip = Path(args.clip)
    stem = clip.name if clip.is_dir() else clip.stem
    if stem in split_stems(ck, "train"):
        sys.exit(f"bench_controls: {clip} is one of the checkpoint's training clips; choose a held-out one")
    keys = [f"{clip}@{k}" for k in args.keys]
    lengths = [b - a for a, b in zip(args.keys, args.keys[1:])]
    if len(keys) < 2 or min(lengths) < 1:
        sys.exit("bench_controls: --keys needs at least two increasing frames")
    print(f"{Path(args.checkpoint).name} on {stem} @ {' '.join(map(str, args.keys))} (lengths {' '.join(map(str, lengths))})")
    trunk = PART_NAMES.index("trunk")

    for follow in (True, False):
        label = "with the following step" if follow else "network only"
        run = dict(follow=follow, seed=args.seed)
        lock = synthesize(ck, keys, lengths, foot_lock=True, variants=3, **run)
        skating = ", ".join(f"{c.foot_skating_before:.3f} -> {c.foot_skating_after:.3f}" for c in lock.candidates)
        print(f"\n[{label}]")
        print(f"  foot lock, skating cm/frame per variant (before -> after): {skating}")
        print(f"  variants 3: mean per-joint distance between candidates {lock.variant_spread:.1f} cm")

        rows, by_scale = [], {}
        for s in SCALES:
            r = by_scale[s] = synthesize(ck, keys, lengths, velocity_scale=s, **run)
            m = _inbetween_mask(r.num_frames, r.key_frames)
            rows.append((s, r.target_factors[m].mean(), r.generated_factors[m].mean(),
                         r.target_factors[m, trunk].mean(), r.generated_factors[m, trunk].mean()))
        req = " / ".join(f"{row[1]:.2f}" for row in rows)
        gen = " / ".join(f"{row[2]:.2f}" for row in rows)
        slope = (rows[-1][2] - rows[0][2]) / (rows[-1][1] - rows[0][1])
        print(f"  velocity scale {' / '.join(map(str, SCALES))}: generated {gen} cm/frame for requested {req} "
              f"(slope {slope:.2f})")
        print(f"  trunk at scale {SCALES[0]}: requested {rows[0][3]:.2f}, generated {rows[0][4]:.2f} cm/frame")

        base = by_scale[1.0]  # keys of one clip in order: the default trajectory is the clip's own ("clip")
        jump = synthesize(ck, keys, lengths, trajectory=f"clip+jump:{JUMP_CM:g}", **run)
        rise = jump.generated_trajectory[:, UP].max() - base.generated_trajectory[:, UP].max()
        print(f"  trajectory clip+jump:{JUMP_CM:g}: the root's highest point rises {rise:.1f} cm")
    return 0


if __name__ == "__main__":
    from keydance.errors import KeydanceError

    try:
        raise SystemExit(main())
    except KeydanceError as err:  # a missing or unreadable clip or checkpoint: one line, not a traceback
        sys.exit(f"bench_controls: {err}")
