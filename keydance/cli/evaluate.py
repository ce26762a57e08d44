"""Registration of the evaluation commands: ``inbetween`` (the batch contract) and ``evaluate``; the
work is in ``keydance.evaluate.protocol`` and ``keydance.evaluate.report``."""

from __future__ import annotations

import functools
import json
from pathlib import Path

from keydance.errors import KeydanceError
from keydance.evaluate import DEFAULT_METHODS, FOLLOW_CHOICES, LENGTHS, LEVELS, METHODS, SPLITS, STRIDE


#: The fields a request line may carry; any other is refused (a misspelt field would otherwise
#: change nothing without a word).
REQUEST_FIELDS = {"clip", "start", "length", "keys", "controls"}


def _read_requests(path: Path) -> list[dict]:
    """The request lines: ``{"clip", "start", "length"}`` (a pair of keys) or ``{"clip", "keys":
    [K0, K1, ...]}`` (a chain), each with an optional ``"controls"`` level; every request gets
    ``frames``, its keys' frames."""
    from keydance.synthesis.controls import MAX_LENGTH, MIN_LENGTH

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
        form = ('expected {"clip": PATH, "start": K1, "length": N} or {"clip": PATH, "keys": [K0, K1, ...]}, '
                'with an optional "controls": LEVEL')
        if not isinstance(r, dict) or "clip" not in r:
            raise KeydanceError(form, path, n)
        unknown = sorted(set(r) - REQUEST_FIELDS)
        if unknown:
            raise KeydanceError(f"unknown request field {unknown[0]!r} (known: {', '.join(sorted(REQUEST_FIELDS))})",
                                path, n)
        if not isinstance(r["clip"], str):
            raise KeydanceError("clip must be a path (a string)", path, n)
        if "keys" in r:
            if "start" in r or "length" in r:
                raise KeydanceError('give "keys", or "start" and "length", not both', path, n)
            keys = r["keys"]
            if (not isinstance(keys, list) or len(keys) < 2
                    or not all(isinstance(k, int) and not isinstance(k, bool) for k in keys)):
                raise KeydanceError("keys must be a list of at least two integer frames", path, n)
            frames = keys
        else:
            if not {"start", "length"} <= set(r):
                raise KeydanceError(form, path, n)
            if (not isinstance(r["start"], int) or not isinstance(r["length"], int) or isinstance(r["start"], bool)
                    or isinstance(r["length"], bool)):
                raise KeydanceError("start and length must be integers", path, n)
            frames = [r["start"], r["start"] + r["length"]]
        if frames[0] < 0:
            raise KeydanceError(f"the first key's frame must be >= 0, got {frames[0]}", path, n)
        for a, b in zip(frames, frames[1:]):
            if not MIN_LENGTH <= b - a <= MAX_LENGTH:
                raise KeydanceError(f"keys {a} and {b} are {b - a} frames apart; a transition is {MIN_LENGTH} to "
                                    f"{MAX_LENGTH} frames (keys in increasing order)", path, n)
        level = r.get("controls", "recorded")
        if level not in LEVELS:
            raise KeydanceError(f"unknown controls level {level!r}; choose {', '.join(LEVELS)}", path, n)
        r["controls"], r["frames"], r["_line"] = level, frames, n
        out.append(r)
    if not out:
        raise KeydanceError("no requests in the file", path)
    return out


def _inbetween(args) -> None:

    from keydance.errors import check_output_path
    from keydance.evaluate.protocol import predict_fn_for
    from keydance.io import load_motion

    req_path = Path(args.requests)
    out = check_output_path(args.out, [req_path])
    if out.suffix.lower() != ".npz":
        raise KeydanceError("output must end in .npz", out)
    reqs = _read_requests(req_path)
    fns: dict[str, tuple] = {}

    def method_at(level: str, r: dict):
        if level not in fns:
            try:
                fns[level] = predict_fn_for(args.method, args.checkpoint, follow=not args.no_follow, level=level,
                                            data=args.train_data)
            except KeydanceError as err:
                raise KeydanceError(f"request {r['_i']} (line {r['_line']}): {err}", req_path) from None
        return fns[level]

    motions: dict[str, object] = {}
    skel = None
    groups: dict[tuple[str, int, str], list[int]] = {}
    chains: list[int] = []
    for i, r in enumerate(reqs):
        r["_i"] = i
        fn, skel = method_at(r["controls"], r)
        clip = r["clip"]
        if clip not in motions:
            try:
                motions[clip] = load_motion(clip, skeleton=skel)
            except KeydanceError as err:
                raise KeydanceError(f"request {i} (line {r['_line']}): {err}", req_path) from None
            if motions[clip].skeleton is None:
                raise KeydanceError(f"request {i}: cannot tell the skeleton of {clip}", req_path, r["_line"])
        T = motions[clip].num_frames
        if r["frames"][-1] >= T:
            raise KeydanceError(f"request {i}: frames {r['frames'][0]}..{r['frames'][-1]} pass the end of "
                                f"{clip} ({T} frames)", req_path, r["_line"])
        if len(r["frames"]) == 2:
            groups.setdefault((clip, r["frames"][1] - r["frames"][0], r["controls"]), []).append(i)
        else:
            chains.append(i)
    _write_answers(out, reqs, motions, fns, groups, chains, args)


