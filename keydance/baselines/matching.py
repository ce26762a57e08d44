"""Motion matching: the data-driven in-betweening baseline of SPEC section 7b.

For a transition of N frames between keyframes k1 and k2 = k1 + N, the method looks through
every window of N + 1 consecutive training frames (the checkpoint's training clips less their
``excluded`` ranges; only contiguous allowed stretches form windows) for the K whose ends best
match the request, bends each one linearly so that it meets both keys exactly, and averages them.

Match features of a window (or a request), in its canonical frame (``keydance.data.windows``:
frame k1's root at x = z = 0, facing +Z; heights absolute):

- **start pose**: the root-relative facing-frame pose at k1, (J-1)*3 cm;
- **end pose**: the same at k2, (J-1)*3 cm;
- **displacement**: the root's travel k1 -> k2 turned into k1's facing frame, 3 cm;
- **turn**: the facing change k2 - k1 as (cos, sin);
- **start velocity**: the pose at k1 minus the pose at k1 - 1, and the root's step k1-1 -> k1 in
  k1's facing frame, (J-1)*3 + 3 cm/frame (zero at the first frame of a clip or training piece,
  where the request's k1 = 0 reads k1 itself).

Each block is centred per dimension over the database windows of that length and divided by one
scale, its root-mean-square spread times the square root of its width, so that every block adds
about 1 to the squared distance of a typical window and cm stay cm inside a block (``weights``
scales the blocks). The K nearest windows by Euclidean distance are the matches.

Bending, in the canonical frame, with a = t / N for t = 0..N:
``local += (key1 - match_0) (1 - a) + (key2 - match_N) a``, the same for the root position and
for the facing angle (the end's offset taken along the shorter arc, so a match that turned
almost a full circle keeps its turn). The K bent matches are averaged (the facing by its circular
mean) and mapped to the world with the request's k1 root and facing. Frames k1 and k2 are the
keys exactly.

A request reads only the poses at k1, k2 and k1 - 1 (k1 itself when k1 = 0), and, at control
levels whose root path is given (``exact``: recorded, speeds), the clip's root path k1..k2: there
each generated pose is carried rigidly so that its root follows that path. At the other levels
(sketch, keys) the bent matches' own root path is kept. Velocity factors are never read.

Evaluating on training clips finds the very windows asked for (an error near zero): score the
validation or test clips, which the database never holds.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from keydance.baselines.interpolation import one_length
from keydance.errors import KeydanceError
from keydance.features import Features, compute_features, motion_features, positions_from_features
from keydance.kinematics import carry_root, shortest_turn
from keydance.motion import Motion
from keydance.rotations import rotate_y
from keydance.skeleton import Skeleton

log = logging.getLogger(__name__)

#: K, the matches averaged per transition; chosen on the validation clips of checkpoints/melody.pt
#: (docs/evaluation.md, "Motion matching").
DEFAULT_K = 8
#: The match-feature blocks, in order (``weights`` keys).
BLOCKS = ("start_pose", "end_pose", "displacement", "turn", "start_velocity")
#: Requests per distance computation (bounds the (chunk, windows) distance matrix).
QUERY_CHUNK = 64


@dataclass
class _Index:
    """The database windows of one length N, ready to match.

    starts: (W,) index into the concatenated database frames of each window's k1.
    prev: (W,) the frame its start velocity is taken against (k1 - 1, or k1 at a piece's start).
    mean, scale: (D,) the per-dimension centre and the per-block scale (repeated over its dims).
    features: (W, D) normalised match features; sq_norms: (W,) their squared norms.
    """

    starts: np.ndarray
    prev: np.ndarray
    mean: np.ndarray
    scale: np.ndarray
    features: np.ndarray
    sq_norms: np.ndarray


def _unit(angle: np.ndarray) -> np.ndarray:
    """(...) rad -> (..., 2) (cos, sin)."""
    return np.stack([np.cos(angle), np.sin(angle)], -1)


def _blocks(local1, local2, root1, root2, facing1, facing2, local_prev, root_prev) -> list[np.ndarray]:
    """The match-feature blocks (``BLOCKS`` order) of B windows or requests.

    local*: (B, J-1, 3) cm; root*: (B, 3) world cm; facing*: (B,) rad (facing2 - facing1 is the
    turn; unwrapped for database windows). Returns a list of (B, d) arrays.
    """
    B = len(local1)
    disp = rotate_y((root2 - root1)[:, None], -facing1)[:, 0]  # (B, 3) in k1's facing frame
    step = rotate_y((root1 - root_prev)[:, None], -facing1)[:, 0]  # (B, 3)
    return [local1.reshape(B, -1), local2.reshape(B, -1), disp, _unit(facing2 - facing1),
            np.concatenate([(local1 - local_prev).reshape(B, -1), step], 1)]


class MotionMatching:
    """Motion-matching in-betweening over a database of training frames.

    pieces: the database, a sequence of ``keydance.data.cache.Clip`` (each contiguous stretch
    of training frames; its ``name`` and ``piece`` (first, last + 1) say where it came from, as
    ``load_clips(cache, split="train")`` gives them) or of bare ``Features`` (named "piece<i>",
    frames from 0). Windows never cross from one piece into another.
    skeleton: the skeleton of the features; requests' motions must carry the same joints.
    k: matches averaged per transition. weights: optional {block name: weight} (``BLOCKS``;
    default 1 each) on the distance.
    """

    def __init__(self, pieces: Sequence, skeleton: Skeleton, k: int = DEFAULT_K,
                 weights: dict[str, float] | None = None):
        if int(k) < 1:
            raise KeydanceError(f"motion matching needs k >= 1, got {k}")
        unknown = set(weights or {}) - set(BLOCKS)
        if unknown:
            raise KeydanceError(f"unknown match-feature block(s) {', '.join(sorted(unknown))}; "
                                f"choose from {', '.join(BLOCKS)}")
        self.skeleton = skeleton
        self.k = int(k)
        self.weights = np.array([float((weights or {}).get(b, 1.0)) for b in BLOCKS])
        names, locals_, roots, facings, clip_of, frame_of, piece_id = [], [], [], [], [], [], []
        for i, p in enumerate(pieces):
            f = p if isinstance(p, Features) else p.features
            name = f"piece{i}" if isinstance(p, Features) else p.name
            first = 0 if isinstance(p, Features) or p.piece is None else int(p.piece[0])
            if name not in names:
                names.append(name)
            T = f.num_frames
            locals_.append(np.asarray(f.local_positions, np.float64))
            roots.append(np.asarray(f.root_position, np.float64))
            facings.append(np.unwrap(np.asarray(f.facing_angle, np.float64)))  # no 2 pi jumps inside a piece
            clip_of.append(np.full(T, names.index(name)))
            frame_of.append(first + np.arange(T))
            piece_id.append(np.full(T, i))
        if not locals_:
            raise KeydanceError("motion matching needs at least one training clip")
        if locals_[0].shape[1] != skeleton.num_joints - 1:
            raise KeydanceError(f"the features have {locals_[0].shape[1] + 1} joints, skeleton "
                                f"{skeleton.name!r} has {skeleton.num_joints}")
        #: the database, all pieces concatenated: (F, J-1, 3) cm, (F, 3) world cm, (F,) rad
        self.local = np.concatenate(locals_)
        self.root = np.concatenate(roots)
        self.facing = np.concatenate(facings)
        #: clip names, and per database frame its clip (index into ``names``), its frame in that clip
        #: and its piece
        self.names = names
        self.clip_of = np.concatenate(clip_of)
        self.frame_of = np.concatenate(frame_of)
        self.piece_of = np.concatenate(piece_id)
        self._indexes: dict[int, _Index] = {}

    # ----- building -----

    @classmethod
    def from_checkpoint(cls, ck: dict | str | os.PathLike, data_paths: Sequence[str | os.PathLike],
                        k: int = DEFAULT_K, weights: dict[str, float] | None = None) -> "MotionMatching":
        """The database of a checkpoint's training frames, read from the clips under ``data_paths``.

        ck: a loaded checkpoint (``keydance.checkpoint.load_checkpoint``) or its path. Only the
        clips its ``split`` calls "train" are read, each cut into the stretches its ``excluded``
        ranges leave; a clip the checkpoint does not name, or names ambiguously, is left out.
        """
        from keydance.data.cache import Clip, _clip_name, find_clips
        from keydance.data.overlap import pieces
        from keydance.io import load_motion

        if not isinstance(ck, dict):
            from keydance.checkpoint import load_checkpoint

            ck = load_checkpoint(ck)
        skel = Skeleton.from_dict(ck["skeleton"])
        split = ck.get("split") or {}
        if not split:
            raise KeydanceError("the checkpoint records no split, so its training clips are unknown")
        excluded = ck.get("excluded") or {}
        out, taken = [], set()
        for path in find_clips(list(data_paths)):
            prepared_name = _clip_name(path, taken)  # the name ``prepare`` gives it
            taken.add(prepared_name)
            name = _checkpoint_name(prepared_name, split)
            if name is None or split[name] != "train":
                continue
            motion = load_motion(path, skeleton=skel)
            feats = motion_features(motion, skel)
            for i, j in pieces(feats.num_frames, excluded.get(name)):
                if j - i < 2:
                    continue
                sub = Features(**{f: v[i:j] for f, v in feats.as_dict().items()})
                out.append(Clip(name, str(path), "train", sub, np.zeros(0), (i, j)))
        if not out:
            where = ", ".join(map(str, data_paths))
            raise KeydanceError(f"none of the checkpoint's training clips is under {where}")
        log.info("motion matching: %d training pieces of %d clips, %d frames", len(out),
                 len({c.name for c in out}), sum(c.features.num_frames for c in out))
        return cls(out, skel, k, weights)

    @classmethod
    def from_cache(cls, cache: str | os.PathLike, k: int = DEFAULT_K,
                   weights: dict[str, float] | None = None) -> "MotionMatching":
        """The database of a prepared cache's training pieces (``load_clips(cache, split="train")``)."""
        from keydance.data.cache import load_clips, read_index

        index = read_index(cache)
        return cls(load_clips(cache, index, split="train"), Skeleton.from_dict(index["skeleton"]), k, weights)

    # ----- the index of one length -----

    def index(self, length: int) -> _Index:
        """The database windows of ``length`` + 1 frames, made on first use and kept."""
        length = int(length)
        if length not in self._indexes:
            F = len(self.facing)
            s = np.arange(max(F - length, 0))
            starts = s[self.piece_of[s] == self.piece_of[s + length]]  # windows inside one piece
            if not len(starts):
                raise KeydanceError(f"no training stretch is longer than {length} frames, so motion matching "
                                    f"has no window for N={length}")
            before = np.maximum(starts - 1, 0)
            prev = np.where((starts > 0) & (self.piece_of[before] == self.piece_of[starts]), before, starts)
            e = starts + length
            blocks = _blocks(self.local[starts], self.local[e], self.root[starts], self.root[e],
                             self.facing[starts], self.facing[e], self.local[prev], self.root[prev])
            mean = np.concatenate([b.mean(0) for b in blocks])
            scale = np.concatenate([np.full(b.shape[1], (np.sqrt(b.var(0).sum()) + 1e-6) / w)
                                    for b, w in zip(blocks, self.weights)])
            feats = (np.concatenate(blocks, 1) - mean) / scale
            self._indexes[length] = _Index(starts, prev, mean, scale, feats, (feats ** 2).sum(1))
        return self._indexes[length]

    def window_frames(self, length: int) -> tuple[list[str], np.ndarray, np.ndarray]:
        """Where every database window of ``length`` comes from: (clip names, clip (W,) index into
        them, frames (W, N+2) the window reads in that clip: its start-velocity frame, then
        k1..k1+N)."""
        ix = self.index(length)
        cols = np.concatenate([ix.prev[:, None], ix.starts[:, None] + np.arange(length + 1)], 1)
        clip = self.clip_of[cols]
        if (clip != clip[:, :1]).any():  # cannot happen: windows stay inside one piece
            raise KeydanceError("a motion-matching window crosses two clips")
        return list(self.names), clip[:, 0], self.frame_of[cols]

    # ----- matching and prediction -----

    def _query(self, motion: Motion, k1: np.ndarray, length: int):
        """The request's key features, read from frames k1 - 1 (k1 at 0), k1 and k2 only.

        Returns (positions (3, B, J, 3) of prev/k1/k2, local (3, B, J-1, 3), root (3, B, 3),
        facing (3, B))."""
        skel = self.skeleton
        if motion.skeleton is not None and list(motion.skeleton.joints) != list(skel.joints):
            raise KeydanceError(f"the motion's skeleton {motion.skeleton.name!r} is not the matching "
                                f"database's {skel.name!r}", motion.source)
        if length < 1:
            raise KeydanceError(f"transition length must be at least 1 frame, got {length}")
        if k1.size and (k1.min() < 0 or k1.max() + length > motion.num_frames - 1):
            raise KeydanceError(f"a transition of N={length} lies outside the clip's "
                                f"{motion.num_frames} frames", motion.source)
        pos = motion.select(skel.joints)
        rows = np.concatenate([np.maximum(k1 - 1, 0), k1, k1 + length])  # the only frames read
        keys = np.asarray(pos[rows], np.float64)  # (3B, J, 3)
        f = compute_features(keys, skel)
        B = len(k1)
        return (keys.reshape(3, B, *keys.shape[1:]), f.local_positions.reshape(3, B, -1, 3),
                f.root_position.reshape(3, B, 3), f.facing_angle.reshape(3, B))

    def match(self, motion: Motion, requests: Sequence[tuple[int, int]], k: int | None = None):
        """The K nearest database windows of each request.

        requests: (k1, N) pairs of one N. Returns (starts (B, K) database-frame indices of the
        matches' k1, nearest first; distances (B, K) in normalised feature units)."""
        k1, length = one_length(requests)
        _, local, root, facing = self._query(motion, k1, length)
        return self._nearest(local, root, facing, length, k)

    def _nearest(self, local, root, facing, length: int, k: int | None):
        ix = self.index(length)
        k = min(int(k or self.k), len(ix.starts))
        q = np.concatenate(_blocks(local[1], local[2], root[1], root[2], facing[1], facing[2],
                                   local[0], root[0]), 1)
        q = (q - ix.mean) / ix.scale  # (B, D)
        starts, dists = [], []
        for c in range(0, len(q), QUERY_CHUNK):
            qc = q[c:c + QUERY_CHUNK]
            d2 = (qc ** 2).sum(1, keepdims=True) + ix.sq_norms[None] - 2.0 * (qc @ ix.features.T)  # (b, W)
            if k < d2.shape[1]:
                near = np.argpartition(d2, k - 1, axis=1)[:, :k]
            else:
                near = np.tile(np.arange(k), (len(qc), 1))
            dn = np.take_along_axis(d2, near, 1)
            order = np.argsort(dn, axis=1, kind="stable")
            starts.append(ix.starts[np.take_along_axis(near, order, 1)])
            dists.append(np.sqrt(np.maximum(np.take_along_axis(dn, order, 1), 0.0)))
        return np.concatenate(starts), np.concatenate(dists)

    def predict_batch(self, motion: Motion, k1: Sequence[int] | np.ndarray, length: int,
                      path: np.ndarray | None = None, k: int | None = None) -> np.ndarray:
        """Matched transitions of one length.

        k1: (B,) start keyframes, k2 = k1 + length <= T - 1. path: optional (B, N+1, 3) world cm
        root path of frames k1..k2 to carry each pose onto (its ends should be the keys' roots).
        Returns (B, N+1, J, 3) global cm, frames k1..k2, joints in ``skeleton.joints`` order; frames
        0 and N are the keys exactly.
        """
        k1 = np.asarray(k1, dtype=int).reshape(-1)
        N = int(length)
        keys, local, root, facing = self._query(motion, k1, N)
        starts, _ = self._nearest(local, root, facing, N, k)  # (B, K)
        B, K = starts.shape
        a = (np.arange(N + 1) / N)[None, :]  # (1, N+1)
        # the request in its canonical frame: k1's root at x = z = 0, facing +Z
        o1 = facing[1]
        r1 = root[1] * np.array([1.0, 0.0, 1.0])  # (B, 3) horizontal origin
        root1c = root[1] - r1
        root2c = rotate_y((root[2] - r1)[:, None], -o1)[:, 0]
        turn = shortest_turn(facing[2] - facing[1])  # (B,)
        sum_local = np.zeros((B, N + 1) + local.shape[2:])
        sum_root = np.zeros((B, N + 1, 3))
        sum_dir = np.zeros((B, N + 1, 2))
        t = np.arange(N + 1)
        for j in range(K):
            g = starts[:, j]  # (B,)
            frames = g[:, None] + t  # (B, N+1)
            lm = self.local[frames]  # (B, N+1, J-1, 3)
            fm = self.facing[frames] - self.facing[g][:, None]  # (B, N+1), 0 at the start
            origin = self.root[g] * np.array([1.0, 0.0, 1.0])
            rm = rotate_y(self.root[frames] - origin[:, None], -self.facing[g])  # (B, N+1, 3)
            aa = a[..., None, None]
            lb = lm + (local[1] - lm[:, 0])[:, None] * (1 - aa) + (local[2] - lm[:, N])[:, None] * aa
            # the match's own turn, bent the shorter way round onto the key's
            end = fm[:, N] + shortest_turn(turn - fm[:, N])
            fb = fm + (end - fm[:, N])[:, None] * a
            rb = (rm + (root1c - rm[:, 0])[:, None] * (1 - a[..., None])
                  + (root2c - rm[:, N])[:, None] * a[..., None])
            sum_local += lb
            sum_root += rb
            sum_dir += _unit(fb)
        mean_facing = np.arctan2(sum_dir[..., 1], sum_dir[..., 0])  # circular mean, (B, N+1)
        root_w = rotate_y(sum_root / K, o1) + r1[:, None]
        pos = positions_from_features(root_w, o1[:, None] + mean_facing, sum_local / K,
                                      self.skeleton.root_index)
        if path is not None:
            r = self.skeleton.root_index
            pos = carry_root(pos, path, r)
        pos[:, 0] = keys[1]
        pos[:, N] = keys[2]
        return pos

    def predict(self, motion: Motion, requests: Sequence[tuple[int, int]]) -> np.ndarray:
        """The evaluation interface (``keydance.evaluate.PredictFn``) at the ``keys`` and
        ``sketch`` levels: the bent matches' own root path. Returns (B, N+1, J, 3)."""
        k1, length = one_length(requests)
        return self.predict_batch(motion, k1, length)

    def predict_fn(self, level: str = "recorded"):
        """The PredictFn of a control level (``keydance.synthesis.levels``): at levels whose root
        path is given (recorded, speeds) each pose rides rigidly on the clip's root path k1..k2; at
        the others (sketch, keys) the matches' own path. Velocity factors are never read."""
        from keydance.synthesis.levels import LEVELS, check_level

        if LEVELS[check_level(level)][0] != "exact":
            return self.predict

        def on_path(motion: Motion, requests: Sequence[tuple[int, int]]) -> np.ndarray:
            k1, length = one_length(requests)
            r = self.skeleton.root_index
            root = motion.select([self.skeleton.joints[r]])[:, 0]  # (T, 3): only the root path is read
            return self.predict_batch(motion, k1, length, path=root[k1[:, None] + np.arange(length + 1)])

        return on_path


def _checkpoint_name(name: str, split: dict[str, str]) -> str | None:
    """The checkpoint's name of a clip named ``name`` the way ``prepare`` names it: itself, or
    the one name that is it plus a short path hash (older checkpoints); None when absent or
    ambiguous."""
    if name in split:
        return name
    stem = re.sub(r"-[0-9a-f]{6}$", "", name)
    hits = [n for n in split if re.sub(r"-[0-9a-f]{6}$", "", n) == stem]
    return hits[0] if len(hits) == 1 else None
