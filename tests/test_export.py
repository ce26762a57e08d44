"""Export of synthesized dances: BVH read back by an independent reader (bvhio), the NPZ/JSON
layouts, inverse kinematics and foot locking on real clips, and the rendered previews."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import CYPRUS_23, needs_data, torch_threads, world_positions_bvhio

from keydance.errors import KeydanceError

pytestmark = needs_data
CLIP = CYPRUS_23 / "Theodora_Pleased.bvh"


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def clip():
    from keydance.io import load_motion

    return load_motion(CLIP)


def test_bvh_round_trip_through_bvhio(tiny_cyprus, clip, tmp_path):
    from keydance.kinematics import bone_lengths
    from keydance.synthesis.pipeline import synthesize

    frames = [100, 130, 170]
    r = synthesize(tiny_cyprus, [(clip, f) for f in frames], [30, 40])
    skel = r.skeleton
    assert r.num_frames == 71 and r.key_frames.tolist() == [0, 30, 70]
    out = r.save(tmp_path / "dance.bvh")
    world = world_positions_bvhio(out, skel.joints)
    assert world.shape == r.positions.shape
    gen_err = np.linalg.norm(world - r.positions, axis=-1)
    key_err = np.linalg.norm(world[r.key_frames] - clip.select(skel.joints)[frames], axis=-1)
    print(f"bvhio round trip: generated max {gen_err.max():.5f} cm, keyframes max {key_err.max():.5f} cm")
    assert gen_err.max() < 1.0
    assert key_err.max() < 0.5
    # The file has the keyframes' bone lengths in every frame ...
    ref = bone_lengths(clip.select(skel.joints)[100], skel)
    assert np.abs(bone_lengths(world, skel) - ref).max() < 1e-3
    # ... and follows the network's output: IK moves joints by no more than the output's own
    # bone-length inconsistency, accumulated along the chains from the root (a barely trained
    # test model's bones are several cm off; a trained one's about 1 cm).
    raw = r.candidates[0].raw_positions
    bone_noise = np.abs(bone_lengths(raw, skel) - ref).mean()
    moved = np.linalg.norm(world - raw, axis=-1).mean()
    print(f"IK moved joints {moved:.2f} cm on average; raw bone-length error {bone_noise:.2f} cm")
    assert moved < 2.0 * bone_noise


def test_npz_and_json_layouts(tiny_cyprus, clip, tmp_path):
    from keydance.io import load_motion
    from keydance.synthesis.pipeline import synthesize

    r = synthesize(tiny_cyprus, [(clip, 10), (clip, 20)], [10])
    npz = r.save(tmp_path / "dance.npz")
    back = load_motion(npz)
    assert back.joints == r.motion.joints and back.fps == pytest.approx(30.0, rel=1e-4)
    np.testing.assert_allclose(back.positions, r.motion.positions, atol=1e-9)
    with np.load(npz) as d:
        assert d["key_frames"].tolist() == [0, 10]
        assert d["trajectory"].shape == (11, 3) and d["generated_factors"].shape == (11, 5)
    js = json.loads(r.save(tmp_path / "dance.json").read_text())
    assert np.array(js["positions"]).shape == (11, 24, 3)
    assert js["key_frames"] == [0, 10] and js["skeleton"] == "cyprus"


def test_output_suffixes_for_a_points_skeleton(tmp_path):
    """A points skeleton writes BVH too (on its rig: tests/test_point_bvh.py); unknown suffixes are refused."""
    from keydance.skeleton import get_skeleton
    from keydance.synthesis.export import check_output

    for name in ("dance.bvh", "dance.npz", "dance.json"):
        assert check_output(tmp_path / name, get_skeleton("melody")).name == name
    with pytest.raises(KeydanceError, match="must end in"):
        check_output(tmp_path / "dance.txt", get_skeleton("melody"))


def test_ik_reproduces_a_clip(clip):
    """Positions of real frames -> rotations -> positions, with the twist slerped between two
    keyframes 60 frames apart: every joint comes back, and the keyframes' rotations too."""
    from keydance.synthesis.ik import RotationRig, slerp_rotations

    skel = clip.skeleton
    pos = clip.select(skel.joints)[100:161]
    rig = RotationRig.from_motion(clip, skel)
    g = rig.global_rotations(clip, [100, 160])
    ref = slerp_rotations(np.repeat(g[:1], 61, 0), np.repeat(g[1:], 61, 0), np.linspace(0, 1, 61))
    m = rig.solve(pos, ref)
    back = m.positions[:, [m.joints.index(n) for n in skel.joints]]
    assert np.abs(back - pos).max() < 1e-6
    q, q0 = m.rotations[0], clip.rotations[100]
    assert np.abs(np.abs((q * q0).sum(-1)) - 1).max() < 1e-9  # same rotations up to sign
    # With no reference clip the first pose is the rest pose, and positions still come back.
    m2 = RotationRig.from_pose(pos[0], skel, 30.0).solve(pos)
    assert np.abs(m2.positions[:, [m2.joints.index(n) for n in skel.joints]] - pos).max() < 1e-6


