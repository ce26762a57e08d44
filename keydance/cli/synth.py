"""Registration of the synthesis commands (synthesize, demo); the work is in
``keydance.synthesis.pipeline`` and ``keydance.demo``, imported (with torch) only when a command runs."""

from __future__ import annotations

import sys
import warnings
from contextlib import contextmanager

from keydance.model.controls import LEVELS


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


def _synthesize(args) -> None:
    from pathlib import Path

    from keydance.errors import KeydanceError, staged_writes
    from keydance.outputs import check_new_folder, check_outputs
    from keydance.render.previews import write_previews
    from keydance.settings import check_device, check_threads
    from keydance.synthesis.controls import FACTOR, PART_SCALE, parse_part_values
    from keydance.synthesis.export import check_output, variant_path
    from keydance.synthesis.keyframes import parse_keyframe_arg
    from keydance.synthesis.pipeline import load_model, summary_lines, synthesize

    check_threads(args.threads)
    check_device(args.device)
    keys = [parse_keyframe_arg(k) for k in args.keyframes]
    inputs = [args.checkpoint] + [p for p, _ in keys] + [f for f in (args.velocity_curve,) if f]
    if args.trajectory and args.trajectory.lower().endswith(".csv"):
        inputs.append(args.trajectory)
    part_scale = parse_part_values(args.part_scale, "--part-scale", PART_SCALE) if args.part_scale else None
    part_factors = parse_part_values(args.part_factors, "--part-factors", FACTOR) if args.part_factors else None
    # Every output, checked before anything runs or is written (keydance.outputs).
    outs = [check_output(variant_path(args.out, k), None, inputs) for k in range(args.variants)]
    for flag, suffix in (("gif", ".gif"), ("mp4", ".mp4"), ("html", ".html")):
        value = getattr(args, flag)
        if value and Path(value).suffix.lower() != suffix:
            raise KeydanceError(f"--{flag} output must end in {suffix}", value)
    previews = [Path(p) for p in (args.gif, args.mp4, args.html) if p]
    plots = Path(args.plots) if args.plots else None
    new_plots = plots is not None and not plots.exists()
    if plots is not None:
        check_new_folder(plots)
        if not new_plots:
            previews += [plots / "trajectory.png", plots / "velocity_factors.png"]
    check_outputs(outs + previews, inputs, force=args.force)
    if args.mp4:
        from keydance.render.animation import mp4_writer_available

        if mp4_writer_available() is None:
            raise KeydanceError("--mp4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg) or an ffmpeg "
                                "program on PATH; use --gif instead", args.mp4)
    model = load_model(args.checkpoint)  # built once: synthesize takes it as it is
    with _warnings_to_stderr():
        result = synthesize(model, keys, args.lengths, trajectory=args.trajectory,
                            velocity_scale=args.velocity_scale, part_scale=part_scale, velocity_curve=args.velocity_curve, part_factors=part_factors,
                            foot_lock=args.foot_lock, variants=args.variants, seed=args.seed, device=args.device,
                            follow=not args.no_follow, level=args.controls)
    try:
        with staged_writes():  # all of them, or (on any failure) none
            written = [result.save(out, variant=k, inputs=inputs, rigid_bones=args.rigid_bones)
                       for k, out in enumerate(outs)]
            written += write_previews(result, gif=args.gif, mp4=args.mp4, html=args.html, plots=args.plots)
    except BaseException:
        if new_plots and plots.is_dir() and not any(plots.iterdir()):
            plots.rmdir()
        raise
    for p in written:
        print(f"wrote {p}")
    for line in summary_lines(result):
        print(line)


def _demo(args) -> None:
    from keydance.demo import run_demo

    from keydance.settings import check_threads

    check_threads(args.threads)
    with _warnings_to_stderr():
        files = run_demo(args.checkpoint, args.out, length=args.length)
    for f in files:
        print(f)


