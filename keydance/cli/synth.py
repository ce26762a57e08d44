"""Registration of the synthesis commands (synthesize, demo); the work is in
``keydance.synthesis.pipeline`` and ``keydance.demo``, imported (with torch) only when a command runs."""

from __future__ import annotations

import sys
import warnings
from contextlib import contextmanager


@contextmanager
def _warnings_to_stderr():
    """Print control warnings as one ``keydance: warning: ...`` line each, as they come."""
    from keydance.synthesis.controls import ControlWarning

    with warnings.catch_warnings():  # restores the filters and showwarning on exit
        warnings.simplefilter("always", ControlWarning)
        shown = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, ControlWarning):
                print(f"keydance: warning: {message}", file=sys.stderr)
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        yield


def _threads(n: int) -> None:
    if n:
        import torch

        torch.set_num_threads(n)


def _synthesize(args) -> None:
    from pathlib import Path

    from keydance.errors import KeydanceError
    from keydance.render.previews import write_previews
    from keydance.synthesis.controls import parse_part_values
    from keydance.synthesis.export import check_output, variant_path
    from keydance.synthesis.keyframes import parse_keyframe_arg
    from keydance.synthesis.pipeline import load_model, summary_lines, synthesize

    _threads(args.threads)
    keys = [parse_keyframe_arg(k) for k in args.keyframes]
    inputs = [args.checkpoint] + [p for p, _ in keys] + [f for f in (args.velocity_curve,) if f]
    if args.trajectory and args.trajectory.lower().endswith(".csv"):
        inputs.append(args.trajectory)
    part_scale = parse_part_values(args.part_scale, "--part-scale") if args.part_scale else None
    part_factors = parse_part_values(args.part_factors, "--part-factors") if args.part_factors else None
    if args.variants < 1:
        raise KeydanceError(f"--variants must be at least 1, got {args.variants}")
    model = load_model(args.checkpoint)  # built once: synthesize takes it as it is
    outs = [check_output(variant_path(args.out, k), model.skeleton, inputs) for k in range(args.variants)]
    for flag, suffix in (("gif", ".gif"), ("mp4", ".mp4"), ("html", ".html")):
        value = getattr(args, flag)
        if value and Path(value).suffix.lower() != suffix:
            raise KeydanceError(f"--{flag} output must end in {suffix}", value)
    if args.mp4:
        from keydance.render.animation import mp4_writer_available

        if mp4_writer_available() is None:
            raise KeydanceError("--mp4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg) or an ffmpeg "
                                "program on PATH; use --gif instead", args.mp4)
    with _warnings_to_stderr():
        result = synthesize(model, keys, args.lengths, trajectory=args.trajectory,
                            velocity_scale=args.velocity_scale, part_scale=part_scale, velocity_curve=args.velocity_curve, part_factors=part_factors,
                            foot_lock=args.foot_lock, variants=args.variants, seed=args.seed, device=args.device,
                            follow=not args.no_follow)
    for k, out in enumerate(outs):
        result.save(out, variant=k, inputs=inputs, rigid_bones=args.rigid_bones)
        print(f"wrote {out}")
    for p in write_previews(result, gif=args.gif, mp4=args.mp4, html=args.html, plots=args.plots):
        print(f"wrote {p}")
    for line in summary_lines(result):
        print(line)


def _demo(args) -> None:
    from keydance.demo import run_demo

    _threads(args.threads)
    with _warnings_to_stderr():
        files = run_demo(args.checkpoint, args.out, length=args.length)
    for f in files:
        print(f)


def register(sub) -> None:
    s = sub.add_parser(
        "synthesize", help="generate a dance through keyframes, steered by a trajectory and velocity factors",
        description="Generate a dance through keyframes (CLIP@FRAME, any file `convert` reads) with a length per "
                    "segment, steered by a root trajectory and the five velocity factors.")
    s.add_argument("--checkpoint", required=True, metavar="CK", help="a trained checkpoint (.pt)")
    s.add_argument("--keyframes", nargs="+", required=True, metavar="CLIP@FRAME",
                   help="two or more keyframes, each a frame of a motion file")
    s.add_argument("--lengths", nargs="+", required=True, type=int, metavar="N",
                   help="frames between consecutive keyframes (5..400 each)")
    s.add_argument("--trajectory", metavar="SPEC",
                   help="clip (default with one clip), spline (default otherwise), line, arc:RADIUS_CM, "
                        "jump:HEIGHT_CM[:FRAMES], squat:DEPTH_CM[:FRAMES], BASE+jump:H, or a CSV of frame,x,y,z")
    s.add_argument("--velocity-scale", type=float, default=1.0, metavar="S", help="multiply every velocity factor")
    s.add_argument("--part-scale", metavar="PART=S,...", help="per-part multipliers, e.g. right_arm=1.5,left_leg=1.5")
    s.add_argument("--part-factors", metavar="PART=V,...", help="constant factors in cm/frame for the named parts")
    s.add_argument("--velocity-curve", metavar="CSV",
                   help="factors over time: frame + 5 columns, or a header frame,<part>,... naming some parts")
    s.add_argument("--foot-lock", action="store_true", help="pin planted feet, solve the legs by two-bone IK")
    s.add_argument("--no-follow", action="store_true",
                   help="keep the network's own speeds (skip the velocity-factor following step)")
    s.add_argument("--variants", type=int, default=1, metavar="K",
                   help="K candidates (perturbed controls); candidate k>0 is written to OUT-vK")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True, metavar="OUT", help="OUT.bvh, OUT.npz or OUT.json")
    s.add_argument("--rigid-bones", action="store_true",
                   help="a points skeleton's .bvh (melody) on fixed bones, without the position channels "
                        "that put each joint exactly on its point (docs/point-bvh.md)")
    s.add_argument("--gif", metavar="FILE")
    s.add_argument("--mp4", metavar="FILE")
    s.add_argument("--html", metavar="FILE", help="a self-contained viewer page")
    s.add_argument("--plots", metavar="DIR", help="folder for trajectory.png and velocity_factors.png")
    s.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    s.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    s.set_defaults(func=_synthesize)

    d = sub.add_parser("demo", help="a dance from the shipped model: keyframes and controls from its example clip")
    d.add_argument("--checkpoint", metavar="CK", help="default: checkpoints/melody.pt of this repository")
    d.add_argument("--out", default="keydance-demo", metavar="DIR")
    d.add_argument("--length", type=int, default=100, metavar="N", help="frames per segment (two segments)")
    d.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    d.set_defaults(func=_demo)

