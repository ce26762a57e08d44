"""The chain protocol of SPEC 7b: keys every G frames over long windows, in-betweens scored.

A *chain* is one window of ``CHAIN_WINDOW`` = 241 frames of a clip (window starts ``CHAIN_STEP``
= 120 frames apart, ``chain_windows``) with a key every G frames, G in ``CHAIN_GAPS`` = 10, 30,
60: keys s, s+G, ..., s+240 (240 is a multiple of every G, so the window's last frame is a key).
A method fills the whole chain from its keys; only the in-between frames (every frame of the
window that is not a key) are scored, against the recording:

- ``LRP``: per frame the L2 norm of the stacked root-relative facing-frame position error of
  the non-root joints (``keydance.metrics.root_relative``, the same quantity the transitions'
  LRP averages), mean over the chain's in-between frames, then mean over chains;
- ``world``: mean per-joint distance in world cm over the in-between frames and all joints
  (the transitions' ``mpjpe``), mean over chains;
- ``root``: mean root-position distance (cm) over the in-between frames (the transitions' g_r);
- ``count``: chains, ``frames``: in-between frames scored per chain.

Every chain of one G has the same number of in-between frames, so the mean over chains is also
the pooled mean over frames.

A method plugs in as a *fill function* ``fill_fn(motion, keys) -> (keys[-1]-keys[0]+1, J, 3)``:
world cm positions of frames keys[0]..keys[-1] in ``motion.skeleton.joints`` order, every key
exactly the recording's pose. A fill function may also carry ``fill_fn.many(motion, key_lists)``
-> a list of such arrays, the same result for several chains of one clip at once
(``model_fill`` batches the network over them); ``score_chains`` uses it where present.

Fill functions:

- ``interpolation_fill``: per segment, ``kinematics.interpolate_pose`` on the root-relative
  facing-frame pose and the facing angle (the shorter arc), the root on the straight line between
  consecutive keys' roots, frame-uniform.
- ``spline_fill``: a C1 cubic Catmull-Rom spline through the keys on the root-relative
  facing-frame pose, the facing angle (unwrapped along the shorter arc from key to key) and the
  root. The knots are the key frames, the tangent at an inner key the central difference
  (p[i+1] - p[i-1]) / (t[i+1] - t[i-1]) per frame; for keys G frames apart (the protocol) that is
  exactly the uniform Catmull-Rom spline, tangent (p[i+1] - p[i-1]) / 2 per segment. The end
  keys take the one-sided difference, the chord of the end segment (p[1] - p[0]) / (t[1] - t[0]),
  not the duplicated-end-point rule (which would halve it and ease the motion to a stop at the
  window's ends). Two keys give the straight line.
- ``model_fill(net, skeleton, level)``: a network fills each segment [g_i, g_{i+1}] with one
  ``generate`` request at a control level (``keydance.synthesis.levels``, default ``keys``):
  the frame before the first key is the recording's frame g_0 - 1 (motion the animator has;
  none at frame 0, where the network sees zero velocity, as ``requests_from_motion`` does), the
  frame before each later key is the previous segment's generated frame, never the recording.
  At ``recorded`` / ``speeds`` / ``sketch`` the recording's per-frame root path and factors of
  each segment are read as ``levels.resolve`` defines.

numpy only at import: ``model_fill`` imports the inference code (torch) when called.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from keydance.errors import KeydanceError
from keydance.features import compute_features, positions_from_features
from keydance.kinematics import interpolate_pose, shortest_turn
from keydance.metrics import root_relative
from keydance.motion import Motion
from keydance.skeleton import Skeleton
from keydance.synthesis.paths import catmull_rom

#: Key spacings G (frames) of the chain protocol.
CHAIN_GAPS = (10, 30, 60)
#: Frames of one chain window, and the frames between consecutive window starts.
CHAIN_WINDOW = 241
CHAIN_STEP = 120

#: fill_fn(motion, keys) -> (keys[-1] - keys[0] + 1, J, 3) world cm, frames keys[0]..keys[-1].
FillFn = Callable[[Motion, Sequence[int]], np.ndarray]


def chain_windows(num_frames: int, window: int = CHAIN_WINDOW, step: int = CHAIN_STEP) -> np.ndarray:
    """Window starts s = 0, step, 2 step, ... while the window's frames s..s+window-1 lie in the
    clip (s + window <= num_frames)."""
    if window < 2 or step < 1:
        raise KeydanceError(f"a chain window needs at least 2 frames and a step of at least 1, got {window}, {step}")
    return np.arange(0, max(num_frames - window + 1, 0), step, dtype=int)


def chain_keys(start: int, gap: int, window: int = CHAIN_WINDOW) -> list[int]:
    """The keys of the chain at ``start``: start, start+gap, ..., start+window-1."""
    if gap < 1 or (window - 1) % gap:
        raise KeydanceError(f"key spacing {gap} does not divide the chain window's {window - 1} frames")
    return list(range(int(start), int(start) + window, int(gap)))


def _skeleton(motion: Motion) -> Skeleton:
    if motion.skeleton is None:
        raise KeydanceError("the motion has no skeleton; load it with a skeleton name", motion.source)
    return motion.skeleton


def _check_keys(motion: Motion, keys: Sequence[int]) -> np.ndarray:
    k = np.asarray(keys, dtype=int).reshape(-1)
    if len(k) < 2 or (np.diff(k) < 1).any():
        raise KeydanceError(f"a chain needs at least two increasing keys, got {list(map(int, k))}")
    if k[0] < 0 or k[-1] >= motion.num_frames:
        raise KeydanceError(f"chain keys {int(k[0])}..{int(k[-1])} lie outside the clip's {motion.num_frames} frames",
                            motion.source)
    return k


class _ClipCache:
    """The last clip's positions and features (a fill is called once per chain of a clip)."""

    def __init__(self, skeleton: Skeleton | None = None):
        self.skeleton = skeleton
        self.motion = None
        self.data = None

    def __call__(self, motion: Motion):
        if self.motion is not motion:  # holding the motion keeps its id from being reused
            skel = self.skeleton or _skeleton(motion)
            pos = motion.select(skel.joints)
            self.motion, self.data = motion, (skel, pos, compute_features(pos, skel))
        return self.data


