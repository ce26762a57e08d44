"""``keydance convert``, ``features``, ``info`` and ``prepare``: the data commands (no torch)."""

from __future__ import annotations

import json
from pathlib import Path

from keydance.data import cache as split
from keydance.data import overlap
from keydance.errors import KeydanceError
from keydance.settings import Range

#: rows ``keydance overlap`` prints (0 = all)
TOP = Range(0, None, integer=True)


def _convert(args) -> None:
    from keydance.io import load_motion, save_motion
    from keydance.outputs import check_outputs

    check_outputs([args.output], [args.input], force=args.force)  # before the rig fit prints a line
    motion = load_motion(args.input, skeleton=args.skeleton, drop_joints=args.drop_joints)
    to_rig = Path(args.output).suffix.lower() == ".bvh" and not motion.has_rotations and motion.skeleton is not None
    if args.rigid_bones and not to_rig:
        raise KeydanceError("--rigid-bones applies only to a points skeleton's clip written as .bvh (this input "
                            "has rotations of its own, or the output is not .bvh)", args.input)
    if to_rig:
        motion = _points_to_rig(motion, rigid=args.rigid_bones)
    save_motion(motion, args.output, inputs=[args.input], force=args.force)


def _points_to_rig(motion, rigid: bool = False):
    """A points skeleton's clip (melody) on its BVH rig: the clip's median bones, its first frame as
    the rest pose, rotations by IK, and (unless rigid) position channels that put every joint on
    its point (keydance.synthesis.rig; docs/point-bvh.md)."""
    from keydance.synthesis.rig import PointsRig

    skel = motion.skeleton
    positions = motion.select(skel.joints)
    rigged, err = PointsRig.from_clip(skel, positions, motion.fps).fit(positions, skel.joints, rigid=rigid)
    print(f"BVH rig of points skeleton {skel.name!r} ({'rigid' if rigid else 'stretching'} bones): joints "
          f"{err.mean():.4f} cm from the clip's positions (mean; {err.max():.4f} cm at most)")
    rigged.skeleton = skel
    return rigged


def _features(args) -> None:
    import numpy as np

    from keydance.errors import atomic_write, check_output_path
    from keydance.features import motion_features
    from keydance.io import load_motion, require_skeleton

    out = check_output_path(args.output, [args.input])
    if out.suffix.lower() != ".npz":
        raise KeydanceError("features output must end in .npz", out)
    motion = load_motion(args.input, skeleton=args.skeleton)
    skel = require_skeleton(motion)
    feats = motion_features(motion, skel)
    with atomic_write(out) as fh:
        np.savez_compressed(fh, joints=np.array(skel.joints), skeleton=np.array(skel.name),
                            fps=np.float64(motion.fps), **feats.as_dict())


def _info(args) -> None:
    path = Path(args.file)
    if path.suffix.lower() == ".pt":
        from keydance.checkpoint import checkpoint_info

        info = checkpoint_info(path)
    else:
        from keydance.io import load_motion

        motion = load_motion(path, skeleton=args.skeleton)
        info = dict(file=str(path), frames=motion.num_frames, fps=round(motion.fps, 6),
                    duration_s=round(motion.num_frames / motion.fps, 4), joints=motion.num_joints,
                    joint_names=motion.joints, rotations=motion.has_rotations,
                    skeleton=motion.skeleton.name if motion.skeleton else None)
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        for k, v in info.items():
            if isinstance(v, list) and len(v) > 8:
                v = ", ".join(map(str, v[:8])) + f", ... ({len(v)})"
            print(f"{k:>12}: {v}")


def _prepare(args) -> None:
    from keydance.data.cache import SplitSettings, prepare

    settings = SplitSettings(args.test_fraction, args.val_fraction, args.seed, args.overlap_threshold, args.min_run,
                             args.margin, args.min_piece, args.style_pattern or None, args.split_candidates)
    index = prepare(args.data, args.output, skeleton=args.skeleton, progress=not args.quiet, settings=settings)
    n = {s: sum(c["split"] == s for c in index["clips"]) for s in ("train", "val", "test")}
    frames = {s: sum(c["frames"] for c in index["clips"] if c["split"] == s) for s in ("train", "val", "test")}
    sm = index["split_summary"]
    print(f"{len(index['clips'])} clips ({n['train']} train, {n['val']} validation, {n['test']} test, "
          f"{index['_reused']} reused) -> {args.output}")
    print(f"shared motion: {sm['pairs']} pairs of clips share a stretch; the largest group of linked clips has "
          f"{sm['largest_group']} clips")
    print(f"frames: {frames['val']} validation, {frames['test']} test; training uses {sm['train_frames']} of its "
          f"{frames['train']}: {sm['cost']} left out as shared with validation or test clips (within "
          f"{settings.threshold:g} cm for {settings.min_run}+ frames, a {settings.margin}-frame margin, pieces under "
          f"{settings.min_piece} frames), {sm['repeated']} as repeats of other training frames")


