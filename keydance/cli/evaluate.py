"""Registration of the evaluation commands: ``inbetween`` (the batch contract) and ``evaluate``."""

from __future__ import annotations

import json
import re
from pathlib import Path

from keydance.errors import KeydanceError


def _read_requests(path: Path) -> list[dict]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise KeydanceError("requests file not found", path) from None
    except UnicodeDecodeError:
        raise KeydanceError("requests file is not UTF-8 text", path) from None
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except ValueError as err:
            raise KeydanceError(f"not a JSON object ({err.msg})", path, n) from None
        if not isinstance(r, dict) or not {"clip", "start", "length"} <= set(r):
            raise KeydanceError('expected {"clip": PATH, "start": K1, "length": N}', path, n)
        if not isinstance(r["start"], int) or not isinstance(r["length"], int) or r["start"] < 0 or r["length"] < 1:
            raise KeydanceError("start must be an integer >= 0 and length an integer >= 1", path, n)
        r["_line"] = n
        out.append(r)
    if not out:
        raise KeydanceError("no requests in the file", path)
    return out


def _method_fn(method: str, checkpoint: str | None, follow: bool = True):
    """(predict_fn, skeleton or None) for a method name."""
    if method in ("interpolation", "interpolation+follow"):
        from keydance.baselines.interpolation import predict

        if method == "interpolation+follow":
            from keydance.synthesis.follow import following

            return following(predict, None), None
        return predict, None
    if checkpoint is None:
        raise KeydanceError(f"--method {method} needs --checkpoint")
    from keydance.checkpoint import build_model, load_checkpoint

    ck = load_checkpoint(checkpoint)
    if method == "rmi":
        from keydance.baselines.rmi import predict_fn_from_checkpoint

        return predict_fn_from_checkpoint(ck)
    from keydance.inference import model_predict_fn

    net, _, skel = build_model(ck)
    return model_predict_fn(net, skel, follow=follow), skel


def _inbetween(args) -> None:
    import numpy as np

    from keydance.errors import atomic_write, check_output_path
    from keydance.io import load_motion

    req_path = Path(args.requests)
    out = check_output_path(args.out, [req_path])
    if out.suffix.lower() != ".npz":
        raise KeydanceError("output must end in .npz", out)
    reqs = _read_requests(req_path)
    fn, skel = _method_fn(args.method, args.checkpoint, follow=not args.no_follow)
    motions: dict[str, object] = {}
    groups: dict[tuple[str, int], list[int]] = {}
    for i, r in enumerate(reqs):
        clip = str(r["clip"])
        if clip not in motions:
            try:
                motions[clip] = load_motion(clip, skeleton=skel)
            except KeydanceError as err:
                raise KeydanceError(f"request {i} (line {r['_line']}): {err}", req_path) from None
            if motions[clip].skeleton is None:
                raise KeydanceError(f"request {i}: cannot tell the skeleton of {clip}", req_path, r["_line"])
        T = motions[clip].num_frames
        if r["start"] + r["length"] >= T:
            raise KeydanceError(f"request {i}: frames {r['start']}..{r['start'] + r['length']} pass the end of "
                                f"{clip} ({T} frames)", req_path, r["_line"])
        groups.setdefault((clip, r["length"]), []).append(i)
    arrays = {}
    for (clip, N), ids in groups.items():
        motion = motions[clip]
        pred = fn(motion, [(reqs[i]["start"], N) for i in ids])
        root = motion.skeleton.root_index
        for b, i in enumerate(ids):
            arrays[f"positions_{i}"] = pred[b].astype(np.float64)
            arrays[f"root_{i}"] = pred[b][:, root].astype(np.float64)
    first = next(iter(motions.values()))
    arrays["joints"] = np.array(first.skeleton.joints)
    with atomic_write(out) as fh:
        np.savez_compressed(fh, **arrays)
    print(f"{len(reqs)} transitions -> {out}")


def _stem(name: str) -> str:
    return re.sub(r"-[0-9a-f]{6}$", "", name)


