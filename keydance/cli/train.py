"""``keydance train`` (the paper's network; with ``--method transformer`` the whole-window
Transformer, with ``--method rmi`` the RMI baseline),
``keydance plot-training``, and the checkpoint tools ``keydance average`` and ``keydance slim``;
torch loads only when they run."""

from __future__ import annotations

from pathlib import Path

from keydance.errors import KeydanceError
from keydance.model.config import ABLATIONS
from keydance.settings import COUNT, SEED, THREADS, Range

#: --max-minutes: above 0, at most a year
MINUTES = Range(0, 525600, lo_open=True)
#: an averaging weight
WEIGHT = Range(0, 1)


def _train(args) -> None:
    from keydance.settings import check_device, check_threads

    check_threads(args.threads)
    check_device(args.device)
    if args.max_minutes is not None:
        MINUTES.check("--max-minutes", args.max_minutes)
    if args.reference_step:
        from keydance.model import use_reference_step

        use_reference_step()
    if args.method == "rmi":
        from keydance.baselines.rmi import build_rmi_config
        from keydance.training.loop import train_rmi

        if args.ablation:
            raise KeydanceError("--ablation applies to the paper's network, not to --method rmi")
        cfg = None if args.resume else build_rmi_config(args.preset, args.config, args.seed)
        summary = train_rmi(args.data, args.out, max_steps=args.max_steps, preset=args.preset, config=cfg,
                            resume=args.resume, device=args.device, progress=not args.quiet,
                            skeleton=args.skeleton, max_minutes=args.max_minutes)
    else:
        from keydance.training.loop import train

        if args.method == "transformer":
            from keydance.model.transformer import build_transformer_config

            if args.ablation:
                raise KeydanceError("--ablation applies to the paper's network, not to --method transformer")
            cfg = build_transformer_config(args.preset, args.config, args.seed)
        else:
            from keydance.model import build_config

            cfg = build_config(args.preset, args.config, args.ablation, args.seed)
        if args.init_from:
            cfg.train.init_from = str(args.init_from)
        summary = train(cfg, args.data, args.out, max_steps=args.max_steps, resume=args.resume,
                        device=args.device, progress=not args.quiet, skeleton=args.skeleton,
                        no_compile=args.no_compile, max_minutes=args.max_minutes,
                        teacher=_teacher(cfg, args.out, args.resume))
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        print(f"step {summary['step']}, epoch {summary['epoch']}, best validation LRP "
              f"{summary['best_val']:.2f} -> {summary['run']}")


def _teacher(cfg, out, resume: bool):
    """The control-augmented windows' teacher when the run's config asks for one
    (``train.vfac_teacher``; a resumed run's own config.json decides), else None."""
    path = cfg.train.vfac_teacher
    saved = Path(out) / "config.json"
    if resume and saved.is_file():
        import json

        path = json.loads(saved.read_text()).get("train", {}).get("vfac_teacher", "")
    if not path:
        return None
    from keydance.synthesis.teacher import FollowTeacher

    return FollowTeacher(path)


def _plot_training(args) -> None:
    from keydance.render.training import convergence_line, plot_training

    out, conv = plot_training(args.run, args.output, args.before)
    print(convergence_line(conv))
    print(out)


def _average(args) -> None:
    from keydance.checkpoint import average_checkpoints, averaged_of_text

    out = average_checkpoints(args.checkpoints, args.output, weights=args.weights, force=args.force)
    print(f"{args.output}: the average of {averaged_of_text(out)}")


def _slim(args) -> None:
    from keydance.checkpoint import slim_checkpoint

    ck = slim_checkpoint(args.checkpoint, args.output, args.example, args.example_start, force=args.force,
                         version=args.version)
    print(f"{args.output}: step {ck.get('step')} of {Path(args.checkpoint).name}, without the optimiser state "
          f"({Path(args.output).stat().st_size / 1e6:.1f} MB)")


def register(sub) -> None:
    t = sub.add_parser("train", help="train the network (also under torchrun for DDP)")
    t.add_argument("--method", choices=("keydance", "transformer", "rmi"), default="keydance",
                   help="the paper's network (default), the whole-window Transformer in-betweener or the RMI "
                        "baseline (Harvey et al. 2020)")
    t.add_argument("--preset", choices=("cpu", "paper"), default="cpu")
    t.add_argument("--config", help="TOML or JSON file of overrides, e.g. {\"train\": {\"lr\": 0.001}}")
    t.add_argument("--data", nargs="+", required=True, help="data folders, clips or a prepared cache")
    t.add_argument("--out", required=True, metavar="RUN")
    t.add_argument("--max-steps", type=COUNT.arg, help=COUNT.help("stop after this many steps"))
    t.add_argument("--max-minutes", type=MINUTES.arg, metavar="M",
                   help=MINUTES.help("stop after M minutes of wall clock, saving checkpoint-last (go on with --resume)"))
    t.add_argument("--resume", action="store_true")
    t.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    t.add_argument("--seed", type=SEED.arg, help=SEED.help("the config's train.seed"))
    t.add_argument("--ablation", choices=ABLATIONS)
    t.add_argument("--skeleton")
    t.add_argument("--threads", type=THREADS.arg, default=0, help=THREADS.help("torch CPU threads (0 = torch's default)"))
    t.add_argument("--quiet", action="store_true")
    t.add_argument("--init-from", metavar="CK",
                   help="start from this checkpoint's weights with a fresh optimiser and step count (a fine-tune; "
                        "same network config and split)")
    t.add_argument("--no-compile", action="store_true",
                   help="train without torch.compile even where the config (or a resumed run's) asks for it")
    t.add_argument("--reference-step", action="store_true",
                   help="the plain per-frame slicing and written-out attention (same numbers, slower; "
                        "the baseline of benchmarks/bench_convergence.py)")
    t.set_defaults(func=_train)

    p = sub.add_parser("plot-training", help="draw a run's loss and validation curves to a PNG")
    p.add_argument("run")
    p.add_argument("-o", "--output", help="PNG path (default RUN/training.png)")
    p.add_argument("--before", metavar="PREV",
                   help="the run (or its metrics.jsonl) this one was --init-from: its curve comes first")
    p.set_defaults(func=_plot_training)

    a = sub.add_parser("average", help="a weight average of checkpoints fine-tuned from the same start "
                                       "(a \"model soup\"; the shipped melody.pt is one)")
    a.add_argument("checkpoints", nargs="+", metavar="CK")
    a.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="the averaged checkpoint (a new file, or an earlier average)")
    a.add_argument("--weights", nargs="+", type=WEIGHT.arg, metavar="W",
                   help="one weight per checkpoint, each in [0, 1], summing to 1 (default: uniform)")
    a.add_argument("--force", action="store_true", help="replace an existing file that is not an earlier average")
    a.set_defaults(func=_average)

    s = sub.add_parser("slim", help="a checkpoint without its optimiser state, for shipping (a third of the size)")
    s.add_argument("checkpoint", metavar="CK")
    s.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="the slim copy (a new file, or an earlier slim copy)")
    s.add_argument("--force", action="store_true", help="replace an existing file that is not an earlier slim copy")
    s.add_argument("--example", metavar="CLIP",
                   help="the demo's keyframes and controls from this clip of the checkpoint's split (a test clip "
                        "for an honest demo) instead of a training clip")
    s.add_argument("--example-start", type=int, default=0, metavar="K", help="the example's first frame in CLIP")
    s.add_argument("--version", metavar="NAME", help="the model's name for its card, e.g. 'melody 2026.12'")
    s.set_defaults(func=_slim)

