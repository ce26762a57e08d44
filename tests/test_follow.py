"""The velocity-factor following step (keydance.synthesis.follow) on real melody and Cyprus transitions."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import CYPRUS_23, MELODY, needs_data


def _transitions(path, N, count, predict=None):
    from keydance.baselines.interpolation import predict as interpolate
    from keydance.evaluate.protocol import window_starts
    from keydance.io import load_motion
    from keydance.kinematics import velocity_factors_of

    m = load_motion(path)
    sk = m.skeleton
    pos = m.select(sk.joints)
    k1 = window_starts(len(pos), N)[:count]
    gt = pos[k1[:, None] + np.arange(N + 1)]
    pred = (predict or interpolate)(m, [(int(k), N) for k in k1])
    return m, sk, k1, gt, pred, velocity_factors_of(gt, sk)


@needs_data
@pytest.mark.parametrize("path", [MELODY / "DANCE_C_2", CYPRUS_23 / "Sophie_Sad.bvh"], ids=["melody", "cyprus"])
def test_following_meets_the_factors_and_keeps_the_rest(path):
    from keydance.metrics import transition_metrics
    from keydance.kinematics import velocity_factors_of
    from keydance.synthesis.follow import follow_factors

    m, sk, k1, gt, pred, target = _transitions(path, 40, 12)
    out = follow_factors(pred, target, sk)
    before, after = transition_metrics(pred, gt, sk), transition_metrics(out, gt, sk)
    # The factors get close to the controls: most transitions pass the paper's 1 cm/frame.
    assert after["g_v"].mean() < 0.6 * before["g_v"].mean()
    assert (after["g_v"] < 1.0).mean() >= 0.9
    assert np.abs(velocity_factors_of(out, sk) - target).mean() < 0.8
    # Keyframes and the root (on its trajectory) are untouched; bones keep their lengths.
    np.testing.assert_array_equal(out[:, [0, -1]], pred[:, [0, -1]])
    np.testing.assert_array_equal(out[:, :, sk.root_index], pred[:, :, sk.root_index])
    assert after["bone_error"].mean() < before["bone_error"].mean() + 0.3
    # No jitter is added: the mean acceleration stays near the ground truth's.
    acc = lambda x: np.linalg.norm(np.diff(x, 2, axis=1), axis=-1).mean()  # noqa: E731
    assert acc(out) < 1.25 * acc(gt)


@needs_data
def test_slower_and_faster_controls_give_slower_and_faster_motion():
    from keydance.kinematics import velocity_factors_of
    from keydance.synthesis.follow import follow_factors

    m, sk, k1, gt, pred, target = _transitions(MELODY / "DANCE_W_11", 40, 8)
    raw_dev = np.abs(velocity_factors_of(pred, sk) - target).mean()
    speeds = [velocity_factors_of(follow_factors(pred, s * target, sk), sk)[..., 1:].mean() for s in (0.7, 1.0, 1.3)]
    assert speeds[0] < speeds[1] < speeds[2]
    # Limb factors are global speeds and the root keeps its trajectory, so slowing down is
    # bounded by the travel; speeding up follows the control closely.
    assert speeds[2] / speeds[0] > 1.2
    assert abs(speeds[2] - 1.3 * target[..., 1:].mean()) < 0.1 * 1.3 * target[..., 1:].mean()
    assert np.abs(velocity_factors_of(follow_factors(pred, target, sk), sk) - target).mean() < 0.5 * raw_dev


def test_short_transitions_and_zero_iterations_are_returned_as_they_are():
    from keydance.skeleton import get_skeleton
    from keydance.synthesis.follow import follow_factors

    sk = get_skeleton("melody")
    x = np.random.default_rng(0).normal(size=(2, 2, sk.num_joints, 3))
    np.testing.assert_array_equal(follow_factors(x, np.ones((2, 1, 5)), sk), x)
    y = np.random.default_rng(1).normal(size=(2, 6, sk.num_joints, 3))
    np.testing.assert_array_equal(follow_factors(y, np.ones((2, 5, 5)), sk, iterations=0), y)


def test_hand_written_gradient_matches_torch_autograd():
    import torch

    from keydance.kinematics import foot_contacts as contact_labels
    from keydance.skeleton import get_skeleton
    from keydance.synthesis.follow import objective_and_gradient

    sk = get_skeleton("melody")
    rng = np.random.default_rng(3)
    B, N, J = 2, 7, sk.num_joints
    x0 = np.cumsum(rng.normal(size=(B, N + 1, J, 3)), axis=1) * 3.0
    x0[:, 2:5, sk.contact_indices] = x0[:, 2:3, sk.contact_indices]  # some planted feet
    target = rng.uniform(1, 5, size=(B, N, 5))
    delta = rng.normal(size=(B, N - 1, J, 3))
    kw = dict(smooth=0.7, bones=1.3, stay=0.05, feet=0.9)
    loss, grad = objective_and_gradient(x0, target, sk, delta, **kw)

    X0, T = torch.tensor(x0), torch.tensor(target)
    D = torch.tensor(delta, requires_grad=True)
    mov = torch.ones(J, 1, dtype=torch.float64)
    mov[sk.root_index] = 0
    z = torch.zeros_like(X0[:, :1])
    d = torch.cat([z, D * mov, z], 1)
    x = X0 + d
    v = x[:, 1:] - x[:, :-1]
    f = torch.sqrt((v * v).sum(-1) + 1e-6) @ torch.tensor(sk.part_weights().T)
    b = torch.tensor(sk.bones)
    bone = lambda y: (y[:, :, b[:, 0]] - y[:, :, b[:, 1]]).norm(dim=-1)  # noqa: E731
    acc = d[:, 2:] - 2 * d[:, 1:-1] + d[:, :-2]
    planted = torch.tensor(contact_labels(x0, sk)[:, 1:])
    assert planted.sum() > 0
    fv = v[:, :, sk.contact_indices][..., [0, 2]]
    ref = (kw["feet"] * (planted * (fv * fv).sum(-1)).sum() / planted.numel() + ((f - T) ** 2).mean() + kw["bones"] * ((bone(x) - bone(X0)) ** 2).mean()
           + kw["smooth"] * (acc * acc).sum(-1).mean() + kw["stay"] * ((D * mov) ** 2).sum(-1).mean())
    ref.backward()
    expected = (D.grad * mov).numpy()
    assert loss == pytest.approx(float(ref.detach()), rel=1e-4)
    np.testing.assert_allclose(grad, expected, rtol=2e-3, atol=2e-5 * np.abs(expected).max())
