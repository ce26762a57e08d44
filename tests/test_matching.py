"""The motion-matching baseline (keydance.baselines.matching): a database of exactly the
checkpoint's training frames, keys met exactly, only the keys and the frame before k1 read, and
the given root path followed at the "exact" control levels."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MELODY, REPO

from keydance.baselines.matching import MotionMatching
from keydance.checkpoint import load_checkpoint
from keydance.data.overlap import used_mask
from keydance.evaluate.protocol import split_stems
from keydance.features import motion_features
from keydance.io import load_motion
from keydance.motion import Motion

CHECKPOINT = REPO / "checkpoints" / "melody.pt"
VAL_CLIP = "DANCE_C_2"  # a validation clip of checkpoints/melody.pt


@pytest.fixture(scope="module")
def ck():
    if not MELODY.is_dir() or not CHECKPOINT.is_file():
        pytest.skip("melody data or checkpoints/melody.pt not found")
    return load_checkpoint(CHECKPOINT)


@pytest.fixture(scope="module")
def matcher(ck):
    return MotionMatching.from_checkpoint(ck, [MELODY], k=2)


@pytest.fixture(scope="module")
def val_motion(ck, matcher):
    assert VAL_CLIP in split_stems(ck, "val")
    return load_motion(MELODY / VAL_CLIP, skeleton=matcher.skeleton)


def _truth(motion, skel, k1s, n):
    pos = motion.select(skel.joints)
    return pos[np.asarray(k1s)[:, None] + np.arange(n + 1)]


@pytest.mark.slow
def test_database_holds_only_training_frames(ck, matcher):
    train = split_stems(ck, "train")
    assert set(matcher.names) <= set(ck["split"]) and all(ck["split"][n] == "train" for n in matcher.names)
    assert not set(matcher.names) & (split_stems(ck, "val") | split_stems(ck, "test"))
    feats = {n: motion_features(load_motion(MELODY / n, skeleton=matcher.skeleton), matcher.skeleton)
             for n in matcher.names}
    allowed = {n: used_mask(feats[n].num_frames, ck["excluded"].get(n)) for n in matcher.names}
    for n in (10, 100):
        names, clip, frames = matcher.window_frames(n)
        assert len(frames) > 1000 and frames.shape[1] == n + 2
        assert (np.diff(frames[:, 1:], axis=1) == 1).all()  # k1..k2 contiguous
        assert np.isin(frames[:, 1] - frames[:, 0], (0, 1)).all()  # the velocity frame: k1 - 1 or k1
        for c, name in enumerate(names):
            assert name in train
            f = frames[clip == c]
            assert f.min() >= 0 and f.max() < feats[name].num_frames
            assert allowed[name][f].all(), f"{name}: a window reads an excluded frame"
    # and the database's frames are those clips' own features at those frames
    for i in np.linspace(0, len(matcher.local) - 1, 50).astype(int):
        f = feats[matcher.names[matcher.clip_of[i]]]
        np.testing.assert_allclose(matcher.local[i], f.local_positions[matcher.frame_of[i]], atol=1e-9)
        np.testing.assert_allclose(matcher.root[i], f.root_position[matcher.frame_of[i]], atol=1e-9)


@pytest.mark.parametrize("level", ["recorded", "keys"])
def test_keys_exact_and_shape(matcher, val_motion, level):
    skel = matcher.skeleton
    for n, k1s in ((10, [0, 37, 500]), (50, [3, 900])):
        pred = matcher.predict_fn(level)(val_motion, [(k, n) for k in k1s])
        gt = _truth(val_motion, skel, k1s, n)
        assert pred.shape == (len(k1s), n + 1, skel.num_joints, 3)
        assert np.isfinite(pred).all()
        np.testing.assert_array_equal(pred[:, 0], gt[:, 0])
        np.testing.assert_array_equal(pred[:, -1], gt[:, -1])


def test_reads_only_the_keys_and_the_frame_before(matcher, val_motion):
    skel = matcher.skeleton
    n, k1s = 30, [0, 200]
    req = [(k, n) for k in k1s]
    pos = val_motion.select(skel.joints)
    rng = np.random.default_rng(0)
    noisy = rng.normal(0.0, 50.0, pos.shape) + pos.mean((0, 1))
    read = sorted({r for k in k1s for r in (max(k - 1, 0), k, k + n)})
    noisy[read] = pos[read]
    other = Motion.from_positions(noisy, skel.joints, skel.parents, val_motion.fps, skeleton=skel)
    for level in ("keys", "sketch"):
        fn = matcher.predict_fn(level)
        np.testing.assert_array_equal(fn(other, req), fn(val_motion, req))
    # at an exact level the root path k1..k2 is read too, and nothing else
    r = skel.root_index
    for k in k1s:
        noisy[k:k + n + 1, r] = pos[k:k + n + 1, r]
    other = Motion.from_positions(noisy, skel.joints, skel.parents, val_motion.fps, skeleton=skel)
    fn = matcher.predict_fn("recorded")
    np.testing.assert_array_equal(fn(other, req), fn(val_motion, req))


def test_exact_level_follows_the_root_path(matcher, val_motion):
    skel = matcher.skeleton
    r = skel.root_index
    n, k1s = 50, [10, 400, 1200]
    gt = _truth(val_motion, skel, k1s, n)
    for level in ("recorded", "speeds"):
        pred = matcher.predict_fn(level)(val_motion, [(k, n) for k in k1s])
        np.testing.assert_allclose(pred[:, :, r], gt[:, :, r], atol=1e-9)
    own = matcher.predict_fn("keys")(val_motion, [(k, n) for k in k1s])
    assert np.abs(own[:, 1:-1, r] - gt[:, 1:-1, r]).max() > 1.0  # the matches' own path differs
    # the pose carried rigidly: root-relative positions equal to the matches' own
    np.testing.assert_allclose(pred - pred[:, :, r:r + 1], own - own[:, :, r:r + 1], atol=1e-9)


def test_a_training_window_matches_itself(ck, matcher):
    """k = 1 on a stretch of training frames returns those frames (canonical frame round trip)."""
    name = matcher.names[0]
    motion = load_motion(MELODY / name, skeleton=matcher.skeleton)
    keep = used_mask(motion.num_frames, ck["excluded"].get(name))
    n = 40
    k1 = next(k for k in range(1, motion.num_frames - n) if keep[k - 1:k + n + 1].all())
    starts, dist = matcher.match(motion, [(k1, n)], k=1)
    assert dist[0, 0] < 1e-3
    pred = matcher.predict_batch(motion, [k1], n, k=1)
    np.testing.assert_allclose(pred, _truth(motion, matcher.skeleton, [k1], n), atol=1e-3)
