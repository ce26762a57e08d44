"""The command line contract: convert, features, info, skeleton choice, errors, no torch."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import (CYPRUS_23, CYPRUS_RAW, FINGERS, MELODY, _keydance_command, chain_bvh_text, needs_data,
                      run_cli)

from keydance.io import load_motion

# A user skeleton on ten of the Cyprus joint names (a subset, so it only wins when asked for or
# when a file has exactly these joints).
TINY_JOINTS = [("Hips", ""), ("LeftUpLeg", "Hips"), ("LeftFoot", "LeftUpLeg"), ("LeftToeBase", "LeftFoot"),
               ("RightUpLeg", "Hips"), ("RightFoot", "RightUpLeg"), ("RightToeBase", "RightFoot"),
               ("Spine", "Hips"), ("LeftArm", "Spine"), ("RightArm", "Spine")]
TINY_TOML = """
name = "tinyuser"
kind = "rotations"
root = "Hips"
joints = [%s]
facing = { left_hip = "LeftUpLeg", right_hip = "RightUpLeg", left_shoulder = "LeftArm", right_shoulder = "RightArm" }
contacts = ["LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"]
[parts.trunk]
Hips = 1
Spine = 2
[parts.left_arm]
LeftArm = 1
[parts.right_arm]
RightArm = 1
[parts.left_leg]
LeftUpLeg = 1
LeftFoot = 3
LeftToeBase = 4
[parts.right_leg]
RightUpLeg = 1
RightFoot = 3
RightToeBase = 4
""" % ", ".join(f'["{n}", "{p}"]' for n, p in TINY_JOINTS)


@pytest.fixture
def user_skeletons(tmp_path):
    folder = tmp_path / "my-skeletons"
    folder.mkdir()
    (folder / "tinyuser.toml").write_text(TINY_TOML)
    return folder


def _tiny_bvh(path, frames: int = 5) -> None:
    """A BVH whose joints are exactly TINY_JOINTS (depth-first order)."""
    children = {n: [c for c, p in TINY_JOINTS if p == n] for n, _ in TINY_JOINTS}
    lines = ["HIERARCHY"]

    def emit(name, depth):
        pad = "  " * depth
        lines.extend([pad + ("ROOT " if depth == 0 else "JOINT ") + name, pad + "{",
                      f"{pad}  OFFSET 0 {0 if depth == 0 else 10} 0", f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation"])
        for c in children[name]:
            emit(c, depth + 1)
        if not children[name]:
            lines.extend([pad + "  End Site", pad + "  {", pad + "    OFFSET 0 1 0", pad + "  }"])
        lines.append(pad + "}")

    emit("Hips", 0)
    rng = np.random.default_rng(0)
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.02"]
    lines += [" ".join(f"{v:.3f}" for v in rng.uniform(-30, 30, 3 * len(TINY_JOINTS))) for _ in range(frames)]
    path.write_text("\n".join(lines) + "\n")


def _info(path, *extra, env=None) -> dict:
    proc = run_cli("info", path, "--json", *extra, env=env)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@needs_data
def test_a_closed_output_pipe_ends_quietly():
    """``keydance info FILE | head -1``: the reader is gone before the output is written; the
    command ends with 141 (SIGPIPE's shell code) and no traceback."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # every write to the pipe now fails, deterministically
    try:
        proc = subprocess.run(_keydance_command() + ["info", str(CYPRUS_23 / "Sophie_Sad.bvh")], stdout=write_end,
                              stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert proc.returncode == 141 and proc.stderr == "", proc.stderr


# ----- 7. recognition through the CLI, overrides, user skeletons -----

@needs_data
def test_info_json_fields():
    info = _info(CYPRUS_23 / "Sophie_Sad.bvh")
    assert info["frames"] == 600
    assert info["fps"] == pytest.approx(30.0, rel=1e-4)
    assert info["duration_s"] == pytest.approx(20.0, rel=1e-4)
    assert info["joints"] == 24
    assert info["skeleton"] == "cyprus"
    melody = _info(MELODY / "DANCE_W_24")
    assert (melody["fps"], melody["joints"], melody["skeleton"]) == (25.0, 21, "melody")
    assert melody["duration_s"] == pytest.approx(melody["frames"] / 25.0)


@needs_data
def test_user_skeleton_found_by_name_and_override(tmp_path, user_skeletons):
    env = {"KEYDANCE_SKELETONS": str(user_skeletons)}
    raw = CYPRUS_RAW / "Sophie_Sad.bvh"
    assert _info(raw)["skeleton"] == "cyprus"
    assert _info(raw, env=env)["skeleton"] == "cyprus"  # closest match still wins
    assert _info(raw, "--skeleton", "tinyuser", env=env)["skeleton"] == "tinyuser"
    assert _info(raw, "--skeleton", user_skeletons / "tinyuser.toml")["skeleton"] == "tinyuser"
    # without the env var the name is unknown
    proc = run_cli("info", raw, "--skeleton", "tinyuser")
    assert proc.returncode == 2 and "unknown skeleton 'tinyuser'" in proc.stderr
    # features on the override use the user's joints
    out = tmp_path / "f.npz"
    proc = run_cli("features", raw, "-o", out, "--skeleton", "tinyuser", env=env)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as z:
        assert str(z["skeleton"]) == "tinyuser"
        assert z["joints"].tolist() == [n for n, _ in TINY_JOINTS]
        assert z["local_positions"].shape == (600, 9, 3)
        assert z["velocity_factors"].shape == (600, 5)


def test_user_skeleton_recognised_from_joint_names(tmp_path, user_skeletons):
    path = tmp_path / "tiny.bvh"
    _tiny_bvh(path)
    assert _info(path)["skeleton"] is None
    assert _info(path, env={"KEYDANCE_SKELETONS": str(user_skeletons)})["skeleton"] == "tinyuser"


@needs_data
def test_wrong_skeleton_override_is_an_error(tmp_path):
    proc = run_cli("convert", CYPRUS_23 / "Sophie_Sad.bvh", "-o", tmp_path / "x.npz", "--skeleton", "bandai")
    assert proc.returncode == 2
    assert "bandai" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.npz").exists()


# ----- 8. convert and features write what they promise -----

@needs_data
def test_convert_to_npz(tmp_path):
    out = tmp_path / "clip.npz"
    proc = run_cli("convert", CYPRUS_RAW / "Andria_Afraid_v1.bvh", "-o", out, "--drop-joints", FINGERS)
    assert proc.returncode == 0, proc.stderr
    authors = load_motion(CYPRUS_23 / "Andria_Afraid_v1.bvh")
    with np.load(out) as z:
        pos, joints, parents, fps = z["positions"], z["joints"], z["parents"], float(z["fps"])
        assert str(z["skeleton"]) == "cyprus"
    assert pos.shape == (885, 24, 3)
    assert joints.shape == (24,) and joints.tolist() == authors.joints
    assert parents.shape == (24,) and parents[0] == -1 and (parents[1:] >= 0).all()
    assert (parents[1:] < np.arange(1, 24)).all()
    assert fps == pytest.approx(30.0, rel=1e-4)
    assert np.abs(pos - authors.positions).max() < 1e-3
    # the .npz converts back to BVH (it carries rotations)
    back = tmp_path / "back.bvh"
    proc = run_cli("convert", out, "-o", back)
    assert proc.returncode == 0, proc.stderr
    assert np.abs(load_motion(back).positions - authors.positions).max() < 1e-3


@needs_data
def test_convert_skeleton_flag_and_melody(tmp_path):
    out = tmp_path / "m.npz"
    proc = run_cli("convert", MELODY / "DANCE_W_24", "-o", out, "--skeleton", "melody")
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as z:
        assert z["positions"].shape[1:] == (21, 3)
        assert "rotations" not in z
        assert (z["parents"] == -1).sum() == 1
        assert np.array_equal(z["positions"], load_motion(MELODY / "DANCE_W_24").positions)


@needs_data
def test_convert_to_bvh_reads_back(tmp_path):
    out = tmp_path / "clip.bvh"
    proc = run_cli("convert", CYPRUS_RAW / "Sophie_Sad.bvh", "-o", out, "--drop-joints", FINGERS)
    assert proc.returncode == 0, proc.stderr
    again = load_motion(out)
    authors = load_motion(CYPRUS_23 / "Sophie_Sad.bvh")
    assert again.joints == authors.joints
    assert again.skeleton.name == "cyprus"
    assert np.abs(again.positions - authors.positions).max() < 1e-3


@needs_data
@pytest.mark.parametrize("src, joints", [(CYPRUS_23 / "Sophie_Sad.bvh", 24), (MELODY / "DANCE_W_24", 21)],
                         ids=["cyprus", "melody"])
def test_features_layout(tmp_path, src, joints):
    out = tmp_path / "f.npz"
    proc = run_cli("features", src, "-o", out)
    assert proc.returncode == 0, proc.stderr
    T = load_motion(src).num_frames
    with np.load(out) as z:
        assert z["root_position"].shape == (T, 3)
        assert z["facing_angle"].shape == (T,)
        assert np.abs(z["facing_angle"]).max() <= np.pi
        assert z["local_positions"].shape == (T, joints - 1, 3)
        assert z["velocities"].shape == (T, joints, 3)
        assert np.array_equal(z["velocities"][0], z["velocities"][1])
        assert z["contacts"].shape == (T, 4)
        assert set(np.unique(z["contacts"])) <= {0.0, 1.0}
        assert z["velocity_factors"].shape == (T, 5)
        assert (z["velocity_factors"] >= 0).all()


# ----- bad input: exit 2, one stderr line naming the file, no traceback, no output left -----

def _bad_inputs(tmp_path):
    missing = tmp_path / "missing.bvh"
    empty = tmp_path / "empty.bvh"
    empty.write_text("")
    folder = tmp_path / "folder.bvh"
    folder.mkdir()
    header_cut = tmp_path / "header_cut.bvh"
    text = chain_bvh_text()
    header_cut.write_text(text[: text.index("JOINT Side")])
    rows_cut = tmp_path / "rows_cut.bvh"
    rows_cut.write_text(text[: len(text) - 12])  # last frame cut mid-row
    bad_json = tmp_path / "bad" / "skeletons.json"
    bad_json.parent.mkdir()
    bad_json.write_text('{"center": [[0, 0, 0]], "skeletons": ')
    return [missing, empty, folder, header_cut, rows_cut, bad_json.parent]


@pytest.mark.parametrize("command", ["convert", "features", "info"])
def test_bad_inputs_exit_2_with_one_line(tmp_path, command):
    for bad in _bad_inputs(tmp_path):
        out = tmp_path / "out.npz"
        args = [command, bad] + ([] if command == "info" else ["-o", out])
        proc = run_cli(*args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, (bad, proc.stderr)
        assert len(lines) == 1, (bad, proc.stderr)
        assert "Traceback" not in proc.stderr
        assert bad.name in lines[0] or str(bad) in lines[0], (bad, lines[0])
        assert lines[0].startswith("keydance: error: ")
        assert not out.exists()


def test_output_is_never_an_input(tmp_path):
    src = tmp_path / "clip.bvh"
    src.write_text(chain_bvh_text())
    before = src.read_bytes()
    proc = run_cli("convert", src, "-o", src)
    assert proc.returncode == 2 and "input" in proc.stderr
    assert src.read_bytes() == before


def test_io_and_features_never_import_torch():
    code = ("import keydance.cli.app, keydance.io, keydance.features, keydance.data.cache; import sys; "
            "assert 'torch' not in sys.modules")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_convert_never_imports_torch_or_scipy(tmp_path):
    """The whole convert path, run in-process, stays light (start-up time is the benchmark)."""
    src = tmp_path / "clip.bvh"
    src.write_text(chain_bvh_text())
    code = ("import sys; from keydance.cli.app import main; rc = main(['convert', sys.argv[1], '-o', sys.argv[2]]); "
            "assert rc == 0; bad = [m for m in ('torch', 'scipy', 'matplotlib') if m in sys.modules]; "
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code, str(src), str(tmp_path / "o.npz")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
