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
REST_DEGREES = 10.0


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


def _rest_angle(motion) -> float:
    """The largest local rotation at frame 0 (degrees): the rest pose is that frame's bone
    directions, so only its bones' differences from the median lengths turn the joints there."""
    return float(np.degrees(2 * np.arccos(np.clip(np.abs(motion.rotations[0, :, 3]), 0, 1))).max())


def test_rig_reproduces_a_melody_clip(clip):
    """A whole real clip through the rig and the IK back to positions: within its bone-length noise."""
    from keydance.kinematics import bone_lengths, median_bone_lengths
    from keydance.synthesis.rig import PointsRig

    skel = clip.skeleton
    pos = clip.select(skel.joints)  # (T, 21, 3) cm
    m = PointsRig.from_clip(skel, pos[0], pos, clip.fps).solve(pos)
    assert set(skel.joints) < set(m.joints) and len(m.joints) == 21 + 9  # Spine 5 + 2 x Ankle 2 branches
    assert sorted(m.joints[j] for j in m.end_sites) == sorted(
        ["HeadBack", "RightHand", "LeftHand", "RightHeel", "RightToe", "LeftHeel", "LeftToe"])
    back = m.select(skel.joints)
    err = np.linalg.norm(back - pos, axis=-1)  # (T, 21)
    lost = np.abs(bone_lengths(pos, skel) - median_bone_lengths(pos, skel))
    print(f"{CLIP.name} ({len(pos)} frames) through the rig: mean {err.mean():.3f} cm, per-joint worst mean "
          f"{err.mean(axis=0).max():.3f} cm, max {err.max():.2f} cm; bone-length change lost "
          f"{lost.mean():.3f} cm mean")
    assert err.mean() < 1.0
    assert err[0].max() < 1.0  # the rest pose's own frame: only its bones' length differences
    np.testing.assert_allclose(bone_lengths(back, skel), np.broadcast_to(median_bone_lengths(pos, skel),
                                                                         lost.shape), atol=1e-6)
    print(f"largest joint rotation at frame 0 (the rest pose): {_rest_angle(m):.2f} degrees")
    assert _rest_angle(m) < REST_DEGREES


def test_melody_dance_to_bvh_read_back_by_two_readers(checkpoint, clip, tmp_path):
    from keydance.io import load_motion
    from keydance.kinematics import bone_lengths, median_bone_lengths
    from keydance.synthesis.pipeline import synthesize

    r = synthesize(checkpoint, [(clip, f) for f in FRAMES], [30, 40])
    skel = r.skeleton
    keys = clip.select(skel.joints)[FRAMES]
    np.testing.assert_array_equal(r.positions[r.key_frames], keys)  # positions stay the network's
    out = r.save(tmp_path / "dance.bvh")
    motion = load_motion(out)
    ours = motion.select(skel.joints)
    theirs = world_positions_bvhio(out, skel.joints)
    assert ours.shape == theirs.shape == r.positions.shape
    assert np.abs(ours - theirs).max() < 1e-3  # the two readers agree
    for name, back in (("keydance", ours), ("bvhio", theirs)):
        gen, key = _mean_cm(back, r.positions), _mean_cm(back[r.key_frames], keys)
        print(f"melody dance .bvh read by {name}: generated positions {gen:.3f} cm, keyframes {key:.3f} cm "
              f"(mean per joint); max {np.linalg.norm(back - r.positions, axis=-1).max():.2f} cm")
        assert gen < 1.0 and key < 1.0
    ref = median_bone_lengths(clip.select(skel.joints), skel)
    assert np.abs(bone_lengths(ours, skel) - ref).max() < 1e-3  # the clip's median bones, every frame
    assert _rest_angle(motion) < REST_DEGREES  # the first keyframe is the rest pose


def test_cli_synthesize_writes_a_melody_bvh(checkpoint, clip, tmp_path):
    from keydance.io import load_motion

    out = tmp_path / "dance.bvh"
    p = run_cli("synthesize", "--checkpoint", CHECKPOINT, "--keyframes", f"{CLIP}@100", f"{CLIP}@120",
                "--lengths", 20, "--out", out, "--variants", 2, "--threads", 1)
    assert p.returncode == 0, p.stderr
    for f in (out, tmp_path / "dance-v1.bvh"):
        back = load_motion(f).select(clip.skeleton.joints)
        assert back.shape == (21, 21, 3)
        assert _mean_cm(back[[0, 20]], clip.select(clip.skeleton.joints)[[100, 120]]) < 1.0


def test_demo_writes_a_melody_bvh(checkpoint, tmp_path):
    from keydance.demo import run_demo
    from keydance.io import load_motion

    written = run_demo(CHECKPOINT, tmp_path / "demo", length=20, gif=False)
    names = [p.name for p in written]
    assert "demo.bvh" in names and "demo.npz" in names
    exact = load_motion(tmp_path / "demo" / "demo.npz")  # the generated positions
    back = load_motion(tmp_path / "demo" / "demo.bvh").select(exact.joints)
    err = _mean_cm(back, exact.positions)
    print(f"demo.bvh: {err:.3f} cm per joint from demo.npz")
    assert back.shape == exact.positions.shape and err < 1.0
