"""Features (SPEC sections 2-3): velocity factors against an independent computation through the
CLI, the exact features -> positions inverse, and the facing convention."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import CYPRUS_23, CYPRUS_RAW, MELODY, needs_data, run_cli

from keydance.features import compute_features, motion_features, positions_from_features
from keydance.io import load_motion
from keydance.skeleton import PART_NAMES, get_skeleton

# SPEC section 3, written out here by hand (not read from the skeleton file).
CYPRUS_WEIGHTS = {
    "trunk": {"Hips": 1, "Spine": 1, "Spine1": 1, "Spine2": 1, "Spine3": 1, "Spine4": 1, "Neck": 1, "Head": 2},
    "left_arm": {"LeftShoulder": 1, "LeftArm": 2, "LeftForeArm": 3, "LeftHand": 4},
    "right_arm": {"RightShoulder": 1, "RightArm": 2, "RightForeArm": 3, "RightHand": 4},
    "left_leg": {"LeftUpLeg": 1, "LeftLeg": 2, "LeftFoot": 3, "LeftToeBase": 4},
    "right_leg": {"RightUpLeg": 1, "RightLeg": 2, "RightFoot": 3, "RightToeBase": 4},
}


@needs_data
def test_cli_velocity_factors_match_independent_computation(tmp_path):
    src = CYPRUS_RAW / "Sophie_Sad.bvh"
    out = tmp_path / "features.npz"
    proc = run_cli("features", src, "-o", out)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as z:
        got = z["velocity_factors"]
        assert str(z["skeleton"]) == "cyprus"

    motion = load_motion(src)
    names = motion.joints
    pos = motion.positions  # (T, 54, 3) cm, all joints of the raw file
    vel = np.empty_like(pos)
    vel[1:] = pos[1:] - pos[:-1]
    vel[0] = vel[1]
    speed = np.sqrt((vel ** 2).sum(axis=-1))  # (T, 54) cm/frame
    expected = np.stack([
        sum(w * speed[:, names.index(j)] for j, w in CYPRUS_WEIGHTS[part].items()) / sum(CYPRUS_WEIGHTS[part].values())
        for part in ("trunk", "left_arm", "right_arm", "left_leg", "right_leg")
    ], axis=-1)
    assert got.shape == (motion.num_frames, 5)
    assert expected.min() >= 0 and expected.max() > 1.0  # a dance, not a still pose
    err = np.abs(got - expected).max()
    assert err < 1e-3, f"velocity factors differ by {err} cm/frame"


def test_skeleton_part_order_and_weights_match_spec():
    skel = get_skeleton("cyprus")
    assert PART_NAMES == ("trunk", "left_arm", "right_arm", "left_leg", "right_leg")
    for part, weights in CYPRUS_WEIGHTS.items():
        assert skel.parts[part] == {j: float(w) for j, w in weights.items()}


@needs_data
@pytest.mark.parametrize("path", [CYPRUS_23 / "Theodora_Pleased.bvh", MELODY / "DANCE_R_2"], ids=["cyprus", "melody"])
def test_features_to_positions_round_trip(path):
    motion = load_motion(path)
    skel = motion.skeleton
    feats = motion_features(motion)
    pos = motion.select(skel.joints)
    back = positions_from_features(feats.root_position, feats.facing_angle, feats.local_positions, skel.root_index)
    assert back.shape == pos.shape
    err = np.abs(back - pos).max()
    assert err < 1e-4, f"{path.name}: features -> positions error {err} cm"


@needs_data
def test_local_positions_face_plus_z():
    motion = load_motion(CYPRUS_23 / "Sophie_Sad.bvh")
    skel = motion.skeleton
    feats = motion_features(motion)
    assert feats.local_positions.shape == (motion.num_frames, skel.num_joints - 1, 3)
    # local_positions leave the root out: joint j > root sits at j - 1
    lh, rh, ls, rs = (i - (i > skel.root_index) for i in skel.facing_indices)
    across = (feats.local_positions[:, lh] - feats.local_positions[:, rh]
              + feats.local_positions[:, ls] - feats.local_positions[:, rs])
    # forward = cross(across, up) = +Z  <=>  across points along +X
    np.testing.assert_allclose(across[:, 2], 0, atol=1e-9)
    assert (across[:, 0] > 0).all()
    # the world root height is kept as-is
    np.testing.assert_allclose(feats.root_position, motion.select(["Hips"])[:, 0])


def test_facing_angle_of_a_turning_pose():
    """A T-pose-like stick figure turned by known yaws gets exactly those facing angles."""
    skel = get_skeleton("cyprus")
    rng = np.random.default_rng(1)
    base = rng.normal(0, 1, (skel.num_joints, 3))
    base[skel.index("LeftUpLeg")] = (10, 90, 0)
    base[skel.index("RightUpLeg")] = (-10, 90, 0)
    base[skel.index("LeftArm")] = (20, 140, 0)
    base[skel.index("RightArm")] = (-20, 140, 0)  # across = +X: faces +Z at yaw 0
    yaws = np.deg2rad(np.array([0.0, 30.0, 90.0, 179.0, -120.0]))
    c, s = np.cos(yaws), np.sin(yaws)
    rot = np.stack([np.stack([c, 0 * c, s], -1), np.stack([0 * c, 0 * c + 1, 0 * c], -1),
                    np.stack([-s, 0 * c, c], -1)], -2)  # (T, 3, 3) about +Y
    positions = np.einsum("tij,kj->tki", rot, base) + np.array([5.0, 0, -3.0])
    feats = compute_features(positions, skel)
    np.testing.assert_allclose(feats.facing_angle, yaws, atol=1e-12)
    np.testing.assert_allclose(feats.local_positions, np.repeat(feats.local_positions[:1], len(yaws), 0), atol=1e-9)


@needs_data
def test_contacts_are_binary_and_both_occur():
    feats = motion_features(load_motion(CYPRUS_23 / "Andria_Afraid_v1.bvh"))
    assert feats.contacts.shape == (feats.num_frames, 4)
    assert set(np.unique(feats.contacts)) == {0.0, 1.0}