def _overlap(args) -> None:
    from keydance.data.cache import clip_stem, find_clips
    from keydance.features import motion_features
    from keydance.io import load_motion, require_skeleton

    names, poses = [], []
    for f in find_clips(args.data):
        motion = load_motion(f, skeleton=args.skeleton)
        feats = motion_features(motion, require_skeleton(motion))
        names.append(clip_stem(f))
        poses.append(overlap.pose_vectors(feats.local_positions))
    ov = overlap.find_overlap(names, poses, args.overlap_threshold, args.min_run)
    ordered = overlap.shared_pairs(ov)
    pairs = [p for p in ordered if p.a < p.b]
    if args.json:
        from keydance.errors import atomic_write, check_output_path

        out = check_output_path(args.json, args.data)
        rows = [dict(a=p.a, b=p.b, shared=p.shared, longest=p.longest,
                     stretches=[dict(first=i, last=j - 1, offset=o) for i, j, o in p.stretches]) for p in pairs]
        with atomic_write(out, "w") as fh:
            json.dump(dict(threshold_cm=args.overlap_threshold, min_run=args.min_run, pairs=rows), fh, indent=1)
    print(f"{len(names)} clips, {sum(ov.frames)} frames; {len(pairs)} pairs share a stretch of {args.min_run}+ frames "
          f"within {args.overlap_threshold:g} cm")
    groups = [g for g in overlap.linked_groups(ov, ordered) if len(g) > 1]
    if groups:
        g = groups[0]
        frames = sum(int(ov.frames[ov.names.index(n)]) for n in g)
        print(f"{len(groups)} groups of linked clips; the largest: {len(g)} clips, {frames} frames")
    if pairs:
        print(f"{'clip':<16} {'other':<16} {'shared':>7} {'longest':>8}  stretches (frames of clip -> offset in other)")
    for p in pairs[: args.top or None]:
        st = ", ".join(f"{i}-{j - 1}{o:+d}" for i, j, o in p.stretches[:4])
        more = f", ... ({len(p.stretches)})" if len(p.stretches) > 4 else ""
        print(f"{p.a:<16} {p.b:<16} {p.shared:>7} {p.longest:>8}  {st}{more}")


def register(sub) -> None:
    c = sub.add_parser("convert", help="convert a motion file (BVH, melody JSON, .npz) to .npz, .json or .bvh (a "
                       "points skeleton's clip on its BVH rig)")
    c.add_argument("input")
    c.add_argument("-o", "--output", required=True)
    c.add_argument("--skeleton")
    c.add_argument("--drop-joints", metavar="REGEX", help="remove joints whose names match")
    c.add_argument("--force", action="store_true", help="replace an existing file keydance did not write")
    c.add_argument("--rigid-bones", action="store_true",
                   help="a points skeleton's .bvh on fixed bones, without per-joint position channels")
    c.set_defaults(func=_convert)

    f = sub.add_parser("features", help="per-frame features of a clip to .npz")
    f.add_argument("input")
    f.add_argument("-o", "--output", required=True)
    f.add_argument("--skeleton")
    f.set_defaults(func=_features)

    i = sub.add_parser("info", help="describe a motion file or checkpoint")
    i.add_argument("file")
    i.add_argument("--json", action="store_true")
    i.add_argument("--skeleton")
    i.set_defaults(func=_info)

    pr = sub.add_parser("prepare", help="features for every clip, split and statistics, into a cache")
    pr.add_argument("data", nargs="+")
    pr.add_argument("-o", "--output", required=True, metavar="CACHE")
    pr.add_argument("--skeleton")
    pr.add_argument("--test-fraction", type=split.HELD_SHARE.arg, default=0.2,
                    help=split.HELD_SHARE.help("share of each style's distinct frames held out for testing"))
    pr.add_argument("--val-fraction", type=split.HELD_SHARE.arg, default=0.1,
                    help=split.HELD_SHARE.help("share of each style's distinct frames for validation (checkpoint "
                                               "choice, early stopping, tuning)"))
    pr.add_argument("--seed", type=int, default=0)
    _overlap_args(pr)
    pr.add_argument("--margin", type=split.MARGIN.arg, default=overlap.MARGIN,
                    help=split.MARGIN.help("frames left out of training each side of a stretch shared with a "
                                           "held-out clip"))
    pr.add_argument("--min-piece", type=split.MIN_PIECE.arg, default=overlap.MIN_PIECE,
                    help=split.MIN_PIECE.help("training pieces a cut leaves shorter than this (frames) are dropped: "
                                              "the longest training window"))
    pr.add_argument("--style-pattern", default=overlap.STYLE_PATTERN, metavar="REGEX",
                    help="the style in a clip name (its first group); shares are kept per style; '' for none")
    pr.add_argument("--split-candidates", type=split.CANDIDATES.arg, default=overlap.CANDIDATES,
                    help=split.CANDIDATES.help("seeded candidate splits; the one whose cuts cost the fewest "
                                               "training frames is kept"))
    pr.add_argument("--quiet", action="store_true")
    pr.set_defaults(func=_prepare)

    o = sub.add_parser("overlap", help="the motion clips share: pairs of clips with a shared stretch of near-identical "
                       "poses, their shared frames, longest runs and offsets")
    o.add_argument("data", nargs="+", help="motion files or folders (any format convert reads)")
    o.add_argument("--skeleton")
    _overlap_args(o)
    o.add_argument("--top", type=TOP.arg, default=40, help=TOP.help("rows to print (0 = all)"))
    o.add_argument("--json", metavar="OUT", help="also write every pair and stretch as JSON")
    o.set_defaults(func=_overlap)


def _overlap_args(p) -> None:
    p.add_argument("--overlap-threshold", type=split.THRESHOLD.arg, default=overlap.THRESHOLD_CM, metavar="CM",
                   help=split.THRESHOLD.help("two poses match within this RMS distance over the joints "
                                             "(root-relative, facing frame)"))
    p.add_argument("--min-run", type=split.MIN_RUN.arg, default=overlap.MIN_RUN, metavar="FRAMES",
                   help=split.MIN_RUN.help("a shared stretch is at least this many consecutive matching frames"))
