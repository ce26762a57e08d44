"""`keydance inbetween`, the batch contract outside scorers use, against `evaluate`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import CYPRUS_23, MELODY, REPO, needs_data, run_cli

SHIPPED = REPO / "checkpoints" / "melody.pt"


def _write_requests(path, clip, starts, length):
    path.write_text("".join(json.dumps({"clip": str(clip), "start": int(k), "length": length}) + "\n" for k in starts))


@needs_data
@pytest.mark.parametrize("N", [10, 50])
def test_interpolation_through_inbetween_matches_evaluate(tmp_path, N):
    from keydance.baselines.interpolation import predict
    from keydance.metrics import aggregate, transition_metrics
    from keydance.evaluate.protocol import evaluate_method, window_starts
    from keydance.io import load_motion

    clip = CYPRUS_23 / "Sophie_Sad.bvh"
    motion = load_motion(clip)
    starts = window_starts(motion.num_frames, N)
    req = tmp_path / "req.jsonl"
    _write_requests(req, clip, starts, N)
    r = run_cli("inbetween", "--method", "interpolation", "--requests", req, "--out", tmp_path / "out.npz")
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "out.npz") as z:
        pred = np.stack([z[f"positions_{i}"] for i in range(len(starts))])
        roots = np.stack([z[f"root_{i}"] for i in range(len(starts))])
        assert [str(j) for j in z["joints"]] == list(motion.skeleton.joints)
    gt = motion.select(motion.skeleton.joints)[starts[:, None] + np.arange(N + 1)]
    assert pred.shape == gt.shape == (len(starts), N + 1, 24, 3)
    np.testing.assert_allclose(roots, pred[:, :, motion.skeleton.root_index])
    mine = aggregate(transition_metrics(pred, gt, motion.skeleton))
    theirs = evaluate_method(predict, [motion], [N])["lengths"][N]
    for key in ("LRP", "AVF", "ART"):
        assert mine[key] == pytest.approx(theirs[key], abs=1e-9), key
    assert mine["LRP"] > 1.0  # interpolation is not the ground truth


@needs_data
@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped checkpoint")
def test_model_through_inbetween_keeps_keyframes(tmp_path):
    from keydance.io import load_motion

    clip = MELODY / "DANCE_W_4"
    req = tmp_path / "req.jsonl"
    req.write_text(json.dumps({"clip": str(clip), "start": 40, "length": 30}) + "\n"
                   + json.dumps({"clip": str(clip), "start": 300, "length": 7}) + "\n")
    r = run_cli("inbetween", "--checkpoint", SHIPPED, "--requests", req, "--out", tmp_path / "out.npz")
    assert r.returncode == 0, r.stderr
    pos = load_motion(clip).positions
    with np.load(tmp_path / "out.npz") as z:
        a, b = z["positions_0"], z["positions_1"]
    assert a.shape == (31, 21, 3) and b.shape == (8, 21, 3)
    np.testing.assert_allclose(a[[0, -1]], pos[[40, 70]], atol=1e-6)
    np.testing.assert_allclose(b[[0, -1]], pos[[300, 307]], atol=1e-6)
    assert np.linalg.norm(a[1:-1] - pos[41:70], axis=-1).mean() > 0.1  # generated, not copied


@needs_data
def test_bad_requests_are_one_line_errors(tmp_path):
    clip = CYPRUS_23 / "Sophie_Sad.bvh"
    req = tmp_path / "req.jsonl"
    cases = {
        "not json\n": ":1:",
        json.dumps({"clip": str(clip), "start": 0}) + "\n": ":1:",
        json.dumps({"clip": str(clip), "start": 0, "length": 10}) + "\n"
        + json.dumps({"clip": str(clip), "start": 595, "length": 10}) + "\n": ":2:",
        json.dumps({"clip": str(tmp_path / "missing.bvh"), "start": 0, "length": 10}) + "\n": "missing.bvh",
    }
    for text, where in cases.items():
        req.write_text(text)
        r = run_cli("inbetween", "--method", "interpolation", "--requests", req, "--out", tmp_path / "o.npz")
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        assert where in lines[0], (where, lines[0])
        assert not (tmp_path / "o.npz").exists()


@needs_data
@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped checkpoint")
@pytest.mark.slow
def test_follow_switch_through_inbetween(tmp_path):
    """The default model output follows the clip's velocity factors more closely than
    --no-follow does, and interpolation+follow more closely than interpolation; keys stay exact."""
    from keydance.io import load_motion
    from keydance.kinematics import velocity_factors_of

    clip = MELODY / "DANCE_W_11"
    motion = load_motion(clip)
    starts, N = [0, 50, 100, 150], 40
    req = tmp_path / "req.jsonl"
    _write_requests(req, clip, starts, N)
    gt = motion.positions[np.asarray(starts)[:, None] + np.arange(N + 1)]
    target = velocity_factors_of(gt, motion.skeleton)
    dev = {}
    for name, args in {"model": ["--checkpoint", SHIPPED], "model-raw": ["--checkpoint", SHIPPED, "--no-follow"],
                       "interp": ["--method", "interpolation"],
                       "interp-follow": ["--method", "interpolation+follow"]}.items():
        out = tmp_path / f"{name}.npz"
        r = run_cli("inbetween", *args, "--requests", req, "--out", out)
        assert r.returncode == 0, r.stderr
        with np.load(out) as z:
            pred = np.stack([z[f"positions_{i}"] for i in range(len(starts))])
        np.testing.assert_allclose(pred[:, [0, -1]], gt[:, [0, -1]], atol=1e-6)
        dev[name] = np.abs(velocity_factors_of(pred, motion.skeleton) - target).mean()
    assert dev["model"] < 0.7 * dev["model-raw"], dev
    assert dev["interp-follow"] < 0.7 * dev["interp"], dev


@needs_data
def test_evaluate_follow_both_gives_both_rows(tmp_path):
    from conftest import CYPRUS_23 as C

    r = run_cli("evaluate", "--methods", "interpolation", "interpolation+follow", "--lengths", "10",
                "--data", C / "Sophie_Sad.bvh", "--split", "all", "--out", tmp_path / "ev")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "ev" / "results.json").read_text())["results"]
    assert set(res) == {"Interpolation", "Interpolation + follow"}
    assert res["Interpolation + follow"]["lengths"]["10"]["g_v"] < res["Interpolation"]["lengths"]["10"]["g_v"]


@needs_data
def test_evaluate_split_keeps_the_checkpoints_validation_or_test_clips(tiny_cyprus):
    """--split val scores the clips the checkpoint chose on, --split test the ones it held out;
    the two never share a clip, and neither holds a training clip."""
    from pathlib import Path

    from keydance.checkpoint import load_checkpoint
    from keydance.errors import KeydanceError
    from keydance.evaluate.protocol import evaluate_checkpoints

    split = load_checkpoint(tiny_cyprus)["split"]
    clips = {}
    for which in ("val", "test"):
        run = evaluate_checkpoints([CYPRUS_23], [tiny_cyprus], ["interpolation"], [10], split=which, follow="off",
                                   stride=100)  # a few transitions a clip: the clips are what is checked
        clips[which] = {Path(c).stem for c in run["clips"]}
        assert clips[which] == {n for n, s in split.items() if s == which}, (which, split)
    assert clips["val"] and clips["test"] and not clips["val"] & clips["test"]
    trained = next(n for n, s in split.items() if s == "train")
    with pytest.raises(KeydanceError, match="validation clips"):
        evaluate_checkpoints([CYPRUS_23 / f"{trained}.bvh"], [tiny_cyprus], ["interpolation"], [10], split="val")


@needs_data
def test_evaluate_keeps_a_row_per_checkpoint_of_one_run(tiny_cyprus, tmp_path):
    """A run's checkpoint-best and checkpoint-last share a run folder: each still gets its own row
    (they once shared one label and the second replaced the first); one file twice is an error."""
    import shutil

    from keydance.errors import KeydanceError
    from keydance.evaluate.protocol import evaluate_checkpoints

    run = tmp_path / "run"
    run.mkdir()
    last, best = run / "checkpoint-last.pt", run / "checkpoint-best.pt"
    shutil.copy(tiny_cyprus, last)
    shutil.copy(tiny_cyprus, best)
    res = evaluate_checkpoints([CYPRUS_23], [last, best], [], [10], split="val", follow="off",
                               stride=100)["results"]  # a few transitions: the rows are what is checked
    assert set(res) == {"run/checkpoint-last (network only)", "run/checkpoint-best (network only)"}
    with pytest.raises(KeydanceError, match="given twice"):
        evaluate_checkpoints([CYPRUS_23], [last, last], [], [10], split="val", follow="off")
