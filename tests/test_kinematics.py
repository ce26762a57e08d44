"""keydance.kinematics, the one implementation of each quantity, pinned on a real melody clip to
the formulas the features, the metrics, the cache and the synthesis steps used before they all
called it (written out again here)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import CYPRUS_23, MELODY, needs_data

from keydance import kinematics
from keydance.errors import KeydanceError


@pytest.fixture(scope="module")
def clip():
    """(motion, (T, J, 3) positions in skeleton order, skeleton) of a melody clip."""
    if not MELODY.is_dir():
        pytest.skip(f"data not found at {MELODY}")
    from keydance.io import load_motion

    m = load_motion(MELODY / "DANCE_W_1")
    return m, m.select(m.skeleton.joints), m.skeleton


@pytest.fixture(scope="module")
def windows(clip):
    """(B, N+1, J, 3): transitions of N = 40 frames, k1 every 25 frames (the protocol's)."""
    _, pos, _ = clip
    k1 = np.arange(0, len(pos) - 41, 25)
    return pos[k1[:, None] + np.arange(41)]


def _old_velocities(positions):
    v = np.empty_like(positions)
    v[1:] = positions[1:] - positions[:-1]
    v[0] = v[1]
    return v


def _old_contacts(positions, skel, axis):
    """The features' rule (axis 0, a clip) and the metrics' per-window rule (axis 1, windows)."""
    feet = np.take(positions, skel.contact_indices, axis=-2)
    speed = np.linalg.norm(np.diff(feet, axis=axis), axis=-1)
    speed = np.concatenate([np.take(speed, [0], axis=axis), speed], axis=axis)  # v_0 = v_1
    height = feet[..., 1]
    low = height - height.min(axis=axis, keepdims=True) < skel.contact_height
    return ((speed < skel.contact_speed) & low).astype(np.float64)


@needs_data
def test_velocities_and_factors_match_the_old_formulas(clip, windows):
    _, pos, skel = clip
    w = skel.part_weights()
    vel = kinematics.velocities(pos)
    np.testing.assert_array_equal(vel, _old_velocities(pos))
    np.testing.assert_array_equal(kinematics.velocities(windows)[3], _old_velocities(windows[3]))
    old = np.linalg.norm(vel, axis=-1) @ w.T  # (T, 5), features.velocity_factors
    np.testing.assert_allclose(kinematics.velocity_factors(vel, skel), old, rtol=0, atol=1e-12)
    np.testing.assert_allclose(kinematics.speed_factors(vel, w), old, rtol=0, atol=1e-12)
    old_of = np.linalg.norm(np.diff(windows, axis=1), axis=-1) @ w.T  # (B, N, 5), metrics.velocity_factors_of
    np.testing.assert_allclose(kinematics.velocity_factors_of(windows, skel), old_of, rtol=0, atol=1e-12)
    with pytest.raises(KeydanceError, match="2 frames"):
        kinematics.velocities(pos[:1])


@needs_data
def test_speed_factors_on_torch_tensors_match_numpy_and_are_differentiable(clip):
    torch = pytest.importorskip("torch")
    _, pos, skel = clip
    vel = kinematics.velocities(pos)[100:140]  # (40, J, 3)
    w = skel.part_weights()
    t = torch.tensor(vel, requires_grad=True)
    f = kinematics.speed_factors(t, torch.tensor(w))
    np.testing.assert_allclose(f.detach().numpy(), kinematics.speed_factors(vel, w), rtol=0, atol=1e-12)
    f.sum().backward()
    speed = np.linalg.norm(vel, axis=-1, keepdims=True)
    expected = w.sum(axis=0)[:, None] * vel / speed  # d(sum of factors)/dv
    np.testing.assert_allclose(t.grad.numpy(), expected, rtol=1e-9, atol=1e-12)
    # eps > 0 keeps the gradient finite at zero speed.
    still = torch.zeros(2, skel.num_joints, 3, dtype=torch.float64, requires_grad=True)
    kinematics.speed_factors(still, torch.tensor(w), eps=1e-6).sum().backward()
    assert torch.isfinite(still.grad).all()
    small = torch.tensor(vel[:2, :4], requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: kinematics.speed_factors(v, torch.tensor(w[:, :4]), eps=1e-6), (small,))


@needs_data
def test_bone_lengths_match_the_old_formulas(clip, windows):
    _, pos, skel = clip
    b = skel.bones
    per_frame = np.linalg.norm(pos[:, b[:, 0]] - pos[:, b[:, 1]], axis=-1)  # (T, n_bones)
    np.testing.assert_array_equal(kinematics.bone_lengths(pos, skel), per_frame)
    # data/cache's clip medians and the metrics' per-window default.
    np.testing.assert_array_equal(kinematics.median_bone_lengths(pos, skel), np.median(per_frame, axis=0))
    old_windows = np.median(np.linalg.norm(windows[:, :, b[:, 0]] - windows[:, :, b[:, 1]], axis=-1), axis=1)
    np.testing.assert_array_equal(kinematics.median_bone_lengths(windows, skel), old_windows)
    assert kinematics.median_bone_lengths(windows, skel).shape == (len(windows), len(b))


@needs_data
def test_foot_contacts_match_the_clip_and_the_window_rules(clip, windows):
    _, pos, skel = clip
    contacts = kinematics.foot_contacts(pos, skel)
    assert contacts.shape == (len(pos), 4) and contacts.dtype == np.float64
    np.testing.assert_array_equal(contacts, _old_contacts(pos, skel, axis=0))
    assert 0.05 < contacts.mean() < 0.95  # a dancing clip has both planted and moving feet
    per_window = kinematics.foot_contacts(windows, skel)
    np.testing.assert_array_equal(per_window, _old_contacts(windows, skel, axis=1))
    # The features store the clip rule as float32.
    from keydance.features import compute_features

    feats = compute_features(pos, skel)
    assert feats.contacts.dtype == np.float32
    np.testing.assert_array_equal(feats.contacts, contacts.astype(np.float32))
    np.testing.assert_allclose(feats.velocity_factors, kinematics.velocity_factors_of(pos, skel)[[0, *range(len(pos) - 1)]],
                               rtol=0, atol=1e-12)


@needs_data
def test_foot_skating_matches_the_old_formulas(clip, windows):
    _, pos, skel = clip
    idx = skel.contact_indices
    c = kinematics.foot_contacts(pos, skel)
    # synthesis/ik's clip version: one float.
    hspeed = np.linalg.norm(np.diff(pos[:, idx][..., [0, 2]], axis=0), axis=-1)
    old = float((hspeed * c[1:]).sum() / c[1:].sum())
    assert float(kinematics.foot_skating(pos, c, skel)) == pytest.approx(old, rel=1e-12)
    # metrics' batched version, NaN where the labels have no contact.
    cw = kinematics.foot_contacts(windows, skel)
    cw[0] = 0.0
    hs = np.linalg.norm(np.diff(windows[:, :, idx][..., [0, 2]], axis=1), axis=-1)  # (B, N, 4)
    n = cw[:, 1:].sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        old_b = np.where(n > 0, (hs * cw[:, 1:]).sum(axis=(1, 2)) / n, np.nan)
    got = kinematics.foot_skating(windows, cw, skel)
    assert got.shape == (len(windows),) and np.isnan(got[0])
    np.testing.assert_allclose(got, old_b, rtol=1e-12, atol=0)


@needs_data
def test_shortest_turn_and_interpolated_pose_match_the_old_formulas(clip):
    from keydance.features import compute_features

    _, pos, skel = clip
    feats = compute_features(pos, skel)
    k1 = np.arange(0, len(pos) - 51, 25)
    k2 = k1 + 50
    d = feats.facing_angle[k2] - feats.facing_angle[k1]
    d = np.concatenate([d, d + 2 * np.pi, d - 4 * np.pi])
    turn = kinematics.shortest_turn(d)
    np.testing.assert_allclose(turn, np.angle(np.exp(1j * d)), rtol=0, atol=1e-12)
    assert (turn >= -np.pi).all() and (turn < np.pi).all()
    # The interpolation baseline's position-only branch, as it was written.
    alpha = np.arange(51) / 50
    a = alpha[None, :, None, None]
    old_local = (1 - a) * feats.local_positions[k1][:, None] + a * feats.local_positions[k2][:, None]
    o1, o2 = feats.facing_angle[k1], feats.facing_angle[k2]
    old_facing = o1[:, None] + alpha[None] * np.angle(np.exp(1j * (o2 - o1)))[:, None]
    local, facing = kinematics.interpolate_pose(feats.local_positions[k1][:, None], feats.local_positions[k2][:, None],
                                                o1[:, None], o2[:, None], alpha[None])
    np.testing.assert_allclose(local, old_local, rtol=0, atol=1e-10)
    np.testing.assert_allclose(facing, old_facing, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(local[:, 0], feats.local_positions[k1])


@needs_data
def test_the_callers_use_kinematics_on_a_cyprus_clip():
    """Metrics default contacts and bone lengths are the kinematics ones (a rotation skeleton)."""
    from keydance.metrics import transition_metrics
    from keydance.io import load_motion

    m = load_motion(CYPRUS_23 / "Sophie_Sad.bvh")
    skel = m.skeleton
    pos = m.select(skel.joints)
    gt = pos[np.arange(0, 200, 25)[:, None] + np.arange(31)]
    pred = gt + np.random.default_rng(0).normal(scale=0.5, size=gt.shape)
    got = transition_metrics(pred, gt, skel)
    given = transition_metrics(pred, gt, skel, gt_contacts=kinematics.foot_contacts(gt, skel),
                               reference_bone_lengths=kinematics.median_bone_lengths(gt, skel))
    for key in ("foot_skate", "foot_skate_gt", "bone_error"):
        np.testing.assert_array_equal(got[key], given[key])
