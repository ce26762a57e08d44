"""Shared motion between clips: near-identical poses, the stretches they form, and the split
that keeps them out of training.

Two frames share a pose when their root-relative, facing-normalised joint positions lie within
``threshold`` cm RMS over the skeleton's joints (the root, at zero, counted); every pair of clips
is compared frame by frame (``find_overlap``). A *shared stretch* between clips A
and B is a run of at least ``min_run`` consecutive frames of A that each have a match in B: shared
motion, where a single matching frame is a pose two dances pass through (at 1 cm over the melody
points, more than half of the frames of clips with no shared stretch have such a twin).

A split without leaks (SPEC 6): clips are assigned to validation and test (seeded, fractions in
frames, per style), then the motion every training clip shares with a validation or test clip is
left out of training, with a margin on each side: its frames in shared stretches with the
held-out clip, and its frames within the threshold of the held-out clip's shared stretches. Stretches repeated among training clips
are kept once. Pieces that a cut leaves shorter than ``min_piece`` frames are dropped (a short clip
with nothing cut stays whole). The excluded ranges are stored as
``{clip: [[first, last + 1], ...]}``.
"""

from __future__ import annotations

import hashlib
import random
import re
from dataclasses import dataclass, field

import numpy as np

#: defaults of the settings (``keydance prepare`` / ``keydance overlap`` flags)
THRESHOLD_CM = 1.0
MIN_RUN = 25
MARGIN = 5
#: the longest training window of the shipped recipes (N = 150 in-betweens and the two keyframes)
MIN_PIECE = 152
CANDIDATES = 64
#: melody's clip names carry the style: DANCE_<style>_<n>; clips that do not match form one group
STYLE_PATTERN = r"^DANCE_([A-Za-z]+)_"
#: float32 distances are exact to about 1e-3 cm here; cuts use this much slack so that a frame
#: kept for training is beyond the threshold in exact arithmetic too
_SLACK = 2e-3


def pose_vectors(local_positions: np.ndarray) -> np.ndarray:
    """(T, J-1, 3) cm root-relative facing-frame positions -> (T, 3(J-1)) float32, scaled so that
    the Euclidean distance of two rows is the RMS over J joints (the root at zero counted)."""
    t, j, _ = local_positions.shape
    return (local_positions.reshape(t, -1) / np.sqrt(j + 1)).astype(np.float32)


@dataclass
class Overlap:
    """What every clip shares with every other, at one threshold and minimum run.

    ``dist[offsets[a] + i, b]``: the RMS distance (cm) from frame i of clip a to the nearest frame
    of clip b, ``index`` that frame (inf and 0 for a == b). ``cut[offsets[a] + i, b]``: frame i
    of clip a belongs to motion it shares with clip b, so training leaves it out when b is held
    out: it lies in a run of at least ``min_run`` frames of a that match b, or within the
    threshold of a frame in such a run of b."""

    names: list[str]
    frames: np.ndarray  # (C,) frames per clip
    dist: np.ndarray  # (F, C) float32 cm
    index: np.ndarray  # (F, C) int32 frame of clip b
    cut: np.ndarray  # (F, C) bool
    threshold: float
    min_run: int

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.frames)])

    def rows(self, a: int) -> slice:
        o = self.offsets
        return slice(int(o[a]), int(o[a + 1]))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return dict(names=np.array(self.names), frames=self.frames, dist=self.dist, index=self.index, cut=self.cut,
                    threshold=np.float64(self.threshold), min_run=np.int64(self.min_run))

    @classmethod
    def from_arrays(cls, z) -> "Overlap":
        return cls([str(n) for n in z["names"]], np.asarray(z["frames"]), np.asarray(z["dist"]),
                   np.asarray(z["index"]), np.asarray(z["cut"]), float(z["threshold"]), int(z["min_run"]))


