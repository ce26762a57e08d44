"""Factor response of a model: does the generated motion get faster when the velocity-factor
control asks for it? For each scale s in 0.5 .. 2.0, every transition (keyframes k1, k1 + N of
a held-out clip, its own root path) is generated with the clip's own factors times s, and the
mean generated factor over the transition's frames is set against the mean requested one.

    .venv/bin/python benchmarks/bench_factor_response.py [--checkpoint checkpoints/melody.pt]
        [--data ../shared/data/melody] [--split val|test] [--length 50] [--follow]
        [--bootstrap B] [--thirds] [--headroom]

The network alone by default (``--follow`` adds the following step). ``--split`` picks the
checkpoint's validation clips (for choosing) or its test clips (for reporting). Prints a table
and the response slope: (generated at 1.5 - generated at 0.5) / (requested at 1.5 - requested at 0.5),
over all five parts, then part by part and over the four limbs alone (velocity factors come from world-frame joint
velocities, so the trunk's is mostly the given root path's own travel, which the scale leaves
as it is). The reference line is the slope of a follower that meets each part's mean request,
but never less than the root's own mean speed over the transition: what the request leaves
possible on an unchanged path, read that way (a reading, not a bound); a second line leaves the
trunk at its recorded speed and lets only the four limbs follow. The acceleration column
(mean |second difference| of every joint's position over the in-between frames, cm/frame^2; the
recorded motion's on the same transitions beside it) tells larger movements from jitter: the
recorded motion played s times as fast has s times its factors and s^2 times its acceleration,
so an acceleration far above s^2 times the recorded one at scale s is jitter, not dance.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCALES = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0)


def main() -> int:
    from keydance.checkpoint import load_checkpoint
    from keydance.skeleton import PART_NAMES
    from keydance.synthesis.pipeline import load_model, synthesize

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=str(REPO / "checkpoints" / "melody.pt"))
    add_transition_args(ap, split="test", length=50, per_clip=4)
    ap.add_argument("--bootstrap", type=int, default=0, metavar="B",
                    help="also print a 95%% interval of the slope from B resamplings of the clips (with replacement)")
    ap.add_argument("--headroom", action="store_true",
                    help="also read the checkpoint's training clips: how often a recorded part moves 1.5 times "
                         "as fast, for its root's speed, as the median window does")
    ap.add_argument("--thirds", action="store_true",
                    help="also split the transitions into thirds by their requested mean factor at scale 1 "
                         "(calm, middle, lively) and print each third's slope and reference")
    ap.add_argument("--controls", choices=("recorded", "speeds"), default="recorded",
                    help="the control level: the clip's per-frame factors times s (recorded), or each part's "
                         "mean over the transition times s (speeds); the clip's own root path in both")
    ap.add_argument("--window", choices=("mixed", "requested"), default="mixed",
                    help="a diagnostic: 'requested' feeds the velocity-factor controller the requested factors "
                         "on past frames too, instead of the ones the network produced (the paper's mixture)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")  # out-of-range control warnings: scaled factors are meant to leave the range
    ck = load_checkpoint(args.checkpoint)
    if args.window == "requested":
        from keydance.checkpoint import build_model
        from keydance.model import rollout

        if not rollout.supported(build_model(ck)[0]):
            sys.exit("bench_factor_response: --window requested needs a network the numpy rollout runs "
                     "(Transformer controllers)")
        _window_of_requests_only()
    clips = _split_clips(ck, args.data, args.split)
    if not clips:
        sys.exit(f"bench_factor_response: none of the checkpoint's {args.split} clips is in {args.data}")
    N = args.length
    motions, jobs = transitions(clips, N, args.stride, args.per_clip)
    print(f"{args.checkpoint}: {len(jobs)} transitions of N = {N} on {len(clips)} {args.split} clips, "
          f"control level {args.controls}, "
          f"{'with' if args.follow else 'without'} the following step"
          + ("; the factor window holds requested factors only (diagnostic)" if args.window == "requested" else ""))
    rec_acc = float(np.mean([_acceleration(motions[p][k:k + N + 1]) for p, k in jobs]))
    print(f"recorded motion on these transitions: acceleration {rec_acc:.3f} cm/frame^2")
    print("| scale | requested (cm/frame) | generated (cm/frame) | generated / requested | acceleration (cm/frame^2) |")
    print("| --- | --- | --- | --- | --- |")
    model = load_model(ck)  # built once: synthesize takes it as it is
    rows, parts, per_job, refs_per_job = {}, {}, {}, {}
    for s in SCALES:
        req, gen, acc, flo, pinned = [], [], [], [], []
        for p, k in jobs:
            r = synthesize(model, [f"{p}@{k}", f"{p}@{k + N}"], [N], velocity_scale=s, follow=args.follow,
                           level=args.controls)
            requested = r.target_factors[1:N].mean(axis=0)  # (5,)
            req.append(requested)
            gen.append(r.generated_factors[1:N].mean(axis=0))
            acc.append(_acceleration(r.candidates[0].positions))
            root_speed = np.linalg.norm(np.diff(r.trajectory[:N], axis=0), axis=-1)  # frames 1..N-1
            flo.append(np.maximum(requested, root_speed.mean()))
            pinned.append(np.concatenate([requested[:1] / s, flo[-1][1:]]))
        parts[s] = (np.mean(req, axis=0), np.mean(gen, axis=0))  # (5,) each: per part
        per_job[s] = (np.mean(req, axis=1), np.mean(gen, axis=1))  # (jobs,) each: over the parts
        refs_per_job[s] = (np.mean(flo, axis=1), np.mean(pinned, axis=1))  # the two references, likewise
        rows[s] = (float(parts[s][0].mean()), float(parts[s][1].mean()))
        print(f"| {s:g} | {rows[s][0]:.2f} | {rows[s][1]:.2f} | {rows[s][1] / rows[s][0]:.2f} "
              f"| {np.mean(acc):.3f} |", flush=True)
    asked = _rise(per_job, 0)
    slope = _rise(per_job, 1) / asked
    print(f"response slope between scales 0.5 and 1.5: {slope:.3f} (1 = follows exactly, 0 = ignores the control)")
    if args.bootstrap:
        lo, hi = _clip_bootstrap(per_job, [p for p, _ in jobs], args.bootstrap)
        print(f"  95% interval, the clips resampled {args.bootstrap} times: {lo:.3f} to {hi:.3f}")
    print(f"reference: a follower that meets every request but never moves a part slower on average than the "
          f"given root path travels (over each transition) scores {_rise(refs_per_job, 0) / asked:.2f} "
          f"({refs_per_job[0.5][0].mean():.2f} / {refs_per_job[1.5][0].mean():.2f} cm/frame at 0.5 / 1.5); "
          "a reading, not a bound")
    kept = _rise(refs_per_job, 1) / asked
    print(f"  the same follower with the trunk at its recorded speed (its factor is mostly the root path's travel, "
          f"which the scale leaves as it is) scores {kept:.2f}")
    print("\n| part | requested at 0.5 / 1.0 / 1.5 | generated at 0.5 / 1.0 / 1.5 | slope |")
    print("| --- | --- | --- | --- |")
    for i, name in enumerate(PART_NAMES):
        rq, gn = ([parts[s][j][i] for s in (0.5, 1.0, 1.5)] for j in (0, 1))
        print(f"| {name} | {' / '.join(f'{x:.2f}' for x in rq)} | {' / '.join(f'{x:.2f}' for x in gn)} "
              f"| {(gn[2] - gn[0]) / (rq[2] - rq[0]):.2f} |")
    limbs = [i for i, name in enumerate(PART_NAMES) if name != "trunk"]
    rq, gn = ([float(np.mean(parts[s][j][limbs])) for s in (0.5, 1.5)] for j in (0, 1))
    print(f"\nover the four limbs alone (the trunk's factor is mostly the given root path's travel): "
          f"slope {(gn[1] - gn[0]) / (rq[1] - rq[0]):.3f}, generated {gn[0]:.2f} / {gn[1]:.2f} cm/frame for "
          f"requested {rq[0]:.2f} / {rq[1]:.2f} at 0.5 / 1.5; a reading beside the Must's all-part slope above")
    if args.thirds:
        _by_thirds(per_job, refs_per_job)
    if args.headroom:
        _headroom(ck, args.data, N)
    return 0


def add_transition_args(ap: argparse.ArgumentParser, split: str, length: int, per_clip: int) -> None:
    """The options that pick the held-out transitions (this script's and bench_error_over_time's):
    clips of one split under --data, keyframes k and k + N every --stride frames, at most --per-clip."""
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "melody"))
    ap.add_argument("--split", choices=("val", "test"), default=split)
    ap.add_argument("--length", type=int, default=length)
    ap.add_argument("--stride", type=int, default=100, help="frames between transition starts")
    ap.add_argument("--per-clip", type=int, default=per_clip, help="transitions per clip at most")
    ap.add_argument("--follow", action="store_true", help="with the following step (default: network only)")


def transitions(clips: list, N: int, stride: int, per_clip: int, motions: dict | None = None) -> tuple[dict, list]:
    """(motions, jobs): every clip's (T, J, 3) cm positions, read once (into ``motions`` when it is
    given, so callers over several checkpoints read each clip once), and the (clip, k) starts of
    the transitions k -> k + N, every ``stride`` frames, at most ``per_clip`` a clip."""
    from keydance.io import load_motion

    motions = {} if motions is None else motions
    jobs = []
    for p in clips:
        if p not in motions:
            motions[p] = load_motion(p).positions
        jobs += [(p, k) for k in list(range(0, motions[p].shape[0] - N - 1, stride))[:per_clip]]
    return motions, jobs


def _split_clips(ck: dict, data: str, split: str) -> list:
    """The clips under ``data`` that the checkpoint assigns to ``split``."""
    from keydance.data.cache import find_clips
    from keydance.evaluate.protocol import split_stems

    names = split_stems(ck, split)
    return [p for p in find_clips([data]) if (p.name if p.is_dir() else p.stem) in names]


def _rise(per_scale: dict, i: int, take=slice(None)) -> float:
    """How much the mean of column ``i`` of ``per_scale[s]`` (pairs of (jobs,) arrays: requested and
    generated, or the two references) over the jobs ``take`` grows from scale 0.5 to 1.5: a slope's
    numerator, or with the requests its denominator."""
    return float(per_scale[1.5][i][take].mean() - per_scale[0.5][i][take].mean())


def _clip_bootstrap(per_job: dict, clip_of_job: list, times: int) -> tuple[float, float]:
    """2.5th and 97.5th percentiles of the response slope over ``times`` resamplings of the clips
    with replacement (a clip's transitions go together: they share a dancer and a dance)."""
    clips = sorted(set(map(str, clip_of_job)))
    members = [np.flatnonzero([str(c) == name for c in clip_of_job]) for name in clips]
    rng = np.random.default_rng(0)
    slopes = []
    for _ in range(times):
        take = np.concatenate([members[i] for i in rng.integers(len(clips), size=len(clips))])
        slopes.append(_rise(per_job, 1, take) / _rise(per_job, 0, take))
    return float(np.percentile(slopes, 2.5)), float(np.percentile(slopes, 97.5))


def thirds(per_job: dict, refs_per_job: dict) -> list[tuple]:
    """The slope and the two references over each third of the transitions, ranked by their
    requested mean factor at scale 1 (the recorded motion's own pace). The references say how much
    room the root path's floor leaves each third, so a low slope can be told from a low ceiling.
    ``per_job[s]`` and ``refs_per_job[s]`` are pairs of (jobs,) arrays at scale s: (requested,
    generated) and (reference follower, the same with the trunk kept). Returns, calm first,
    (name, transitions, pace min, pace max, pace mean, slope, reference, reference with the trunk kept)."""
    pace = per_job[1.0][0]
    rows = []
    for name, take in zip(("calm", "middle", "lively"), np.array_split(np.argsort(pace, kind="stable"), 3)):
        asked = _rise(per_job, 0, take)
        rows.append((name, len(take), float(pace[take].min()), float(pace[take].max()), float(pace[take].mean()),
                     *(float(_rise(d, i, take) / asked) for d, i in ((per_job, 1), (refs_per_job, 0), (refs_per_job, 1)))))
    return rows


def _by_thirds(per_job: dict, refs_per_job: dict) -> None:
    print("\n| third (by requested factor at 1.0) | transitions | requested at 1.0 (cm/frame) | slope "
          "| reference | reference, trunk at its recorded speed |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, n, lo, hi, mean, slope, ref, kept in thirds(per_job, refs_per_job):
        print(f"| {name} | {n} | {lo:.2f} to {hi:.2f} (mean {mean:.2f}) | {slope:.3f} | {ref:.2f} | {kept:.2f} |")


def _headroom(ck: dict, data: str, N: int) -> None:
    """What the recorded dance does: over the checkpoint's training clips, windows of N frames
    every 10 frames (those whose root moves at least 0.3 cm/frame), each part group's mean factor
    over its root's mean speed; the share of windows at 1.5 times the median of that ratio or more
    says how often a dancer moves that part 1.5 times as fast on a path of the same speed."""
    from keydance.io import load_motion
    from keydance.kinematics import velocity_factors_of

    clips = _split_clips(ck, data, "train")
    ratios = {"trunk": [], "four limbs": []}
    for p in clips:
        m = load_motion(p)
        vf = velocity_factors_of(m.positions, m.skeleton)  # (T-1, 5): frames 1..T-1
        root = np.linalg.norm(np.diff(m.positions[:, m.skeleton.root_index], axis=0), axis=-1)
        for k in range(0, len(vf) - N + 1, 10):
            speed = root[k:k + N - 1].mean()
            if speed >= 0.3:
                ratios["trunk"].append(vf[k:k + N - 1, 0].mean() / speed)
                ratios["four limbs"].append(vf[k:k + N - 1, 1:].mean() / speed)
    print(f"\nheadroom on the {len(clips)} training clips ({len(ratios['trunk'])} windows of N = {N}): "
          "part factor / root speed")
    for name, r in ratios.items():
        r = np.asarray(r)
        med = float(np.median(r))
        print(f"  {name}: median {med:.2f}, 90th / 99th percentile {np.percentile(r, 90):.2f} / "
              f"{np.percentile(r, 99):.2f}; windows at 1.5 x the median or more: {np.mean(r >= 1.5 * med):.1%}")


def _window_of_requests_only() -> None:
    """Make the numpy rollout (what ``synthesize`` runs for these small batches) give the
    velocity-factor controller the requested factors on the past frames of its window, where
    the model (SPEC 4, the paper's mixture) puts the factors it has produced so far. The
    trajectory window is left as it is."""
    from keydance.model.rollout import NumpyRollout

    features = NumpyRollout._features

    def requested_only(self, i, cur, ctx, hist):
        return features(self, i, cur, ctx, {**hist, "vfac": [ctx["vfac"][:, j] for j in range(len(hist["vfac"]))]})

    NumpyRollout._features = requested_only


def _acceleration(positions: np.ndarray) -> float:
    """Mean |p[t+1] - 2 p[t] + p[t-1]| over the frames between the two keyframes and every joint."""
    return float(np.linalg.norm(np.diff(positions, n=2, axis=0), axis=-1).mean())


if __name__ == "__main__":
    sys.exit(main())