def _evaluate(args) -> None:
    from keydance.data.cache import find_clips
    from keydance.evaluate.protocol import evaluate_methods, format_markdown, to_json
    from keydance.io import load_motion

    methods: dict = {}
    skel = None
    test_stems = None
    for name in args.methods:
        if name == "model":
            continue
        if name not in ("interpolation", "interpolation+follow", "rmi"):
            raise KeydanceError(f"unknown method {name!r}; choose model, interpolation, interpolation+follow, rmi")
    for ck_path in args.checkpoint or []:
        from keydance.checkpoint import build_model, load_checkpoint
        from keydance.inference import model_predict_fn

        ck = load_checkpoint(ck_path)
        label = Path(ck_path).parent.name if Path(ck_path).stem.startswith("checkpoint") else Path(ck_path).stem
        if ck["config"].get("kind") == "rmi":
            from keydance.baselines.rmi import predict_fn_from_checkpoint

            fn, s = predict_fn_from_checkpoint(ck)
            methods[f"RMI ({label})"] = fn  # the baseline as published
            if args.follow == "both":
                from keydance.synthesis.follow import following

                methods[f"RMI ({label}) + follow"] = following(fn, s)
        else:
            net, _, s = build_model(ck)
            if args.follow in ("off", "both"):
                methods[f"{label} (network only)"] = model_predict_fn(net, s, follow=False)
            if args.follow in ("on", "both"):
                methods[label] = model_predict_fn(net, s, follow=True)
        if skel is not None and s.name != skel.name:
            raise KeydanceError("checkpoints of different skeletons", ck_path)
        skel = s
        if args.split == "test":
            stems = {_stem(n) for n, sp in (ck.get("split") or {}).items() if sp == "test"}
            test_stems = stems if test_stems is None else test_stems & stems
    for name, label in (("interpolation+follow", "Interpolation + follow"), ("interpolation", "Interpolation")):
        if name in args.methods:
            methods = {label: _method_fn(name, None)[0], **methods}
    if not methods:
        raise KeydanceError("nothing to evaluate: give --checkpoint and/or --methods interpolation")
    files = find_clips(args.data)
    if test_stems is not None:
        files = [f for f in files if (f.name if f.is_dir() else f.stem) in test_stems]
        if not files:
            raise KeydanceError("none of the checkpoint's test clips is in --data (use --split all)")
    clips = [load_motion(f, skeleton=skel) for f in files]
    results = evaluate_methods(methods, clips, args.lengths, stride=args.stride)
    md = format_markdown(results)
    print(f"{len(clips)} clips: {', '.join(f.name if f.is_dir() else f.stem for f in files)}\n")
    print(md)
    if args.out:
        from keydance.errors import atomic_write

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        protocol = dict(lengths=list(args.lengths), stride=args.stride, split=args.split)
        with atomic_write(out / "results.json", "w") as fh:
            fh.write(to_json(results, clips=[str(f) for f in files], protocol=protocol))
        with atomic_write(out / "results.md", "w") as fh:
            fh.write(md)
        _plot(results, args.lengths, out / "lrp.png")
        print(f"wrote {out}/results.json, results.md, lrp.png")


def _plot(results, lengths, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for name, res in results.items():
        per = res["lengths"]
        for ax, key in zip(axes, ("LRP", "AVF", "ART")):
            ax.plot(list(lengths), [per[N][key] if N in per else float("nan") for N in lengths], "o-", label=name)
            ax.set_title(key)
            ax.set_xlabel("transition length N (frames)")
    axes[0].set_ylabel("cm")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def register(sub) -> None:
    b = sub.add_parser("inbetween", help="batch in-betweening: one transition per JSONL request line")
    b.add_argument("--checkpoint")
    b.add_argument("--requests", required=True, metavar="REQ.jsonl")
    b.add_argument("--out", required=True, metavar="OUT.npz")
    b.add_argument("--method", choices=("model", "interpolation", "interpolation+follow", "rmi"), default="model")
    b.add_argument("--no-follow", action="store_true",
                   help="model: the network's own speeds, without the velocity-factor following step")
    b.set_defaults(func=_inbetween)

    e = sub.add_parser("evaluate", help="LRP / AVF / ART and more per transition length (SPEC 7)")
    e.add_argument("--checkpoint", nargs="*", default=[])
    e.add_argument("--data", nargs="+", required=True)
    e.add_argument("--lengths", nargs="+", type=int, default=[10, 50, 100, 150])
    e.add_argument("--methods", nargs="*", default=["interpolation", "model"])
    e.add_argument("--split", choices=("test", "all"), default="test",
                   help="test: only the clips the checkpoint held out (default); all: every clip given")
    e.add_argument("--stride", type=int, default=25)
    e.add_argument("--follow", choices=("on", "off", "both"), default="on",
                   help="keydance rows with the velocity-factor following step, without it, or both "
                        "(both also adds RMI + follow rows; RMI alone is always the published method)")
    e.add_argument("--out", metavar="DIR")
    e.set_defaults(func=_evaluate)

