"""BVH out of a points skeleton (melody): the rig of ``keydance.synthesis.rig`` on a real clip, and
dances of the shipped ``checkpoints/melody.pt`` written as .bvh and read back by keydance's own
reader and by bvhio (an independent reader). Run with ``-s`` to see the measured errors
(docs/point-bvh.md quotes them)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MELODY, REPO, needs_data, run_cli, torch_threads, world_positions_bvhio

pytestmark = needs_data
CHECKPOINT = REPO / "checkpoints" / "melody.pt"
CLIP = MELODY / "DANCE_C_2"
FRAMES = [100, 130, 170]  # keyframes of the synthesis tests: segments of 30 and 40 frames
#: A rig of fixed bones cannot follow the markers' bone-length changes: its joints' mean error is
#: about that change (the mean |length - median| of the positions' bones), a little more as it
#: adds up down the chains: 1.08 to 1.25 times it over the 42 melody clips, 1.07 and 1.28 on the
#: dances below (docs/point-bvh.md). The 1 cm the issue asked for holds on clean clips only.
NOISE_RATIO = 1.4


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def checkpoint():
    if not CHECKPOINT.is_file():
        pytest.skip(f"no shipped melody checkpoint at {CHECKPOINT}")
    from keydance.checkpoint import load_checkpoint

    return load_checkpoint(CHECKPOINT)


@pytest.fixture(scope="module")
def clip():
    from keydance.io import load_motion

    return load_motion(CLIP)


def _mean_cm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, axis=-1).mean())


def _bone_noise(positions: np.ndarray, skel, clip: np.ndarray | None = None) -> float:
    """cm: the mean difference of the positions' bones from the rig's, the median lengths over
    ``clip`` (default the positions themselves): what a rig of fixed bones loses."""
    from keydance.kinematics import bone_lengths, median_bone_lengths

    rig = median_bone_lengths(positions if clip is None else clip, skel)
    return float(np.abs(bone_lengths(positions, skel) - rig).mean())


def _assert_rest_pose(motion, skel, pose: np.ndarray) -> None:
    """The rig's rest pose (every rotation the identity, the OFFSETs alone) has the bone directions
    of ``pose`` (J, 3) cm, the first frame."""
    from keydance.motion import forward_kinematics

    identity = np.zeros((1, motion.num_joints, 4))
    identity[..., 3] = 1.0
    rest, _ = forward_kinematics(identity, motion.offsets[None], motion.parents)
    rest = rest[0, [motion.joints.index(n) for n in skel.joints]]
    b = skel.bones
    unit = [(p[b[:, 0]] - p[b[:, 1]]) / np.linalg.norm(p[b[:, 0]] - p[b[:, 1]], axis=-1, keepdims=True)
            for p in (rest, pose)]
    np.testing.assert_allclose(unit[0], unit[1], atol=1e-5)  # the file's 6 decimals


def test_rig_reproduces_a_melody_clip(clip):
    """A whole real clip through the rig and the IK back to positions: within its bone-length noise."""
    from keydance.kinematics import bone_lengths, median_bone_lengths
    from keydance.synthesis.rig import PointsRig

    skel = clip.skeleton
    pos = clip.select(skel.joints)  # (T, 21, 3) cm
    m = PointsRig.from_clip(skel, pos, clip.fps).solve(pos)
    assert set(skel.joints) < set(m.joints) and len(m.joints) == 21 + 9  # Spine 5 + 2 x Ankle 2 branches
    assert sorted(m.joints[j] for j in m.end_sites) == sorted(
        ["HeadBack", "RightHand", "LeftHand", "RightHeel", "RightToe", "LeftHeel", "LeftToe"])
    back = m.select(skel.joints)
    err = np.linalg.norm(back - pos, axis=-1)  # (T, 21)
    noise = _bone_noise(pos, skel)
    print(f"{CLIP.name} ({len(pos)} frames) through the rig: mean {err.mean():.3f} cm (worst joint "
          f"{err.mean(axis=0).max():.3f}, max {err.max():.2f}); bone-length change lost {noise:.3f} cm")
    assert err.mean() < NOISE_RATIO * noise and err.mean() < 1.5  # 1.195 cm measured, noise 1.004 cm
    fixed = np.broadcast_to(median_bone_lengths(pos, skel), (len(pos), len(skel.bones)))
    np.testing.assert_allclose(bone_lengths(back, skel), fixed, atol=1e-6)  # the clip's medians, every frame
    _assert_rest_pose(m, skel, pos[0])


def test_melody_dance_to_bvh_read_back_by_two_readers(checkpoint, clip, tmp_path):
    from keydance.io import load_motion
    from keydance.kinematics import bone_lengths, median_bone_lengths
    from keydance.synthesis.pipeline import synthesize

    r = synthesize(checkpoint, [(clip, f) for f in FRAMES], [30, 40])
    skel = r.skeleton
    keys = clip.select(skel.joints)[FRAMES]
    np.testing.assert_array_equal(r.positions[r.key_frames], keys)  # positions stay the network's
    out = r.save(tmp_path / "dance.bvh", rigid_bones=True)
    motion = load_motion(out)
    ours = motion.select(skel.joints)
    theirs = world_positions_bvhio(out, skel.joints)
    assert ours.shape == theirs.shape == r.positions.shape
    assert np.abs(ours - theirs).max() < 1e-3  # the two readers agree
    noise = _bone_noise(r.positions, skel, clip.select(skel.joints))
    for name, back in (("keydance", ours), ("bvhio", theirs)):
        gen, key = _mean_cm(back, r.positions), _mean_cm(back[r.key_frames], keys)
        print(f"melody dance .bvh read by {name}: generated positions {gen:.3f} cm, keyframes {key:.3f} cm "
              f"(mean per joint; max {np.linalg.norm(back - r.positions, axis=-1).max():.2f}); the dance's "
              f"bones differ from the clip's medians by {noise:.3f} cm")
        # the rig's error follows the generated dance's bone noise, so the bound is a ratio of it
        assert gen < NOISE_RATIO * noise and gen < 2.0
        assert key < 1.5  # 1.310 cm measured: the keyframes' own bones are off their clip's medians
    ref = median_bone_lengths(clip.select(skel.joints), skel)
    assert np.abs(bone_lengths(ours, skel) - ref).max() < 1e-3  # the clip's median bones, every frame
    _assert_rest_pose(motion, skel, keys[0])  # the first keyframe is the rest pose


def test_melody_dance_bvh_is_exact_by_default(checkpoint, clip, tmp_path):
    """Without rigid_bones every joint has position channels: both readers give back the generated
    positions (the file's 6 decimals), the keyframes exactly; the OFFSETs are still the rig's."""
    from keydance.io import load_motion
    from keydance.synthesis.pipeline import synthesize

    r = synthesize(checkpoint, [(clip, f) for f in FRAMES], [30, 40])
    skel = r.skeleton
    out = r.save(tmp_path / "dance.bvh")
    motion = load_motion(out)
    assert motion.has_position_channels.all()
    for name, back in (("keydance", motion.select(skel.joints)), ("bvhio", world_positions_bvhio(out, skel.joints))):
        err = np.linalg.norm(back - r.positions, axis=-1)
        print(f"melody dance .bvh (stretching bones) read by {name}: {err.mean():.6f} cm mean, {err.max():.6f} max")
        assert err.max() < 1e-3
    _assert_rest_pose(motion, skel, clip.select(skel.joints)[FRAMES[0]])


def test_cli_synthesize_writes_a_melody_bvh(checkpoint, clip, tmp_path):
    from keydance.io import load_motion

    out = tmp_path / "dance.bvh"
    p = run_cli("synthesize", "--checkpoint", CHECKPOINT, "--keyframes", f"{CLIP}@100", f"{CLIP}@120",
                "--lengths", 20, "--out", out, "--variants", 2, "--threads", 1)
    assert p.returncode == 0, p.stderr
    keys = clip.select(clip.skeleton.joints)[[100, 120]]
    for f in (out, tmp_path / "dance-v1.bvh"):
        back = load_motion(f).select(clip.skeleton.joints)
        err = _mean_cm(back[[0, 20]], keys)
        print(f"{f.name}: keyframes {err:.5f} cm (mean per joint)")
        assert back.shape == (21, 21, 3) and err < 1e-3


def test_demo_writes_a_melody_bvh(checkpoint, tmp_path):
    from keydance.demo import run_demo
    from keydance.io import load_motion
    from keydance.skeleton import Skeleton

    written = run_demo(CHECKPOINT, tmp_path / "demo", length=20, gif=False)
    assert {"demo.bvh", "demo.npz"} <= {p.name for p in written}
    with np.load(tmp_path / "demo" / "demo.npz") as z:  # the generated positions
        exact, joints, key_frames = z["positions"], z["joints"].tolist(), z["key_frames"]
    back = load_motion(tmp_path / "demo" / "demo.bvh").select(joints)
    skel = Skeleton.from_dict(checkpoint["skeleton"])
    err, noise = _mean_cm(back, exact), _bone_noise(exact, skel, np.asarray(checkpoint["examples"]["positions"]))
    key = _mean_cm(back[key_frames], exact[key_frames])
    print(f"demo.bvh: {err:.3f} cm per joint from demo.npz, keyframes {key:.3f} cm; its bones differ from its "
          f"clip's medians by {noise:.3f} cm")
    assert back.shape == exact.shape and err < 1e-3 and key < 1e-3  # position channels: exact


def test_cli_convert_writes_a_melody_clip_as_bvh(clip, tmp_path):
    """`keydance convert` of a melody clip to .bvh: the clip on its rig, read back by both readers
    exactly (position channels), or with --rigid-bones within the clip's bone-length noise."""
    from keydance.io import load_motion

    skel = clip.skeleton
    pos = clip.select(skel.joints)
    for rigid in (False, True):
        out = tmp_path / f"clip-{rigid}.bvh"
        p = run_cli("convert", CLIP, "-o", out, *(["--rigid-bones"] if rigid else []))
        assert p.returncode == 0, p.stderr
        assert "BVH rig of points skeleton 'melody'" in p.stdout
        back = load_motion(out)
        assert back.has_rotations and back.skeleton is not None and back.skeleton.name == "melody"
        ours = back.select(skel.joints)
        theirs = world_positions_bvhio(out, skel.joints)
        assert np.abs(ours - theirs).max() < 1e-3
        err = _mean_cm(ours, pos)
        print(f"convert {CLIP.name} -> .bvh ({'rigid' if rigid else 'stretching'} bones): {err:.5f} cm per joint")
        if rigid:
            assert err < NOISE_RATIO * _bone_noise(pos, skel) and err < 1.5  # 1.195 cm measured
        else:
            assert err < 1e-3