def register(sub) -> None:
    from keydance.settings import SEED, THREADS, Range
    from keydance.synthesis.controls import LENGTH, VELOCITY_SCALE
    from keydance.synthesis.pipeline import MAX_VARIANTS

    s = sub.add_parser(
        "synthesize", help="generate a dance through keyframes, steered by a trajectory and velocity factors",
        description="Generate a dance through keyframes (CLIP@FRAME, any file `convert` reads) with a length per "
                    "segment, steered by a root trajectory and the five velocity factors.")
    s.add_argument("--checkpoint", required=True, metavar="CK", help="a trained checkpoint (.pt)")
    s.add_argument("--keyframes", nargs="+", required=True, metavar="CLIP@FRAME",
                   help="two or more keyframes, each a frame of a motion file")
    s.add_argument("--lengths", nargs="+", required=True, type=int, metavar="N",  # checked per segment, named
                   help=LENGTH.help("frames between consecutive keyframes, each"))
    s.add_argument("--trajectory", metavar="SPEC",
                   help="clip (default with one clip), spline, line, arc:RADIUS_CM, jump:HEIGHT_CM[:FRAMES], "
                        "squat:DEPTH_CM[:FRAMES], BASE+jump:H, or a CSV of frame,x,y,z; without it, keys from "
                        "several clips: the path predicted where the model can (else spline)")
    s.add_argument("--controls", choices=tuple(LEVELS), metavar="LEVEL",
                   help="how the controls given are read: recorded (every frame), speeds (the path, a mean "
                        "speed per part and segment), sketch (the path roughly, the means), keys (neither)")
    s.add_argument("--velocity-scale", type=VELOCITY_SCALE.arg, default=1.0, metavar="S",
                   help=VELOCITY_SCALE.help("multiply every velocity factor"))
    s.add_argument("--part-scale", metavar="PART=S,...",
                   help="per-part multipliers, e.g. right_arm=1.5,left_leg=1.5 (each in [0, 100])")
    s.add_argument("--part-factors", metavar="PART=V,...",
                   help="constant factors in cm/frame for the named parts (each in [0, 1000]; the factors times "
                        "the scales are clamped to 1000, with a warning)")
    s.add_argument("--velocity-curve", metavar="CSV",
                   help="factors over time: frame + 5 columns, or a header frame,<part>,... naming some parts "
                        "(cm/frame, each in [0, 1000]); a trajectory CSV's x, y, z are in [-1e5, 1e5] cm")
    s.add_argument("--foot-lock", action="store_true", help="pin planted feet, solve the legs by two-bone IK")
    s.add_argument("--no-follow", action="store_true",
                   help="keep the network's own speeds (skip the velocity-factor following step)")
    variants = Range(1, MAX_VARIANTS, integer=True)
    s.add_argument("--variants", type=variants.arg, default=1, metavar="K",
                   help=variants.help("K candidates (perturbed controls); candidate k>0 is written to OUT-vK"))
    s.add_argument("--seed", type=SEED.arg, default=0, help=SEED.help())
    s.add_argument("--out", required=True, metavar="OUT", help="OUT.bvh, OUT.npz or OUT.json")
    s.add_argument("--force", action="store_true",
                   help="replace existing files that keydance did not write (an output keydance wrote earlier is "
                        "replaced anyway)")
    s.add_argument("--rigid-bones", action="store_true",
                   help="a points skeleton's .bvh (melody) on fixed bones, without the position channels "
                        "that put each joint exactly on its point (docs/point-bvh.md)")
    s.add_argument("--gif", metavar="FILE")
    s.add_argument("--mp4", metavar="FILE")
    s.add_argument("--html", metavar="FILE", help="a self-contained viewer page")
    s.add_argument("--plots", metavar="DIR", help="folder for trajectory.png and velocity_factors.png")
    s.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    s.add_argument("--threads", type=THREADS.arg, default=0, help=THREADS.help("torch CPU threads (0 = torch's default)"))
    s.set_defaults(func=_synthesize)

    d = sub.add_parser("demo", help="a dance from the shipped model: keyframes and controls from its example clip")
    d.add_argument("--checkpoint", metavar="CK", help="default: checkpoints/melody.pt of this repository")
    d.add_argument("--out", default="keydance-demo", metavar="DIR")
    d.add_argument("--length", type=LENGTH.arg, default=100, metavar="N",
                   help=LENGTH.help("frames per segment (two segments)"))
    d.add_argument("--threads", type=THREADS.arg, default=0, help=THREADS.help("torch CPU threads (0 = torch's default)"))
    d.set_defaults(func=_demo)

