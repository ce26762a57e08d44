"""Hand-computed cases for keydance.metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from keydance.errors import KeydanceError
from keydance.metrics import aggregate, concat, root_relative, transition_metrics
from keydance.kinematics import bone_lengths
from keydance.rotations import rotate_y
from keydance.skeleton import get_skeleton

SKEL = get_skeleton("cyprus")
J = SKEL.num_joints  # 24: Hips + 23


def _pose(seed: int = 0) -> np.ndarray:
    """(J, 3) a random pose facing +Z (left hip and shoulder on +X), root at (0, 90, 0)."""
    rng = np.random.default_rng(seed)
    p = rng.normal(0, 20, (J, 3))
    facing = (("LeftUpLeg", 10, -5), ("RightUpLeg", -10, -5), ("LeftArm", 15, 50), ("RightArm", -15, 50))
    for name, x, y in facing:
        p[SKEL.index(name)] = (x, y, 0)
    p[SKEL.root_index] = 0
    return p + (0, 90, 0)


def _static(n: int = 10, seed: int = 0) -> np.ndarray:
    """(N+1, J, 3): one pose held still."""
    return np.repeat(_pose(seed)[None], n + 1, axis=0)


def _moving(n: int = 10, seed: int = 0) -> np.ndarray:
    """(N+1, J, 3): a pose that walks and turns."""
    pose = _pose(seed) - (0, 90, 0)
    t = np.arange(n + 1)
    turned = rotate_y(np.broadcast_to(pose, (n + 1, J, 3)), 0.1 * t)
    return turned + np.stack([2.0 * t, 90 + np.sin(t), 0.5 * t], -1)[:, None]


def test_equal_prediction_scores_zero_and_full_accuracy():
    gt = np.stack([_moving(seed=s) for s in range(3)])
    m = transition_metrics(gt, gt, SKEL)
    for key in ("lrp", "g_v", "g_r", "mpjpe", "bone_error", "key_error"):
        np.testing.assert_allclose(m[key], 0, atol=1e-9, err_msg=key)
    agg = aggregate(m)
    assert agg["AVF"] == 1.0 and agg["ART"] == 1.0 and agg["LRP"] == pytest.approx(0, abs=1e-9)
    assert agg["count"] == 3


def test_constant_offset_on_non_root_joints():
    gt = _moving()
    pred = gt.copy()
    offset = np.array([3.0, 0.0, 0.0])
    pred[:, 1:] += offset  # every frame, keyframes included: velocities unchanged
    m = transition_metrics(pred, gt, SKEL)
    # Facing depends on joint differences only, so each joint is 3 cm off in the facing frame.
    assert m["lrp"][0] == pytest.approx(3 * math.sqrt(J - 1))
    assert m["mpjpe"][0] == pytest.approx(3 * (J - 1) / J)
    assert m["g_r"][0] == pytest.approx(0, abs=1e-12)
    assert m["g_v"][0] == pytest.approx(0, abs=1e-9)
    assert m["key_error"][0] == pytest.approx(3 * (J - 1) / J)


def test_first_velocity_is_taken_against_keyframe_k1():
    n = 10
    gt = _static(n)
    pred = gt.copy()
    pred[1:, 1:] += (0.0, 3.0, 0.0)  # frames k1+1..k2 jump 3 cm away from keyframe k1
    m = transition_metrics(pred, gt, SKEL)
    # Only frame k1+1 moves: 3 cm/frame on every non-root joint, 0 on the root (Hips).
    # Trunk: weights Hips 1, five spines and neck 1 each, head 2 -> 3 * 8 / 9; the limbs 3 each.
    f = np.array([3 * 8 / 9, 3, 3, 3, 3])
    assert m["g_v"][0] == pytest.approx(f.mean() / n)
    assert aggregate(m)["AVF"] == 1.0  # 0.29 cm/frame < 1.0
    pred2 = gt.copy()
    pred2[1:, 1:] += (0.0, 30.0, 0.0)
    assert aggregate(transition_metrics(pred2, gt, SKEL))["AVF"] == 0.0  # 2.9 cm/frame


def test_root_deviation_and_art_threshold():
    gt = _moving()
    near, far = gt.copy(), gt.copy()
    near[1:] += (3.0, 4.0, 0.0)  # whole pose moved 5 cm
    far[1:] += (6.0, 8.0, 0.0)  # 10 cm
    m = transition_metrics(np.stack([near, far]), np.stack([gt, gt]), SKEL)
    np.testing.assert_allclose(m["g_r"], [5, 10])
    np.testing.assert_allclose(m["mpjpe"], [5, 10])
    np.testing.assert_allclose(m["lrp"], 0, atol=1e-9)  # root-relative: a shift does not count
    assert aggregate(m)["ART"] == 0.5


def test_lrp_uses_each_motions_own_facing_frame():
    gt = _moving()
    root = gt[:, :1]
    pred = rotate_y(gt - root, np.full(len(gt), 0.7)) + root  # turned about the root
    m = transition_metrics(pred, gt, SKEL)
    assert m["lrp"][0] == pytest.approx(0, abs=1e-9)
    assert m["g_r"][0] == pytest.approx(0, abs=1e-9)
    assert m["mpjpe"][0] > 1
    local = root_relative(gt, SKEL)
    assert local.shape == (len(gt), J - 1, 3)
    np.testing.assert_allclose(local[:, SKEL.index("LeftUpLeg") - 1], [[10, -5, 0]] * len(gt), atol=1e-9)


def test_foot_skating_on_ground_truth_contacts():
    n = 10
    gt = _static(n)
    pred = gt.copy()
    feet = SKEL.contact_indices
    t = np.arange(n + 1)[:, None]
    pred[:, feet, 0] += 1.2 * t  # slides 1.2 cm/frame along X ...
    pred[:, feet, 2] += 1.6 * t  # ... and 1.6 along Z: 2 cm/frame horizontally
    pred[:, feet, 1] += 5.0 * t  # vertical motion is not skating
    contacts = np.ones((n + 1, 4))
    m = transition_metrics(pred, gt, SKEL, gt_contacts=contacts)
    assert m["foot_skate"][0] == pytest.approx(2.0)
    assert m["foot_skate_gt"][0] == pytest.approx(0.0)
    half = contacts.copy()
    half[:, 2:] = 0  # right foot in the air: only the left foot counts
    pred2 = gt.copy()
    pred2[:, feet[2:], 0] += 4.0 * t  # the right foot moves, the planted left foot does not
    assert transition_metrics(pred2, gt, SKEL, gt_contacts=half)["foot_skate"][0] == pytest.approx(0.0)
    # Default labels come from the ground truth: a still foot at its lowest point is in contact.
    assert transition_metrics(pred, gt, SKEL)["foot_skate"][0] == pytest.approx(2.0)
    # No contact at all: NaN, skipped by the aggregate.
    none = transition_metrics(np.stack([pred, pred]), np.stack([gt, gt]), SKEL,
                              gt_contacts=np.stack([contacts, 0 * contacts]))
    assert math.isnan(none["foot_skate"][1])
    assert aggregate(none)["foot_skate"] == pytest.approx(2.0)


def test_bone_length_error():
    n = 10
    gt = _static(n)
    pred = gt.copy()
    head, neck = SKEL.index("Head"), SKEL.index("Neck")
    direction = (gt[0, head] - gt[0, neck]) / np.linalg.norm(gt[0, head] - gt[0, neck])
    pred[:, head] += 2.0 * direction  # the neck-head bone 2 cm longer, the others unchanged
    n_bones = len(SKEL.bones)
    assert n_bones == J - 1
    m = transition_metrics(pred, gt, SKEL)
    assert m["bone_error"][0] == pytest.approx(2.0 / n_bones)
    # Against given reference lengths (the clip's medians): every bone 1 cm short of them.
    ref = bone_lengths(gt[0], SKEL) + 1.0
    assert transition_metrics(gt, gt, SKEL, reference_bone_lengths=ref)["bone_error"][0] == pytest.approx(1.0)


def test_keyframe_error_is_at_k2():
    gt = _moving()
    pred = gt.copy()
    pred[-1] += (0.0, 0.0, 2.0)
    m = transition_metrics(pred, gt, SKEL)
    assert m["key_error"][0] == pytest.approx(2.0)
    assert m["g_r"][0] == pytest.approx(2.0 / 10)  # one of the N = 10 averaged frames


def test_batch_equals_single_and_shapes():
    gts = np.stack([_moving(seed=s) for s in range(4)])
    rng = np.random.default_rng(1)
    preds = gts + rng.normal(0, 2, gts.shape)
    batch = transition_metrics(preds, gts, SKEL)
    for b in range(4):
        single = transition_metrics(preds[b], gts[b], SKEL)
        for key, value in single.items():
            assert value.shape == (1,)
            np.testing.assert_allclose(batch[key][b], value[0], err_msg=key)
    joined = concat([batch, transition_metrics(preds[:1], gts[:1], SKEL)])
    assert joined["lrp"].shape == (5,)
    with pytest.raises(KeydanceError):
        transition_metrics(preds[:, :, :5], gts[:, :, :5], SKEL)
    with pytest.raises(KeydanceError):
        transition_metrics(preds[:, :5], gts, SKEL)


def test_aggregate_thresholds_are_strict():
    per = {"lrp": np.array([1.0, 2.0, 3.0]), "g_v": np.array([0.5, 1.0, 1.5]),
           "g_r": np.array([6.9, 7.0, 0.0]),
           **{k: np.zeros(3) for k in ("mpjpe", "foot_skate", "foot_skate_gt", "bone_error", "key_error")}}
    agg = aggregate(per)
    assert agg["LRP"] == pytest.approx(2.0)
    assert agg["AVF"] == pytest.approx(1 / 3)
    assert agg["ART"] == pytest.approx(2 / 3)
    assert agg["g_v"] == pytest.approx(1.0)
    empty = aggregate({k: np.zeros(0) for k in per})
    assert empty["count"] == 0 and math.isnan(empty["LRP"])