def _finish(pos: np.ndarray, gt: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Put the recording's key poses back exactly (not merely to rounding)."""
    rel = keys - keys[0]
    pos[rel] = gt[keys]
    return pos


_interp_cache = _ClipCache()
_spline_cache = _ClipCache()


def interpolation_fill(motion: Motion, keys: Sequence[int]) -> np.ndarray:
    """Per-segment interpolation (see the module docstring): (keys[-1]-keys[0]+1, J, 3)."""
    k = _check_keys(motion, keys)
    skel, gt, f = _interp_cache(motion)
    T = k[-1] - k[0] + 1
    local = np.empty((T, skel.num_joints - 1, 3))
    facing = np.empty(T)
    root = np.empty((T, 3))
    for a, b in zip(k[:-1], k[1:]):
        alpha = np.arange(b - a + 1) / (b - a)
        sl = slice(a - k[0], b - k[0] + 1)
        local[sl], facing[sl] = interpolate_pose(f.local_positions[a], f.local_positions[b],
                                                 f.facing_angle[a], f.facing_angle[b], alpha)
        root[sl] = f.root_position[a] * (1 - alpha[:, None]) + f.root_position[b] * alpha[:, None]
    return _finish(positions_from_features(root, facing, local, skel.root_index), gt, k)


def spline_fill(motion: Motion, keys: Sequence[int]) -> np.ndarray:
    """The C1 Catmull-Rom spline through the keys (see the module docstring)."""
    k = _check_keys(motion, keys)
    skel, gt, f = _spline_cache(motion)
    frames = np.arange(k[0], k[-1] + 1)
    raw = f.facing_angle[k]
    facing_keys = raw[0] + np.concatenate([[0.0], np.cumsum(shortest_turn(np.diff(raw)))])
    local = catmull_rom(k, f.local_positions[k], frames)
    facing = catmull_rom(k, facing_keys, frames)
    root = catmull_rom(k, f.root_position[k], frames)
    return _finish(positions_from_features(root, facing, local, skel.root_index), gt, k)


def model_fill(net, skeleton: Skeleton, level: str = "keys", follow: bool = False,
               batch_size: int = 256) -> FillFn:
    """A fill function for a network at a control level (see the module docstring); a level the
    network cannot serve is refused here (``levels.check_serves``'s KeydanceError). ``follow``:
    the velocity-factor following step of ``generate`` (off: the network's own motion; it does
    nothing at ``keys``, where no factors are given). The result carries ``.many``."""
    from keydance.synthesis.inference import Chain, generate_chains
    from keydance.synthesis.levels import check_level, check_serves

    check_serves(net, check_level(level))
    cache = _ClipCache(skeleton)

    def many(motion: Motion, key_lists: Sequence[Sequence[int]]) -> list[np.ndarray]:
        ks = [_check_keys(motion, keys) for keys in key_lists]
        _, gt, f = cache(motion)
        chains = [Chain(gt[k], [int(x) for x in k], f.root_position[k[0]:k[-1] + 1],
                        f.velocity_factors[k[0]:k[-1] + 1], before=gt[k[0] - 1] if k[0] > 0 else None) for k in ks]
        filled = generate_chains(net, skeleton, chains, level, follow=follow, batch_size=batch_size)
        return [_finish(fr, gt, k) for fr, k in zip(filled, ks)]

    def fill(motion: Motion, keys: Sequence[int]) -> np.ndarray:
        return many(motion, [keys])[0]

    fill.many = many  # type: ignore[attr-defined]
    return fill


def chain_errors(pred: np.ndarray, gt: np.ndarray, keys: Sequence[int], skeleton: Skeleton) -> dict[str, float]:
    """One chain's errors over its in-between frames: pred, gt (F, J, 3) world cm of frames
    keys[0]..keys[-1]. Returns {"lrp", "world", "root", "frames"}."""
    k = np.asarray(keys, int) - int(keys[0])
    mask = np.ones(len(gt), bool)
    mask[k] = False
    p, g = np.asarray(pred, np.float64)[mask], np.asarray(gt, np.float64)[mask]
    r = skeleton.root_index
    d_local = root_relative(p, skeleton) - root_relative(g, skeleton)  # (F', J-1, 3)
    return {"lrp": float(np.linalg.norm(d_local.reshape(len(p), -1), axis=-1).mean()),
            "world": float(np.linalg.norm(p - g, axis=-1).mean()),
            "root": float(np.linalg.norm(p[:, r] - g[:, r], axis=-1).mean()),
            "frames": int(mask.sum())}


def score_chains(fill_fn: FillFn, clips: Sequence[Motion], gaps: Sequence[int] = CHAIN_GAPS, *,
                 window: int = CHAIN_WINDOW, step: int = CHAIN_STEP, keep_chains: bool = False) -> dict:
    """Score a fill function on every chain of every clip at each key spacing.

    Returns ``{"gaps": {G: {"LRP", "world", "root", "count", "frames"}}}`` (means over chains;
    ``count`` chains, ``frames`` in-between frames of each; NaN and 0 where no clip holds a
    window); with ``keep_chains`` also ``"chains": {G: {"clip", "start", "lrp", "world", "root"}}``."""
    out: dict = {"gaps": {}, "protocol": {"window": window, "step": step, "gaps": list(map(int, gaps))}}
    kept = {}
    for gap in map(int, gaps):
        rows = {"clip": [], "start": [], "lrp": [], "world": [], "root": []}
        frames = 0
        for ci, motion in enumerate(clips):
            skel = _skeleton(motion)
            gt = motion.select(skel.joints)
            starts = chain_windows(len(gt), window, step)
            if not len(starts):
                continue
            key_lists = [chain_keys(s, gap, window) for s in starts]
            many = getattr(fill_fn, "many", None)
            preds = many(motion, key_lists) if many else [fill_fn(motion, keys) for keys in key_lists]
            for s, keys, pred in zip(starts, key_lists, preds):
                pred = np.asarray(pred, np.float64)
                want = (window, skel.num_joints, 3)
                if pred.shape != want:
                    raise KeydanceError(f"the fill returned shape {pred.shape} for the chain at {int(s)}; expected {want}",
                                        motion.source)
                e = chain_errors(pred, gt[s:s + window], keys, skel)
                frames = e["frames"]
                for name in ("lrp", "world", "root"):
                    rows[name].append(e[name])
                rows["clip"].append(ci)
                rows["start"].append(int(s))
        n = len(rows["lrp"])
        out["gaps"][gap] = {"LRP": float(np.mean(rows["lrp"])) if n else math.nan,
                            "world": float(np.mean(rows["world"])) if n else math.nan,
                            "root": float(np.mean(rows["root"])) if n else math.nan,
                            "count": n, "frames": frames}
        kept[gap] = {k: np.asarray(v) for k, v in rows.items()}
    if keep_chains:
        out["chains"] = kept
    return out


def format_chains(results: Mapping[str, Mapping]) -> str:
    """A Markdown table of ``score_chains`` results by row name: LRP, world-position error and
    root error (cm) per key spacing G, then the chains scored per G."""
    if not results:
        return ""
    gaps = list(next(iter(results.values()))["gaps"])
    cols = [("LRP", "LRP"), ("world", "world"), ("root", "root")]
    head = ["method"] + [f"{label} G={g}" for _, label in cols for g in gaps]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(["---"] * len(head)) + " |"]
    for name, res in results.items():
        cells = [name] + [f"{res['gaps'][g][key]:.2f}" for key, _ in cols for g in gaps]
        lines.append("| " + " | ".join(cells) + " |")
    first = next(iter(results.values()))["gaps"]
    lines.append("")
    lines.append("Chains scored: " + ", ".join(f"G={g}: {first[g]['count']} ({first[g]['frames']} in-between frames each)"
                                               for g in gaps) + ". Errors in cm, in-between frames only.")
    return "\n".join(lines)
