"""Registration of the evaluation commands: ``inbetween`` (the batch contract) and ``evaluate``; the
work is in ``keydance.evaluate.protocol`` and ``keydance.evaluate.report``."""

from __future__ import annotations

import json
from pathlib import Path

from keydance.errors import KeydanceError
from keydance.evaluate import DEFAULT_METHODS, FOLLOW_CHOICES, LENGTHS, METHODS, SPLITS, STRIDE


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


def _inbetween(args) -> None:
    import numpy as np

    from keydance.errors import atomic_write, check_output_path
    from keydance.evaluate.protocol import predict_fn_for
    from keydance.io import load_motion

    req_path = Path(args.requests)
    out = check_output_path(args.out, [req_path])
    if out.suffix.lower() != ".npz":
        raise KeydanceError("output must end in .npz", out)
    reqs = _read_requests(req_path)
    fn, skel = predict_fn_for(args.method, args.checkpoint, follow=not args.no_follow)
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


def _evaluate(args) -> None:
    from keydance.evaluate.protocol import clip_stem, evaluate_checkpoints
    from keydance.evaluate.report import JSON_NAME, MARKDOWN_NAME, PLOT_NAME, save_report_folder

    run = evaluate_checkpoints(args.data, args.checkpoint or [], args.methods, args.lengths, stride=args.stride,
                               split=args.split, follow=args.follow, group_by=args.group_by)
    print(f"{len(run['clips'])} clips: {', '.join(clip_stem(Path(c)) for c in run['clips'])}\n")
    print(run["markdown"])
    if args.out:
        out = save_report_folder(run, args.out)
        print(f"wrote {out}/{JSON_NAME}, {MARKDOWN_NAME}, {PLOT_NAME}")


def register(sub) -> None:
    b = sub.add_parser("inbetween", help="batch in-betweening: one transition per JSONL request line")
    b.add_argument("--checkpoint")
    b.add_argument("--requests", required=True, metavar="REQ.jsonl")
    b.add_argument("--out", required=True, metavar="OUT.npz")
    b.add_argument("--method", choices=METHODS, default="model")
    b.add_argument("--no-follow", action="store_true",
                   help="model: the network's own speeds, without the velocity-factor following step")
    b.set_defaults(func=_inbetween)

    e = sub.add_parser("evaluate", help="LRP / AVF / ART and more per transition length (SPEC 7)")
    e.add_argument("--checkpoint", nargs="*", default=[])
    e.add_argument("--data", nargs="+", required=True)
    e.add_argument("--lengths", nargs="+", type=int, default=list(LENGTHS))
    e.add_argument("--methods", nargs="*", default=list(DEFAULT_METHODS))
    e.add_argument("--split", choices=SPLITS, default="test",
                   help="test: only the clips the checkpoint held out (default); val: its validation "
                        "clips (for choosing checkpoints and recipes); all: every clip given")
    e.add_argument("--stride", type=int, default=STRIDE)
    e.add_argument("--follow", choices=FOLLOW_CHOICES, default="on",
                   help="keydance rows with the velocity-factor following step, without it, or both "
                        "(both also adds RMI + follow rows; RMI alone is always the published method)")
    e.add_argument("--group-by", metavar="REGEX",
                   help="also a row per group of clips: the pattern's first group in each clip's name "
                        "(for melody, the style letter: 'DANCE_([A-Z])_')")
    e.add_argument("--out", metavar="DIR")
    e.set_defaults(func=_evaluate)

