"""How the velocity-factor following step (keydance.synthesis.follow) trades factor accuracy against
smoothness, on the shipped model's validation clips (the weights are chosen there, never on test).

    python benchmarks/bench_follow.py [--checkpoint checkpoints/melody.pt] [--per-clip 24] [--split val]

For each transition length and each ``smooth`` / ``feet`` weight, prints LRP, the mean factor
deviation g_v, AVF, the mean joint acceleration against the ground truth's, foot skating (on the
ground truth's contact labels, as ``evaluate`` scores it, and on the motion's own labels, as
``synthesize`` reports it), bone-length error and the time per generated frame of the step, pooled over the first
``--per-clip`` windows of each of the checkpoint's validation clips (``--split``; SPEC 7 windows).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


from keydance.synthesis.follow import FEET, ITERATIONS, LEARNING_RATE, SMOOTH  # noqa: E402


def main() -> None:
    from keydance.checkpoint import build_model, load_checkpoint
    from keydance.metrics import concat, transition_metrics
    from keydance.kinematics import foot_contacts as contact_labels
    from keydance.kinematics import foot_skating as _skate
    from keydance.kinematics import velocity_factors_of
    from keydance.evaluate.protocol import split_stems, window_starts
    from keydance.synthesis.inference import model_predict_fn
    from keydance.io import load_motion
    from keydance.synthesis.follow import follow_factors

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=str(REPO / "checkpoints" / "melody.pt"))
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "melody"))
    ap.add_argument("--per-clip", type=int, default=24)
    ap.add_argument("--lengths", type=int, nargs="+", default=[10, 50, 150])
    ap.add_argument("--smooth", type=float, nargs="+", default=sorted({0.25, 0.5, SMOOTH, 1.0, 2.0}))
    ap.add_argument("--iterations", type=int, nargs="+", default=[ITERATIONS])
    ap.add_argument("--lr", type=float, default=LEARNING_RATE)
    ap.add_argument("--feet", type=float, nargs="+", default=[FEET])
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--split", choices=("val", "test"), default="val",
                    help="the checkpoint's clips to measure on (choose weights on val only)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    ck = load_checkpoint(args.checkpoint)
    clips = sorted(split_stems(ck, args.split))
    if not clips:
        raise SystemExit(f"bench_follow: {args.checkpoint} stores no {args.split} clips (train it with `keydance prepare`'s split)")
    net, _, skel = build_model(ck)
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"checkpoint {args.checkpoint}; {args.split} clips {', '.join(clips)} ({args.per_clip} windows each)")
    acc = lambda x: np.linalg.norm(np.diff(x, 2, axis=1), axis=-1).mean()  # noqa: E731
    for N in args.lengths:
        cases = []
        for name in clips:
            m = load_motion(Path(args.data) / name, skeleton=skel)
            pos = m.select(skel.joints)
            k1 = window_starts(len(pos), N)[: args.per_clip]
            gt = pos[k1[:, None] + np.arange(N + 1)]
            raw = model_predict_fn(net, skel, follow=False)(m, [(int(k), N) for k in k1])
            cases.append((gt, raw, velocity_factors_of(gt, skel)))
        rows = [("network only", None)] + [(f"smooth {s:g}, feet {f:g}, {it} its", (s, it, f))
                                            for s in args.smooth for f in args.feet for it in args.iterations]
        print(f"\nN = {N}\n| | LRP | g_v | AVF | acc / gt acc | foot skate | own-label skate | bone err | ms/frame |\n" + "|---" * 9 + "|")
        for label, s in rows:
            parts, a_out, a_gt, own, t = [], [], [], [], 0.0
            for gt, raw, target in cases:
                t0 = time.perf_counter()
                out = raw if s is None else follow_factors(raw, target, skel, smooth=s[0], iterations=s[1], feet=s[2],
                                                      lr=args.lr)
                t += time.perf_counter() - t0
                parts.append(transition_metrics(out, gt, skel))
                a_out.append(acc(out))
                own.append(_skate(out, contact_labels(out, skel), skel))
                a_gt.append(acc(gt))
            p = concat(parts)
            frames = sum(len(c[0]) for c in cases) * N
            print(f"| {label} | {p['lrp'].mean():.2f} | {p['g_v'].mean():.2f} | {(p['g_v'] < 1.0).mean():.2f} | "
                  f"{np.mean(a_out) / np.mean(a_gt):.2f} | {np.nanmean(p['foot_skate']):.2f} | "
                  f"{np.nanmean(np.concatenate(own)):.2f} | "
                  f"{p['bone_error'].mean():.2f} | {1000 * t / frames:.3f} |")


if __name__ == "__main__":
    main()