def _write_answers(out: Path, reqs: list[dict], motions: dict, fns: dict, groups: dict, chains: list[int],
                   args) -> None:
    """Fill every request (pairs batched by clip, length and level; chains one by one) and
    write the answers file atomically."""
    import numpy as np

    from keydance.errors import atomic_write

    arrays = {}
    for (clip, N, level), ids in groups.items():
        motion = motions[clip]
        pred = fns[level][0](motion, [(reqs[i]["start"], N) for i in ids])
        for b, i in enumerate(ids):
            arrays[f"positions_{i}"] = pred[b].astype(np.float64)
    for i in chains:
        arrays[f"positions_{i}"] = _fill_chain(args, fns, reqs[i], motions[reqs[i]["clip"]])
    for i in range(len(reqs)):
        root = motions[reqs[i]["clip"]].skeleton.root_index
        arrays[f"root_{i}"] = arrays[f"positions_{i}"][:, root]
    first = next(iter(motions.values()))
    arrays["joints"] = np.array(first.skeleton.joints)
    with atomic_write(out) as fh:
        np.savez_compressed(fh, **arrays)
    print(f"{len(reqs)} requests -> {out}")


@functools.cache
def _network(checkpoint: str):
    """The checkpoint's network, built once for every chain request of the file."""
    from keydance.checkpoint import build_model, load_checkpoint

    return build_model(load_checkpoint(checkpoint))[0]


def _fill_chain(args, fns: dict, r: dict, motion):
    """One chain request's frames K0..K_last: the model fills it at its level in one pass, key to
    key (``keydance.synthesis.inference.generate_chain``); another method fills each segment."""
    import numpy as np

    frames, level = r["frames"], r["controls"]
    fn, skel = fns[level]
    if args.method != "model":
        segs = [fn(motion, [(a, b - a)])[0] for a, b in zip(frames, frames[1:])]
        return np.concatenate([segs[0][:1]] + [s[1:] for s in segs]).astype(np.float64)
    from keydance.features import motion_features
    from keydance.synthesis.inference import generate_chain

    net = _network(args.checkpoint)
    pos, feats = motion.select(skel.joints), motion_features(motion, skel)
    k0, k1 = frames[0], frames[-1]
    return generate_chain(net, skel, pos[frames], frames, level, trajectory=feats.root_position[k0:k1 + 1],
                          factors=feats.velocity_factors[k0:k1 + 1], before=pos[k0 - 1] if k0 > 0 else None,
                          follow=not args.no_follow)


def _evaluate(args) -> None:
    from keydance.evaluate.protocol import clip_stem, evaluate_checkpoints
    from keydance.evaluate.report import JSON_NAME, MARKDOWN_NAME, PLOT_NAME, save_report_folder

    if args.matching_k is not None and args.matching_k < 1:
        raise KeydanceError(f"--matching-k must be at least 1, got {args.matching_k}")
    if args.out and Path(args.out).exists() and not Path(args.out).is_dir():
        raise KeydanceError("--out names a file; it must be a folder (made if missing)", args.out)
    run = evaluate_checkpoints(args.data, args.checkpoint or [], args.methods, args.lengths, stride=args.stride,
                               split=args.split, follow=args.follow, group_by=args.group_by,
                               controls=args.controls, matching_k=args.matching_k)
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
    b.add_argument("--train-data", nargs="+", metavar="DATA",
                   help="matching: the folders holding the checkpoint's training clips (default: those it trained from)")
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
    e.add_argument("--controls", nargs="+", choices=LEVELS, default=["recorded"], metavar="LEVEL",
                   help="the control levels every method is given: recorded (the clip's per-frame path and "
                        "factors; the paper's protocol, the default), speeds (its path, each factor's mean), "
                        "sketch (a straight path, the means), keys (neither); rows per level")
    e.add_argument("--matching-k", type=int, metavar="K",
                   help="matching: how many training windows are averaged (default: the one chosen on validation)")
    e.add_argument("--out", metavar="DIR")
    e.set_defaults(func=_evaluate)