def test_contact_gaps_of_a_frame_or_two_are_bridged():
    from keydance.synthesis.ik import bridge_gaps

    m = np.array([1, 1, 0, 1, 1, 0, 0, 1, 0, 0, 0, 1, 0], bool)
    np.testing.assert_array_equal(bridge_gaps(m, 2), [1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(bridge_gaps(m, 0), m)
    # A gap at either end is not between two runs, so it stays.
    np.testing.assert_array_equal(bridge_gaps(np.array([0, 1, 1, 0], bool), 2), [0, 1, 1, 0])


def test_foot_lock_on_a_clip(clip):
    from keydance.kinematics import bone_lengths, foot_skating
    from keydance.kinematics import foot_contacts as contact_labels
    from keydance.synthesis.ik import foot_lock

    skel = clip.skeleton
    pos = clip.select(skel.joints)[100:171]
    keys = np.array([0, 30, 70])
    c = contact_labels(pos[None], skel)[0]
    locked = foot_lock(pos, c, skel, keys)
    before, after = foot_skating(pos, c, skel), foot_skating(locked, c, skel)
    print(f"foot skating on the captured clip: {before:.3f} -> {after:.3f} cm/frame")
    assert after < 0.8 * before
    np.testing.assert_array_equal(locked[keys], pos[keys])
    legs = [b for b, (ch, _) in enumerate(skel.bones) if skel.joints[ch] in ("LeftLeg", "LeftFoot", "RightLeg",
                                                                              "RightFoot")]
    assert np.abs(bone_lengths(locked, skel)[:, legs] - bone_lengths(pos, skel)[:, legs]).max() < 1e-6


def _pixel_variance(path) -> float:
    from PIL import Image

    return float(np.asarray(Image.open(path).convert("L"), float).var())


def test_previews(clip, tmp_path):
    from PIL import Image

    from keydance.render import animation, plots

    skel = clip.skeleton
    pos = clip.select(skel.joints)[100:131]
    common = dict(positions=pos, parents=skel.parents, fps=30.0, key_frames=[0, 30], target_trajectory=pos[:, 0])
    gif = animation.write_gif(tmp_path / "a.gif", max_frames=6, size=200, **common)
    with Image.open(gif) as im:
        assert 6 <= im.n_frames <= 8  # every 6th frame and the keyframes
    assert _pixel_variance(gif) > 0
    if animation.mp4_writer_available():
        mp4 = animation.write_mp4(tmp_path / "a.mp4", size=160, **common)
        assert mp4.read_bytes()[4:8] == b"ftyp"
    t = plots.plot_trajectory(tmp_path / "t.png", pos[:, 0], [pos[:, 0] + 3, pos[:, 0] - 3], [0, 30])
    v = plots.plot_velocity_factors(tmp_path / "v.png", np.ones((31, 5)), np.random.default_rng(0).random((31, 5)),
                                     [0, 30], 30.0)
    assert _pixel_variance(t) > 0 and _pixel_variance(v) > 0
