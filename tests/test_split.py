"""Splits without leaks (keydance.data.overlap): shared stretches are found, cut out of training as
documented, repeats among training clips kept once, deterministic for a seed; and on the real
melody data no validation or test clip shares motion with what training uses."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import MELODY, needs_data, run_cli

from keydance.data import overlap as ov
from keydance.data.cache import load_clips, read_index


def _dance(rng: np.random.Generator, frames: int, joints: int = 6) -> np.ndarray:
    """(T, J, 3) cm: a smooth random pose trajectory, far from any other such trajectory."""
    steps = rng.normal(0.0, 1.5, (frames, joints, 3))
    return 30.0 * rng.normal(size=(1, joints, 3)) + np.cumsum(steps, axis=0)


def _poses(dances: dict[str, np.ndarray]) -> tuple[list[str], list[np.ndarray]]:
    names = sorted(dances)
    return names, [ov.pose_vectors(dances[n]) for n in names]


@pytest.fixture()
def shared():
    """A (train) holds frames 100..299 of B (test), a little noisy; C (train) shares nothing."""
    rng = np.random.default_rng(3)
    b = _dance(rng, 400)
    a = _dance(rng, 600)
    a[250:450] = b[100:300] + rng.normal(0.0, 0.05, (200, 6, 3))
    return {"A": a, "B": b, "C": _dance(rng, 500)}


def test_a_shared_stretch_is_found_with_its_offset(shared):
    names, poses = _poses(shared)
    o = ov.find_overlap(names, poses)
    pairs = {(p.a, p.b): p for p in ov.shared_pairs(o)}
    assert set(pairs) == {("A", "B"), ("B", "A")}
    ab = pairs[("A", "B")]
    assert ab.longest == ab.shared == 200 and ab.stretches == [(250, 450, -150)]
    assert pairs[("B", "A")].stretches == [(100, 300, 150)]
    assert ov.linked_groups(o) == [["A", "B"], ["C"]]


def test_the_stretch_shared_with_a_test_clip_is_cut_from_training(shared):
    names, poses = _poses(shared)
    o = ov.find_overlap(names, poses)
    keep = ov.leak_cut(o, {"A": "train", "B": "test", "C": "train"}, margin=5, min_piece=50)
    assert keep["C"].all()  # no shared stretch, nothing cut
    expected = np.ones(600, bool)
    expected[245:455] = False  # the stretch and a 5-frame margin each side
    np.testing.assert_array_equal(keep["A"], expected)
    # pieces shorter than min_piece go too: the 145 frames after the cut
    keep = ov.leak_cut(o, {"A": "train", "B": "test", "C": "train"}, margin=5, min_piece=150)
    assert keep["A"][:245].all() and not keep["A"][245:].any()
    # and with B in training nothing is cut for leaks
    keep = ov.leak_cut(o, {"A": "train", "B": "train", "C": "test"}, margin=5, min_piece=50)
    assert keep["A"].all() and keep["B"].all()


def test_a_single_matching_pose_is_not_a_shared_stretch():
    rng = np.random.default_rng(4)
    a, b = _dance(rng, 300), _dance(rng, 300)
    a[150:160] = b[40:50]  # ten frames: a pose two dances pass through, not shared motion
    names, poses = _poses({"A": a, "B": b})
    o = ov.find_overlap(names, poses)
    assert ov.shared_pairs(o) == []
    assert ov.leak_cut(o, {"A": "train", "B": "test"}, 5, 1)["A"].all()


def test_repeated_training_stretches_count_once(shared):
    names, poses = _poses(shared)
    by_name = dict(zip(names, poses))
    keep = {n: np.ones(len(p), bool) for n, p in by_name.items()}
    kept = ov.dedupe(by_name, keep, min_piece=50)
    assert kept["A"].all()  # the first copy stays (name order)
    expected = np.ones(400, bool)
    expected[100:300] = False
    np.testing.assert_array_equal(kept["B"], expected)
    assert kept["C"].all()


def _style_clips(seed: int) -> tuple[list[str], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    dances = {f"DANCE_{s}_{i}": _dance(rng, int(rng.integers(300, 500))) for s in "CW" for i in range(6)}
    dances["DANCE_W_5"][:200] = dances["DANCE_W_0"][100:300]  # one shared stretch
    return _poses(dances)


def test_the_split_is_deterministic_for_a_seed_and_kept_per_style():
    names, poses = _style_clips(5)
    o = ov.find_overlap(names, poses)
    a = ov.leak_free_split(o, poses, 0.2, 0.2, seed=1, min_piece=50, candidates=8)
    b = ov.leak_free_split(ov.find_overlap(names, poses), poses, 0.2, 0.2, seed=1, min_piece=50, candidates=8)
    assert (a.split, a.excluded, a.candidate, a.cost) == (b.split, b.excluded, b.candidate, b.cost)
    for style in "CW":
        got = sorted(a.split[n] for n in names if n.startswith(f"DANCE_{style}_"))
        assert got.count("test") >= 1 and got.count("val") >= 1 and got.count("train") >= 3
    others = [ov.leak_free_split(o, poses, 0.2, 0.2, seed=s, min_piece=50, candidates=8).split for s in range(2, 8)]
    assert any(s != a.split for s in others)
    # the chosen candidate costs the fewest frames of all candidates tried
    assert a.cost <= min(ov.leak_free_split(o, poses, 0.2, 0.2, seed=1, min_piece=50, candidates=1).cost, a.cost)
    assert a.cost == 0 or any(a.split[n] != "train" for n in ("DANCE_W_0", "DANCE_W_5"))


def test_a_short_clip_with_nothing_cut_stays_whole():
    keep = np.ones(80, bool)
    np.testing.assert_array_equal(ov._drop_short(keep, 152), keep)
    keep[:10] = False
    assert not ov._drop_short(keep, 152).any()


def test_used_frames_and_pieces():
    assert ov.pieces(10, [[2, 4], [7, 8]]) == [(0, 2), (4, 7), (8, 10)]
    assert ov.used_mask(5, None).all()


def shared_runs(held: np.ndarray, used: np.ndarray, threshold: float, min_run: int) -> tuple[int, int]:
    """Longest runs of held-out frames near used frames, and of used frames near held-out ones."""
    if len(used) == 0:
        return 0, 0
    d = ov._pair_distances(held, used).astype(np.float64) <= threshold
    longest = [max([j - i for i, j in ov.runs(m)] or [0]) for m in (d.any(1), d.any(0))]
    return longest[0], longest[1]


@needs_data
@pytest.mark.slow
def test_no_validation_or_test_motion_is_used_in_training_on_melody(tmp_path):
    cache = tmp_path / "melody"
    r = run_cli("prepare", MELODY, "-o", cache, "--quiet")
    assert r.returncode == 0, r.stderr
    assert "shared motion:" in r.stdout and "training uses" in r.stdout
    index = read_index(cache)
    entries = {c["name"]: c for c in index["clips"]}
    assert {c["split"] for c in entries.values()} == {"train", "val", "test"}
    clips = {c.name: c for c in load_clips(cache, index)}
    train = {}
    for c in load_clips(cache, index, split="train"):
        train.setdefault(c.name, []).append(ov.pose_vectors(c.features.local_positions))
    assert sum(len(p) for ps in train.values() for p in ps) == index["split_summary"]["train_frames"]
    s = index["split_settings"]
    for name, e in entries.items():
        if e["split"] == "train":
            continue
        held = ov.pose_vectors(clips[name].features.local_positions)
        for other, pieces in train.items():
            runs = shared_runs(held, np.concatenate(pieces), s["threshold"], s["min_run"])
            assert max(runs) < s["min_run"], (name, other, runs)
    # a rerun reuses the overlap and gives the same split and cuts
    again = run_cli("prepare", MELODY, "-o", cache, "--quiet")
    assert again.returncode == 0
    assert json.loads((cache / "index.json").read_text())["clips"] == index["clips"]
