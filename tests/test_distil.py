"""The teacher of the control-augmented windows (keydance.synthesis.teacher, passed in to training;
train.vfac_teacher)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import needs_data, run_cli
from test_train import TINY
from test_training_recipe import cache5, trained_and_resumed_exactly  # noqa: F401  (cache5: a module fixture)

from keydance.checkpoint import load_checkpoint, save_checkpoint
from keydance.data.augment import scale_factor_controls
from keydance.data.cache import load_clips, read_index
from keydance.data.windows import WindowSampler
from keydance.errors import KeydanceError
from keydance.features import compute_features, positions_from_features
from keydance.kinematics import velocity_factors
from keydance.model import build_config
from keydance.skeleton import get_skeleton
from keydance.synthesis.teacher import TARGETS, FollowTeacher
from keydance.training.loop import train

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "melody.pt"


@pytest.fixture(scope="module")
def windows(cache5):  # noqa: F811
    """A batch of 12 real training windows of 40 frames, every one asked for 1.5 times its factors."""
    skel = get_skeleton("melody")
    sampler = WindowSampler(load_clips(cache5, read_index(cache5), split="train"), skel)
    rng = np.random.default_rng(0)
    batch = scale_factor_controls(sampler.sample(rng, 12, 40), rng, 1.0, (1.5, 1.5))
    return skel, batch


def _factors(arrays, skel, root=None):
    """Velocity factors (B, N, 5) of frames 1..N of canonical arrays (their own root unless given)."""
    r = skel.root_index
    pos = positions_from_features(arrays["root"] if root is None else root, arrays["facing"], arrays["local"], r)
    return velocity_factors(np.diff(pos, axis=1), skel)


@needs_data
def test_teacher_targets_meet_the_scaled_request_and_leave_other_windows_alone(windows):
    skel, batch = windows
    teacher = FollowTeacher(str(SHIPPED), skel)
    chosen = np.arange(12) % 3 != 0
    before = {k: v.copy() for k, v in batch.items()}
    out = teacher(batch, chosen)
    assert np.array_equal(out["gt_weight"], np.ones(12, np.float32))  # every window keeps its L_rec
    for k in batch:
        if k not in TARGETS + ("gt_weight",):
            assert np.array_equal(out[k], batch[k]), k  # the root path and the request stay
    for k in TARGETS:
        assert np.array_equal(out[k][~chosen], batch[k][~chosen]), k
        assert np.array_equal(out[k][:, 0], batch[k][:, 0]), k  # keyframe k1 as recorded
        assert not np.allclose(out[k][chosen], batch[k][chosen]), k
        assert np.array_equal(batch[k], before[k])  # the input is not written to
    # The teacher lands on keyframe k2: its pose there is the recorded one.
    assert np.abs(out["local"][chosen, -1] - batch["local"][chosen, -1]).max() < 0.05
    # Its motion moves much nearer the scaled request than the recording does.
    motion = teacher.motion({k: v[chosen] for k, v in batch.items()})
    want = batch["vfac"][chosen, 1:]
    taught = np.abs(velocity_factors(np.diff(motion, axis=1), skel) - want).mean()
    recorded = np.abs(_factors({k: v[chosen] for k, v in batch.items()}, skel) - want).mean()
    assert taught < 0.5 * recorded, (taught, recorded)
    # The targets are that motion's own features: with its root they rebuild it exactly.
    rebuilt = positions_from_features(motion[:, :, skel.root_index], out["facing"][chosen].astype(np.float64),
                                      out["local"][chosen].astype(np.float64), skel.root_index)
    assert np.abs(rebuilt[:, 1:] - motion[:, 1:]).max() < 1e-3
    f = compute_features(motion[0], skel)
    assert np.allclose(out["contacts"][np.flatnonzero(chosen)[0], 1:], f.contacts[1:])
    assert np.allclose(out["vel"][np.flatnonzero(chosen)[0], 1:], f.velocities[1:], atol=1e-4)


@needs_data
def test_no_window_chosen_changes_nothing_but_the_weights(windows):
    skel, batch = windows
    arrival = np.where(batch["gt_weight"] == 0, 25.0, 0.0).astype(np.float32)
    out = FollowTeacher(str(SHIPPED), skel)(dict(batch, arrival_weight=arrival), np.zeros(12, bool))
    assert all(np.array_equal(out[k], batch[k]) for k in TARGETS)
    assert np.array_equal(out["gt_weight"], np.ones(12, np.float32))
    assert np.array_equal(out["arrival_weight"], arrival)  # keyframe k2 still weighs more where asked


def test_a_teacher_of_another_skeleton_is_refused_naming_it():
    cyprus = SHIPPED.with_name("cyprus.pt")
    with pytest.raises(KeydanceError, match="vfac_teacher is a 'cyprus' model") as err:
        FollowTeacher(str(cyprus), get_skeleton("melody"))
    assert str(cyprus) in str(err.value)


@needs_data
def test_train_takes_the_teacher_exactly_when_the_config_asks_for_one(cache5, tmp_path):  # noqa: F811
    asks = build_config("cpu", str(_config(tmp_path, "t.json", str(SHIPPED))))
    with pytest.raises(KeydanceError, match="no teacher was passed"):
        train(asks, [str(cache5)], str(tmp_path / "a"), max_steps=1, progress=False)
    plain = build_config("cpu", str(_config(tmp_path, "p.json")))
    with pytest.raises(KeydanceError, match="train.vfac_teacher is not set"):
        train(plain, [str(cache5)], str(tmp_path / "b"), max_steps=1, progress=False,
              teacher=FollowTeacher(str(SHIPPED)))


def _config(tmp_path, name, teacher=""):
    train = dict(TINY["train"], vfac_aug=0.5, vfac_aug_scale=[0.6, 1.5])
    if teacher:
        train["vfac_teacher"] = teacher
    p = tmp_path / name
    p.write_text(json.dumps(dict(TINY, train=train)))
    return p


@pytest.mark.slow
@needs_data
def test_training_with_a_teacher_runs_resumes_exactly_and_differs(cache5, tmp_path):  # noqa: F811
    a = trained_and_resumed_exactly(_config(tmp_path, "taught.json", str(SHIPPED)), cache5, tmp_path)
    assert a["config"]["train"]["vfac_teacher"] == str(SHIPPED)
    plain = _config(tmp_path, "plain.json")
    r = run_cli("train", "--preset", "cpu", "--config", plain, "--quiet", "--threads", "1", "--data", cache5,
                "--out", tmp_path / "c", "--max-steps", "4")
    assert r.returncode == 0, r.stderr
    c = load_checkpoint(tmp_path / "c" / "checkpoint-last.pt")
    assert any(not torch.equal(a["model"][k], c["model"][k]) for k in a["model"])  # the teacher did something


@needs_data
def test_a_missing_teacher_is_a_one_line_error(cache5, tmp_path):  # noqa: F811
    missing = tmp_path / "no-such-teacher.pt"
    r = run_cli("train", "--preset", "cpu", "--config", _config(tmp_path, "c.json", str(missing)), "--quiet",
                "--data", cache5, "--out", tmp_path / "run", "--max-steps", "1")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and str(missing) in r.stderr, r.stderr


@pytest.mark.slow
@needs_data
def test_a_resume_with_another_teacher_behind_the_path_is_refused(cache5, tmp_path):  # noqa: F811
    """The run keeps its teacher's SHA-256: if the file at train.vfac_teacher changes between the
    stop and the resume, the resume (which would not be exact) stops in one line naming it, and
    goes on once the original is back."""
    teacher = tmp_path / "teacher.pt"
    teacher.write_bytes(SHIPPED.read_bytes())
    base = ("train", "--preset", "cpu", "--config", _config(tmp_path, "t.json", str(teacher)), "--quiet",
            "--threads", "1", "--data", cache5, "--out", tmp_path / "run")
    assert run_cli(*base, "--max-steps", "1").returncode == 0
    ck = load_checkpoint(teacher)
    name = next(k for k, v in ck["model"].items() if v.dtype.is_floating_point)
    ck["model"][name] = ck["model"][name] + 1e-3
    save_checkpoint(ck, teacher)
    r = run_cli(*base, "--max-steps", "2", "--resume")
    assert r.returncode == 2 and str(teacher) in r.stderr and "SHA-256" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    teacher.write_bytes(SHIPPED.read_bytes())
    r = run_cli(*base, "--max-steps", "2", "--resume")
    assert r.returncode == 0, r.stderr
    assert load_checkpoint(tmp_path / "run" / "checkpoint-last.pt")["step"] == 2
