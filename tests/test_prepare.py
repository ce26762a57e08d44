"""`keydance prepare`: per-clip feature files, a seeded split without leaks (tests/test_split.py
tests the split itself), statistics from the frames training uses, and a rerun that reuses the cache."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import MELODY, needs_data, run_cli

from keydance.data.cache import load_clips, read_index

# five melody sequences of two styles, read in place (never copied)
DANCES = ["DANCE_C_4", "DANCE_C_6", "DANCE_C_8", "DANCE_R_2", "DANCE_R_5"]


def _prepare(cache, *extra):
    proc = run_cli("prepare", *[MELODY / d for d in DANCES], "-o", cache, "--quiet", *extra)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[0]


def _mtimes(cache):
    return {p.name: p.stat().st_mtime_ns for p in sorted((cache / "clips").glob("*.npz"))}


@needs_data
def test_prepare_split_stats_and_reuse(tmp_path):
    cache = tmp_path / "cache"
    line = _prepare(cache)
    assert line.startswith("5 clips (3 train, 1 validation, 1 test, 0 reused)"), line
    index = json.loads((cache / "index.json").read_text())
    assert index["seed"] == 0 and index["test_fraction"] == 0.2 and index["val_fraction"] == 0.1
    assert index["skeleton"]["name"] == "melody"
    clips = index["clips"]
    assert sorted(c["source"].split("/")[-1] for c in clips) == sorted(DANCES)
    assert len({c["name"] for c in clips}) == 5
    # the split is by clip, per style: the three cha-cha clips give one each to test and validation
    split = {c["name"]: c["split"] for c in clips}
    assert sorted(split.values()) == ["test", "train", "train", "train", "val"]
    assert split["DANCE_R_2"] == split["DANCE_R_5"] == "train"
    for c in clips:
        assert (cache / c["file"]).is_file()
        assert c["fps"] == 25.0
    # statistics come from the frames training uses only
    train = load_clips(cache, split="train")
    assert len({c.name for c in train}) == 3
    assert len(load_clips(cache, split="test")) == len(load_clips(cache, split="val")) == 1
    assert sum(c.features.num_frames for c in train) == index["split_summary"]["train_frames"]
    # training pieces are the clip's frames outside its excluded ranges, features as sliced from the clip
    full = {c.name: c for c in load_clips(cache, index)}
    excluded = {c["name"]: c.get("excluded", []) for c in clips}
    assert any(excluded.values())  # the cha-cha clips share their closing stretch
    for piece in train:
        i, j = piece.piece or (0, full[piece.name].features.num_frames)
        assert all(j <= a or i >= b for a, b in excluded[piece.name])
        np.testing.assert_array_equal(piece.features.local_positions, full[piece.name].features.local_positions[i:j])
    stats = index["stats"]
    for key in ("velocity_factors", "root_position", "local_positions"):
        cat = np.concatenate([getattr(c.features, key) for c in train]).astype(np.float64)
        np.testing.assert_allclose(stats[key + "_mean"], cat.mean(axis=0), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(stats[key + "_std"], cat.std(axis=0), rtol=1e-4, atol=1e-4)
    assert np.array(stats["local_positions_mean"]).shape == (20, 3)
    assert all(c.features.local_positions.shape[1:] == (20, 3) for c in train)

    # a rerun reuses every clip file untouched and gives the same split
    before = _mtimes(cache)
    line = _prepare(cache)
    assert "5 reused" in line, line
    assert _mtimes(cache) == before
    assert {c["name"]: c["split"] for c in read_index(cache)["clips"]} == split


def test_prepare_errors_are_one_line(tmp_path):
    proc = run_cli("prepare", tmp_path / "nothing-here", "-o", tmp_path / "cache", "--quiet")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "nothing-here" in proc.stderr
    empty = tmp_path / "empty-folder"
    empty.mkdir()
    proc = run_cli("prepare", empty, "-o", tmp_path / "cache", "--quiet")
    assert proc.returncode == 2 and "no motion clips" in proc.stderr


def test_read_index_refuses_a_non_cache(tmp_path):
    from keydance.errors import KeydanceError

    with pytest.raises(KeydanceError, match="index.json"):
        read_index(tmp_path)
