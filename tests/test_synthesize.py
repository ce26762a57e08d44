"""Synthesis through keyframes: controls (trajectories, velocity factors, CSV files, range
warnings), the model's response to them, foot locking, variants, and the command line.

The model-response tests need a trained melody checkpoint: the repository's
``checkpoints/melody.pt``, or the file named by ``KEYDANCE_TEST_CHECKPOINT``; they skip without
one. The rest use a one-step Cyprus checkpoint made once per test run.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest
from conftest import CYPRUS_23, MELODY, REPO, needs_data, run_cli, torch_threads

from keydance.errors import KeydanceError
from keydance.synthesis import controls, ranges, variants
from keydance.synthesis.controls import ControlWarning

CLIP = CYPRUS_23 / "Theodora_Pleased.bvh"


# ----------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="session")
def trained_melody():
    path = os.environ.get("KEYDANCE_TEST_CHECKPOINT") or REPO / "checkpoints" / "melody.pt"
    if not os.path.isfile(path):
        pytest.skip("no trained melody checkpoint (checkpoints/melody.pt or KEYDANCE_TEST_CHECKPOINT)")
    from keydance.checkpoint import load_checkpoint

    ck = load_checkpoint(path)
    if ck["skeleton"].get("name") != "melody":
        pytest.skip(f"{path} is not a melody checkpoint")
    return ck


@pytest.fixture(scope="session")
def melody_keys(trained_melody):
    """Three keyframes 30 frames apart from a clip the checkpoint did not train on, if any."""
    import re

    from keydance.io import load_motion

    split = trained_melody.get("split", {})
    folders = [re.sub(r"-[0-9a-f]{6}$", "", n) for n, s in split.items() if s == "test"]  # hash on a name clash
    names = sorted(n for n in folders if (MELODY / n).is_dir()) or ["DANCE_W_1"]
    motion = load_motion(MELODY / names[0])
    return [(motion, 100), (motion, 130), (motion, 160)]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    with torch_threads(1):
        yield


def _quiet(fn, *args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ControlWarning)
        return fn(*args, **kw)


# ----------------------------------------------------------------------------- controls

def test_lengths_are_checked():
    assert controls.key_frames_of([30, 40], 3).tolist() == [0, 30, 70]
    with pytest.raises(KeydanceError, match="at least 1 frame"):
        controls.key_frames_of([0], 2)
    for bad in (4, 401):
        with pytest.raises(KeydanceError, match="5 to 400"):
            controls.key_frames_of([bad], 2)
    with pytest.raises(KeydanceError, match="need 2 segment length"):
        controls.key_frames_of([30], 3)


def test_part_values_parse_and_reject_unknown_parts():
    assert controls.parse_part_values("right_arm=1.5, left_leg=2") == {"right_arm": 1.5, "left_leg": 2.0}
    with pytest.raises(KeydanceError, match="unknown body part 'tail'"):
        controls.parse_part_values("tail=2")
    with pytest.raises(KeydanceError, match="not a number"):
        controls.parse_part_values("trunk=fast")
    s = controls.scale_factors(np.ones((4, 5)), 2.0, {"right_arm": 1.5})
    assert s[0].tolist() == [2, 2, 3, 2, 2]


KEY_ROOTS = np.array([[0.0, 90.0, 0.0], [100.0, 95.0, 0.0], [100.0, 90.0, 100.0]])
KEY_FRAMES = np.array([0, 20, 50])
FACING = np.zeros(3)


def test_generated_trajectories():
    line, spec = controls.make_trajectory("line", KEY_ROOTS, KEY_FRAMES, FACING, None)
    assert spec == "line" and line.shape == (51, 3)
    np.testing.assert_allclose(line[KEY_FRAMES], KEY_ROOTS)
    np.testing.assert_allclose(np.diff(line[:21, 0]), 5.0)  # constant speed within a segment
    spline, spec = controls.make_trajectory(None, KEY_ROOTS, KEY_FRAMES, FACING, None)
    assert spec == "spline"
    np.testing.assert_allclose(spline[KEY_FRAMES], KEY_ROOTS, atol=1e-9)
    assert np.abs(spline[1:20, 2]).max() > 1.0  # curved, not the straight line
    arc, _ = controls.make_trajectory("arc:80", KEY_ROOTS, KEY_FRAMES, FACING, None)
    np.testing.assert_allclose(arc[KEY_FRAMES][:, [0, 2]], KEY_ROOTS[:, [0, 2]], atol=1e-9)
    # Every point of the first segment (going +x) is 80 cm from one centre on its left (-z; facing
    # +z the left is +x), so the minor arc bulges to the right (+z) and turns left all the way.
    mid = arc[10, [0, 2]]
    centre = np.array([50.0, np.sqrt(80 ** 2 - 50 ** 2) * -1.0])
    d = np.linalg.norm(arc[:21][:, [0, 2]] - centre, axis=-1)
    np.testing.assert_allclose(d, 80.0, atol=1e-6)
    assert mid[1] > 0
    with pytest.raises(KeydanceError, match="radius of at least 50.0"):
        controls.make_trajectory("arc:40", KEY_ROOTS, KEY_FRAMES, FACING, None)
    jump, spec = controls.make_trajectory("line+jump:30", KEY_ROOTS, KEY_FRAMES, FACING, None)
    assert spec == "line+jump:30"
    assert jump[10, 1] - line[10, 1] == pytest.approx(30.0)
    np.testing.assert_allclose(jump[KEY_FRAMES], line[KEY_FRAMES])
    squat, _ = controls.make_trajectory("line+squat:20:10", KEY_ROOTS, KEY_FRAMES, FACING, None)
    assert (squat[:, 1] <= line[:, 1] + 1e-9).all() and (line[:, 1] - squat[:, 1]).max() == pytest.approx(20.0)
    assert squat[0:5, 1].tolist() == line[0:5, 1].tolist()  # a 10-frame dip centred in the segment
    for bad, msg in (("jump:-3", "positive"), ("wiggle", "unknown trajectory"), ("arc", "radius"),
                     ("jump:5+line", "only jump")):
        with pytest.raises(KeydanceError, match=msg):
            controls.make_trajectory(bad, KEY_ROOTS, KEY_FRAMES, FACING, None)
    with pytest.raises(KeydanceError, match="one clip"):
        controls.make_trajectory("clip", KEY_ROOTS, KEY_FRAMES, FACING, None)


def test_trajectory_and_velocity_files(tmp_path):
    f = tmp_path / "path.csv"
    f.write_text("frame,x,y,z\n0,0,90,0\n10,50,90,0\n20,100,90,0\n")
    path = controls.read_trajectory_csv(f, 21)
    assert path[5].tolist() == [25.0, 90.0, 0.0]
    with pytest.raises(KeydanceError, match="covers frames 0..20, but the dance needs frames 0..30"):
        controls.read_trajectory_csv(f, 31)
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,x,y,z\n0,0,90\n")
    with pytest.raises(KeydanceError, match=r"bad.csv:2: expected 4 columns"):
        controls.read_trajectory_csv(bad, 5)
    v = tmp_path / "v.csv"
    v.write_text("frame,right_arm\n1,2\n10,4\n")
    out = controls.read_velocity_curve(v, 11, np.ones((11, 5)))
    assert out[:, 2].tolist()[1:] == pytest.approx(np.linspace(2, 4, 10).tolist())
    assert (out[:, [0, 1, 3, 4]] == 1).all()
    v.write_text("frame,tail\n1,2\n10,4\n")
    with pytest.raises(KeydanceError, match="unknown body part 'tail'"):
        controls.read_velocity_curve(v, 11, np.ones((11, 5)))
    v.write_text("1,1,2,3,4,5\n10,1,2,3,4,5\n")
    assert controls.read_velocity_curve(v, 11, np.zeros((11, 5)))[5].tolist() == [1, 2, 3, 4, 5]


def test_range_warnings_name_the_control_and_the_excess():
    stats = dict(root_speed_p99=5.0, root_height_range=[80.0, 110.0], velocity_factor_p99=[5.0] * 5)
    traj = np.zeros((30, 3))
    traj[:, 0] = np.arange(30) * 8.0  # 8 cm/frame
    traj[:, 1] = 120.0
    fac = np.full((30, 5), 4.0)
    fac[:, 2] = 6.0
    with pytest.warns(ControlWarning) as rec:
        msgs = ranges.check_ranges(traj, fac, stats)
    assert len(rec) == 3 and len(msgs) == 3
    text = " | ".join(msgs)
    assert "root speed reaches 8.00 cm/frame" in text and "3.00 above" in text
    assert "10.0 cm above the training range 80.0..110.0" in text
    assert "right_arm reaches 6.00" in text and "1.00 (20%) above" in text
    with warnings.catch_warnings():
        warnings.simplefilter("error", ControlWarning)
        assert ranges.check_ranges(traj * [0.5, 0.8, 1], fac * 0.5, stats) == []


# ----------------------------------------------------------------------------- synthesis

@needs_data
def test_keyframes_exact_through_four_keyframes(tiny_cyprus):
    from keydance.io import load_motion
    from keydance.synthesis.pipeline import synthesize

    clip = load_motion(CLIP)
    frames = [300, 200, 250, 350]  # not increasing: the default trajectory is a spline
    r = _quiet(synthesize, tiny_cyprus, [(clip, f) for f in frames], [12, 20, 8])
    assert r.trajectory_spec == "spline" and r.num_frames == 41
    assert r.key_frames.tolist() == [0, 12, 32, 40]
    np.testing.assert_allclose(r.positions[r.key_frames], clip.select(r.skeleton.joints)[frames], atol=1e-6)
    np.testing.assert_allclose(r.trajectory[r.key_frames], clip.select([r.skeleton.root])[frames, 0])
    # Plain poses work too (no rotations to start from: the first keyframe is the rest pose).
    poses = clip.select(r.skeleton.joints)[[10, 40]]
    r2 = _quiet(synthesize, tiny_cyprus, list(poses), [10], trajectory="line")
    np.testing.assert_allclose(r2.positions[[0, 10]], poses, atol=1e-6)
    assert r2.motion.has_rotations
    with pytest.raises(KeydanceError, match="trajectory 'clip' needs every keyframe from one clip"):
        synthesize(tiny_cyprus, list(poses), [10], trajectory="clip")
    with pytest.raises(KeydanceError, match=r"keyframe 2 has shape \(3,\)"):
        synthesize(tiny_cyprus, [poses[0], np.zeros(3)], [10])


@needs_data
def test_velocity_scale_and_jump_steer_the_model(trained_melody, melody_keys):
    """The trained model moves faster with a higher velocity scale and rises with a jump."""
    from keydance.synthesis.pipeline import synthesize

    means = {}
    for s in (0.5, 1.0, 1.5):
        r = _quiet(synthesize, trained_melody, melody_keys, [30, 30], velocity_scale=s)
        means[s] = float(r.generated_factors[1:].mean())
    print("mean generated velocity factor by scale:", {k: round(v, 3) for k, v in means.items()})
    assert means[0.5] < means[1.0] < means[1.5]
    flat = _quiet(synthesize, trained_melody, melody_keys, [30, 30])
    jump = _quiet(synthesize, trained_melody, melody_keys, [30, 30], trajectory="clip+jump:30")
    mid = np.r_[10:21, 40:51]  # the middle third of each segment, where the bump is highest
    rise = float((jump.generated_trajectory[mid, 1] - flat.generated_trajectory[mid, 1]).mean())
    print(f"jump:30 raises the generated root by {rise:.1f} cm in mid-segment")
    assert rise > 5.0


@needs_data
def test_foot_lock_lowers_skating_and_variants_differ(trained_melody, melody_keys):
    from keydance.synthesis.pipeline import synthesize

    r = _quiet(synthesize, trained_melody, melody_keys, [30, 30], foot_lock=True, variants=3, seed=1)
    for c in r.candidates:
        print(f"foot skating {c.foot_skating_before:.3f} -> {c.foot_skating_after:.3f} cm/frame")
        # Heel and toe each held at their own place: at least a halving (0.04-0.12 of before measured).
        assert c.foot_skating_after < 0.5 * c.foot_skating_before
        np.testing.assert_array_equal(c.positions[r.key_frames], np.stack([k.pose for k in r.keyframes]))
    print(f"variants differ by {r.variant_spread:.2f} cm per joint")
    assert r.variant_spread > 0.5
    off = np.linalg.norm((r.candidates[1].trajectory - r.trajectory)[:, [0, 2]], axis=-1)
    assert 0 < off.max() <= variants.VARIANT_LATERAL_CM + 1e-9
    again = _quiet(synthesize, trained_melody, melody_keys, [30, 30], variants=3, seed=1)
    np.testing.assert_array_equal(again.candidates[2].trajectory, r.candidates[2].trajectory)  # seeded


# ----------------------------------------------------------------------------- command line

def _one_error_line(proc, *needles):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("keydance: error: "), proc.stderr
    for n in needles:
        assert n in lines[0]


@needs_data
def test_cli_errors_are_one_line(tiny_cyprus, tmp_path):
    out = tmp_path / "dance.npz"
    base = ["synthesize", "--checkpoint", tiny_cyprus, "--out", out, "--threads", 1]
    p = run_cli(*base, "--keyframes", f"{CLIP}@100", f"{CLIP}@130", "--lengths", 0)
    _one_error_line(p, "segment 1 length is 0 frames")
    p = run_cli(*base, "--keyframes", f"{MELODY / 'DANCE_C_2'}@10", f"{MELODY / 'DANCE_C_2'}@50", "--lengths", 40)
    _one_error_line(p, "skeleton 'melody'", "trained on skeleton 'cyprus'")
    short = tmp_path / "short.csv"
    short.write_text("frame,x,y,z\n0,0,90,0\n10,10,90,0\n")
    p = run_cli(*base, "--keyframes", f"{CLIP}@100", f"{CLIP}@130", "--lengths", 30, "--trajectory", short)
    _one_error_line(p, "short.csv", "covers frames 0..10")
    assert not out.exists()


@needs_data
def test_cli_synthesize_and_demo(tiny_cyprus, tmp_path):
    out = tmp_path / "dance.bvh"
    p = run_cli("synthesize", "--checkpoint", tiny_cyprus, "--keyframes", f"{CLIP}@100", f"{CLIP}@110",
                f"{CLIP}@120", "--lengths", 10, 10, "--trajectory", "clip+jump:60", "--part-scale", "right_arm=1.5",
                "--foot-lock", "--variants", 2, "--out", out, "--html", tmp_path / "v.html", "--plots",
                tmp_path / "plots", "--threads", 1)
    assert p.returncode == 0, p.stderr
    assert out.is_file() and (tmp_path / "dance-v1.bvh").is_file() and (tmp_path / "v.html").is_file()
    assert (tmp_path / "plots" / "trajectory.png").is_file() and (tmp_path / "plots" / "velocity_factors.png").is_file()
    warn = [ln for ln in p.stderr.splitlines() if ln.startswith("keydance: warning: ")]
    assert any("root height reaches" in ln and "cm above the training range" in ln for ln in warn), p.stderr
    assert "foot skating" in p.stdout and "2 variants differ" in p.stdout

    demo = tmp_path / "demo"
    p = run_cli("demo", "--checkpoint", tiny_cyprus, "--out", demo, "--length", 10, "--threads", 1)
    assert p.returncode == 0, p.stderr
    for name in ("demo.bvh", "demo.gif", "demo.html", "trajectory.png", "velocity_factors.png"):
        assert (demo / name).is_file() and str(demo / name) in p.stdout


def test_cli_synthesize_builds_the_network_once(tiny_cyprus, tmp_path, monkeypatch, capsys):
    """The command loads the checkpoint for its output checks and hands that model to
    ``synthesize``, which uses it as it is: one network built per call."""
    import keydance.checkpoint
    from keydance.cli.app import main
    from keydance.synthesis.pipeline import LoadedModel, load_model

    built = []
    real = keydance.checkpoint.build_model
    monkeypatch.setattr(keydance.checkpoint, "build_model", lambda ck: built.append(1) or real(ck))
    out = tmp_path / "once.npz"
    code = main(["synthesize", "--checkpoint", str(tiny_cyprus), "--keyframes", f"{CLIP}@100", f"{CLIP}@110",
                 "--lengths", "10", "--out", str(out), "--no-follow"])
    assert code in (0, None) and out.is_file()
    assert len(built) == 1
    model = load_model(str(tiny_cyprus))
    assert load_model(model) is model and isinstance(model, LoadedModel)


def test_demo_without_a_model(monkeypatch, tmp_path):
    from keydance import demo

    monkeypatch.setattr(demo, "DEFAULT_CHECKPOINT", tmp_path / "checkpoints" / "melody.pt")
    with pytest.raises(KeydanceError, match="no model yet"):
        demo.run_demo(out=tmp_path / "out")
    assert not (tmp_path / "out").exists()