def _pair_distances(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(Ta, Tb) float32 RMS distances (cm) of two clips' pose rows, by one matrix product; the
    error of float32 here is about 1e-3 cm (both sets are centred on their joint mean first)."""
    m = p.mean(0)
    p, q = p - m, q - m
    d2 = (p * p).sum(1)[:, None] + (q * q).sum(1)[None] - 2.0 * (p @ q.T)
    return np.sqrt(np.maximum(d2, 0.0))


def find_overlap(names: list[str], poses: list[np.ndarray], threshold: float = THRESHOLD_CM,
                 min_run: int = MIN_RUN) -> Overlap:
    """Every pair of clips compared frame by frame, exactly (brute force over pairs: about 20 s
    for the 67,000 melody frames on two cores; a k-d tree is no help in 60 dimensions)."""
    frames = np.array([len(p) for p in poses])
    offsets = np.concatenate([[0], np.cumsum(frames)])
    n, c = int(offsets[-1]), len(poses)
    dist = np.full((n, c), np.inf, np.float32)
    index = np.zeros((n, c), np.int32)
    cut = np.zeros((n, c), bool)
    for a in range(c):
        ra = slice(offsets[a], offsets[a + 1])
        for b in range(a + 1, c):
            rb = slice(offsets[b], offsets[b + 1])
            d = _pair_distances(poses[a].astype(np.float32), poses[b].astype(np.float32))
            ia, ib = d.argmin(1), d.argmin(0)
            dist[ra, b], index[ra, b] = d[np.arange(len(ia)), ia], ia
            dist[rb, a], index[rb, a] = d[ib, np.arange(len(ib))], ib
            m = d <= threshold + _SLACK
            run_a, run_b = _long_runs(m.any(1), min_run), _long_runs(m.any(0), min_run)
            cut[ra, b] = run_a | m[:, run_b].any(1)
            cut[rb, a] = run_b | m[run_a].any(0)
    return Overlap(list(names), frames, dist, index, cut, float(threshold), int(min_run))


def _long_runs(mask: np.ndarray, min_run: int) -> np.ndarray:
    out = np.zeros(len(mask), bool)
    for i, j in runs(mask):
        if j - i >= min_run:
            out[i:j] = True
    return out


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[(first, last + 1)] of the runs of True in a 1-D mask."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


@dataclass
class SharedPair:
    """What clip ``a`` shares with clip ``b``: its frames in runs of at least min_run frames
    that have a match in b, the longest run, and the runs with b's frame offset (b's frame minus
    a's, the median over the run)."""

    a: str
    b: str
    shared: int
    longest: int
    stretches: list[tuple[int, int, int]] = field(default_factory=list)  # (first, last + 1, offset)


def shared_pairs(ov: Overlap) -> list[SharedPair]:
    """Every ordered pair of clips with a shared stretch, most shared frames first."""
    out = []
    for a, name in enumerate(ov.names):
        rows = ov.rows(a)
        hit = ov.dist[rows] <= ov.threshold  # (T_a, C)
        for b in np.flatnonzero(hit.sum(0) >= ov.min_run):
            rr = [(i, j) for i, j in runs(hit[:, b]) if j - i >= ov.min_run]
            if not rr:
                continue
            idx = ov.index[rows, b]
            st = [(i, j, int(np.median(idx[i:j] - np.arange(i, j)))) for i, j in rr]
            out.append(SharedPair(name, ov.names[b], sum(j - i for i, j in rr), max(j - i for i, j in rr), st))
    return sorted(out, key=lambda p: (-p.shared, p.a, p.b))


def linked_groups(ov: Overlap, pairs: list[SharedPair] | None = None) -> list[list[str]]:
    """The clips linked by shared stretches (connected components), largest first; ``pairs``:
    ``shared_pairs(ov)`` where the caller has it already."""
    parent = list(range(len(ov.names)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for p in shared_pairs(ov) if pairs is None else pairs:
        parent[root(ov.names.index(p.a))] = root(ov.names.index(p.b))
    groups: dict[int, list[str]] = {}
    for i, n in enumerate(ov.names):
        groups.setdefault(root(i), []).append(n)
    return sorted(groups.values(), key=lambda g: (-len(g), g))


def groups_of(names: list[str], pattern: str | None) -> list[str]:
    """Each clip's group: the first group of ``pattern`` in its name, or "" (no pattern, no match)."""
    if not pattern:
        return [""] * len(names)
    rx = re.compile(pattern)
    out = []
    for n in names:
        m = rx.search(n)
        out.append("" if m is None else (m.group(1) if m.groups() else m.group(0)))
    return out


def _distinct(ov: Overlap, clip: int, before: list[int]) -> int:
    """Frames of ``clip`` that share no motion with the clips ``before`` (``Overlap.cut``)."""
    if not before:
        return int(ov.frames[clip])
    return int((~ov.cut[ov.rows(clip)][:, before].any(1)).sum())


def assign_clips(ov: Overlap, styles: list[str], test_fraction: float, val_fraction: float,
                 rng: random.Random) -> dict[str, str]:
    """Clips to 'test', 'val' and 'train', per style, from one seeded shuffle: the test clips
    are the first whose distinct frames come nearest the test share of the style's distinct
    frames, the validation clips the next. Distinct frames count a repeated stretch once: in the
    melody waltzes 40,758 frames hold 12,486 distinct ones, so a share of raw frames would hold
    out most of the waltz motion. A style of at least three clips gives each non-zero share at
    least one clip; every style keeps at least one training clip. Where no style is large enough
for a share (a few clips), one clip of the whole goes to it while two or more stay in training."""
    out = {}
    for style in sorted(set(styles)):
        group = sorted(i for i, s in enumerate(styles) if s == style)
        rng.shuffle(group)
        total = sum(_distinct(ov, c, group[:k]) for k, c in enumerate(group))
        rest, held = list(group), []
        for split, fraction in (("test", test_fraction), ("val", val_fraction)):
            got, k = 0, 0
            while k < len(rest) - 1 and fraction > 0:
                d = _distinct(ov, rest[k], held)
                first = k == 0 and len(group) >= 3
                if not first and abs(got + d - fraction * total) >= abs(got - fraction * total):
                    break
                got += d
                held.append(rest[k])
                out[ov.names[rest[k]]] = split
                k += 1
            rest = rest[k:]
        for c in rest:
            out[ov.names[c]] = "train"
    for split, fraction in (("test", test_fraction), ("val", val_fraction)):
        train = [n for n in sorted(out) if out[n] == "train"]
        if fraction > 0 and split not in out.values() and len(train) >= 2:
            rng.shuffle(train)  # small data: one clip, from a style that keeps another if there is one
            left = {s: sum(out[n] == "train" and st == s for n, st in zip(ov.names, styles)) for s in set(styles)}
            style = dict(zip(ov.names, styles))
            out[max(train, key=lambda n: left[style[n]] >= 2)] = split
    return out


def _ranges(mask: np.ndarray) -> list[list[int]]:
    return [[i, j] for i, j in runs(mask)]


def _drop_short(keep: np.ndarray, min_piece: int) -> np.ndarray:
    """Pieces a cut left shorter than ``min_piece`` dropped; a whole clip (nothing cut) is kept."""
    if keep.all():
        return keep
    keep = keep.copy()
    for i, j in runs(keep):
        if j - i < min_piece:
            keep[i:j] = False
    return keep


def _dilate(mask: np.ndarray, margin: int) -> np.ndarray:
    if margin <= 0 or not mask.any():
        return mask
    c = np.concatenate([[0], np.cumsum(mask)])
    n = len(mask)
    i = np.arange(n)
    return (c[np.minimum(i + margin + 1, n)] - c[np.maximum(i - margin, 0)]) > 0


def leak_cut(ov: Overlap, split: dict[str, str], margin: int = MARGIN,
             min_piece: int = MIN_PIECE) -> dict[str, np.ndarray]:
    """{training clip: (T,) bool, the frames training may use}: the motion it shares with a
    validation or test clip (``Overlap.cut``) left out with ``margin`` frames each side, and
    pieces shorter than ``min_piece`` dropped."""
    held = np.array([split[n] != "train" for n in ov.names])
    keep = {}
    for a, name in enumerate(ov.names):
        if split[name] == "train":
            bad = ov.cut[ov.rows(a)][:, held].any(1)
            keep[name] = _drop_short(~_dilate(bad, margin), min_piece)
    return keep


def dedupe(poses: dict[str, np.ndarray], keep: dict[str, np.ndarray], threshold: float = THRESHOLD_CM,
           min_run: int = MIN_RUN, min_piece: int = MIN_PIECE) -> dict[str, np.ndarray]:
    """Stretches repeated among training clips, kept once: in name order, each clip's runs of at
    least ``min_run`` frames that match the frames one earlier clip keeps are left out (then
    pieces shorter than ``min_piece`` dropped)."""
    out: dict[str, np.ndarray] = {}
    for name in sorted(keep):
        k = keep[name].copy()
        for prev, pk in out.items():
            if not k.any():
                break
            if not pk.any():
                continue
            m = _pair_distances(poses[name][k].astype(np.float32), poses[prev][pk].astype(np.float32))
            hit = np.zeros(len(k), bool)
            hit[np.flatnonzero(k)] = (m <= threshold + _SLACK).any(1)
            k &= ~_long_runs(hit, min_run)
        out[name] = _drop_short(k, min_piece)
    return out


@dataclass
class Split:
    """A split without leaks: clip -> 'train' / 'val' / 'test', the frame ranges of training
    clips that training leaves out, and what the cuts cost."""

    split: dict[str, str]
    excluded: dict[str, list[list[int]]]
    candidate: int  # which seeded candidate was chosen
    cost: int  # training frames lost to the leak cuts (shared with validation or test, margins, short pieces)
    repeated: int  # training frames left out as repeats of other training frames
    train_frames: int  # training frames used

    def summary(self) -> dict:
        return dict(candidate=self.candidate, cost=self.cost, repeated=self.repeated, train_frames=self.train_frames)


def leak_free_split(ov: Overlap, poses: list[np.ndarray], test_fraction: float, val_fraction: float, seed: int,
                    style_pattern: str | None = STYLE_PATTERN, margin: int = MARGIN, min_piece: int = MIN_PIECE,
                    candidates: int = CANDIDATES) -> Split:
    """Of ``candidates`` seeded assignments of clips, the one whose leak cuts cost the fewest
    training frames (the first on a tie), then its repeats removed. Deterministic for a seed."""
    names = ov.names
    styles = groups_of(names, style_pattern)
    best = None
    for k in range(max(1, candidates)):
        rng = random.Random(int(hashlib.sha1(f"keydance-split:{seed}:{k}".encode()).hexdigest()[:12], 16))
        split = assign_clips(ov, styles, test_fraction, val_fraction, rng)
        keep = leak_cut(ov, split, margin, min_piece)
        cost = sum(int((~m).sum()) for m in keep.values())
        if best is None or cost < best[0]:
            best = (cost, k, split, keep)
    cost, k, split, keep = best
    kept = dedupe(dict(zip(names, poses)), keep, ov.threshold, ov.min_run, min_piece)
    repeated = sum(int(keep[n].sum() - kept[n].sum()) for n in kept)
    excluded = {n: _ranges(~m) for n, m in kept.items() if (~m).any()}
    return Split(split, excluded, k, cost, repeated, sum(int(m.sum()) for m in kept.values()))


def used_mask(frames: int, excluded: list[list[int]] | None) -> np.ndarray:
    """(T,) bool: the frames of a training clip that training uses, given its excluded ranges."""
    keep = np.ones(frames, bool)
    for i, j in excluded or []:
        keep[i:j] = False
    return keep


def pieces(frames: int, excluded: list[list[int]] | None) -> list[tuple[int, int]]:
    """[(first, last + 1)] of the pieces of a training clip that training uses."""
    return runs(used_mask(frames, excluded))
