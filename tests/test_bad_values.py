"""Bad values, not only bad files (issue 42): every numeric setting range-checked, every output
path checked before anything is written. Each refusal is one stderr line and exit status 2, and
the user's files are as they were.

Commands run in-process through ``keydance.cli.main`` (as tests/test_bad_input.py does), on the
shipped checkpoints and the real Cyprus and melody data; nothing here trains (``train`` is only
asked things it refuses before its first step). The last test feeds extreme values to every
numeric flag of synthesize, train, prepare, average and convert (hypothesis).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import CYPRUS_23, MELODY, REPO, needs_data, run_cli

from keydance.errors import KeydanceError

CYPRUS_CK = REPO / "checkpoints" / "cyprus.pt"
MELODY_CK = REPO / "checkpoints" / "melody.pt"
CLIP = CYPRUS_23 / "Sophie_Sad.bvh"


def run(argv) -> tuple[int, str, str]:
    """``keydance.cli.main(argv)`` here: (exit code, stdout, stderr); torch's thread count is
    put back afterwards (``--threads`` sets it for the process)."""
    import torch

    from keydance.cli.app import main

    threads = torch.get_num_threads()
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main([str(a) for a in argv])
    finally:
        torch.set_num_threads(threads)
    return code, out.getvalue(), err.getvalue()


def refused(argv, *words) -> str:
    """Run ``argv``; it must exit 2 with one stderr line, no usage text, holding ``words``."""
    code, _, err = run(argv)
    lines = err.strip().splitlines()
    assert code == 2, f"exit {code}: {err}"
    assert len(lines) == 1, f"{len(lines)} stderr lines: {err}"
    assert lines[0].startswith("keydance: error: ") and "Traceback" not in err and "usage:" not in err, err
    for w in words:
        assert w.lower() in lines[0].lower(), f"{lines[0]!r} should say {w!r}"
    return lines[0]


def synth(*extra, out=None, lengths=(10,)):
    keys = [f"{CLIP}@0", f"{CLIP}@{sum(lengths)}"] if len(lengths) == 1 else [
        f"{CLIP}@{k}" for k in np.concatenate([[0], np.cumsum(lengths)])]
    return (["synthesize", "--checkpoint", CYPRUS_CK, "--keyframes", *keys, "--lengths", *lengths]
            + (["--out", out] if out is not None else []) + list(extra))


def state(folder: Path) -> dict:
    """Every file under ``folder``: its bytes and mtime (nothing else may change)."""
    return {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.rglob("*")) if p.is_file()}


needs_cyprus = pytest.mark.skipif(not (CLIP.is_file() and CYPRUS_CK.is_file()),
                                  reason="needs the Cyprus data and checkpoints/cyprus.pt")
needs_melody_ck = pytest.mark.skipif(not MELODY_CK.is_file(), reason="needs checkpoints/melody.pt")


# ----------------------------------------------------------------------------- 1. weights


@needs_melody_ck
def test_average_refuses_non_finite_weights(tmp_path):
    out = tmp_path / "avg.pt"
    for w in (("nan", "nan"), ("inf", "0"), ("-0.5", "1.5"), ("1e300", "0")):
        refused(["average", MELODY_CK, MELODY_CK, "-o", out, "--weights", *w], "--weights", "[0, 1]")
    from keydance.checkpoint import average_checkpoints

    with pytest.raises(KeydanceError, match="non-negative numbers that sum to 1"):
        average_checkpoints([MELODY_CK, MELODY_CK], out, weights=[math.nan, math.nan])
    assert not out.exists()


@needs_melody_ck
def test_average_of_a_non_finite_input_is_never_written(tmp_path):
    import torch

    from keydance.checkpoint import _MEASURED, load_checkpoint, save_checkpoint

    ck = load_checkpoint(MELODY_CK)
    key = next(k for k, v in ck["model"].items() if v.is_floating_point() and not k.endswith(_MEASURED))
    save_checkpoint({**ck, "model": {**ck["model"], key: torch.full_like(ck["model"][key], math.nan)}},
                    tmp_path / "nan.pt")
    refused(["average", MELODY_CK, tmp_path / "nan.pt", "-o", tmp_path / "avg.pt"], "NaN or infinite", key)
    assert not (tmp_path / "avg.pt").exists()


# ----------------------------------------------------------------------------- 2. huge controls


@needs_cyprus
def test_huge_controls_are_refused_naming_the_control(tmp_path):
    out = tmp_path / "dance.bvh"
    refused(synth("--velocity-scale", "1e30", out=out), "--velocity-scale", "[0, 100]")
    refused(synth("--velocity-scale", "1e20", out=out), "--velocity-scale")
    refused(synth("--part-factors", "left_arm=1e30", out=out), "--part-factors left_arm", "[0, 1000]")
    refused(synth("--part-scale", "right_leg=inf", out=out), "--part-scale right_leg", "[0, 100]")
    csv = tmp_path / "path.csv"
    csv.write_text("frame,x,y,z\n" + "".join(f"{f},{1e30 * f},90,0\n" for f in range(11)))
    refused(synth("--trajectory", csv, out=out), "path.csv:3", "[-100000, 100000]")
    for spec, words in (("arc:1e30", "radius"), ("spline+jump:1e30", "height"), ("squat:1e30", "depth")):
        refused(synth("--trajectory", spec, out=out), spec.split("+")[-1], words)
    curve = tmp_path / "curve.csv"
    curve.write_text("frame,left_arm\n" + "".join(f"{f},{1e30}\n" for f in range(1, 11)))
    refused(synth("--velocity-curve", curve, out=out), "curve.csv:2", "[0, 1000]")
    assert list(tmp_path.glob("dance*")) == []


@needs_cyprus
def test_scales_at_their_limits_clamp_with_a_warning_and_stay_finite(tmp_path):
    out = tmp_path / "dance.bvh"  # a .bvh: the IK that raised LinAlgError on NaN positions
    code, _, err = run(synth("--velocity-scale", "100", "--part-scale", "left_arm=100", out=out))
    assert code == 0, err
    assert "keydance: warning: velocity factor of left_arm clamped to 1000 cm/frame" in err
    from keydance.io import load_motion

    assert np.isfinite(load_motion(out).positions).all()


@needs_cyprus
def test_a_run_that_would_write_nan_refuses_to_write(tmp_path, monkeypatch):
    from keydance.synthesis import pipeline

    real = pipeline._generate

    def nan_generate(*a, **kw):
        return [np.full_like(p, np.nan) for p in real(*a, **kw)]

    monkeypatch.setattr(pipeline, "_generate", nan_generate)
    out = tmp_path / "dance.npz"
    refused(synth(out=out), "not finite", "nothing was written")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- 3. every output first


@needs_cyprus
def test_every_output_is_checked_before_the_first_is_written(tmp_path):
    dance = tmp_path / "dance.npz"
    assert run(synth(out=dance))[0] == 0  # a dance keydance wrote: replaced by a rerun, without --force
    (tmp_path / "notes.html").write_text("<p>mine</p>")
    (tmp_path / "afile").write_text("mine")
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "trajectory.png").write_bytes(b"\x89PNG my own picture")
    before = state(tmp_path)
    refused(synth("--gif", tmp_path / "nodir" / "a.gif", out=dance), "nodir", "does not exist")
    refused(synth("--html", tmp_path / "notes.html", out=dance), "notes.html", "--force")
    refused(synth("--plots", tmp_path / "afile", out=dance), "afile", "not a folder")
    refused(synth("--plots", tmp_path / "plots", out=dance), "trajectory.png", "--force")
    refused(synth("--html", tmp_path / "afile" / "x.html", out=dance), "afile")
    refused(synth("--variants", "2", "--gif", tmp_path / "notes.html", out=dance), "must end in .gif")
    (tmp_path / "dance.csv").write_text("frame,x,y,z\n0,0,90,0\n10,10,90,0\n")
    before = state(tmp_path)
    refused(synth("--trajectory", tmp_path / "dance.csv", out=tmp_path / "dance.csv"), "is an input")
    assert state(tmp_path) == before
    code, _, err = run(synth("--html", tmp_path / "notes.html", "--force", out=dance))
    assert code == 0 and 'name="generator" content="keydance"' in (tmp_path / "notes.html").read_text(), err


@needs_cyprus
def test_a_failure_while_writing_leaves_every_file_as_it_was(tmp_path, monkeypatch):
    """The outputs are staged (keydance.errors.staged_writes): the main output and the variants
    are written, then the HTML preview fails; none of them replaces anything, no temporary is
    left, and a --plots folder the run made is gone again."""
    from keydance.render import previews

    dance = tmp_path / "dance.npz"
    assert run(synth("--variants", "2", out=dance))[0] == 0
    before = state(tmp_path)

    def broken(path, **kw):
        raise KeydanceError("disk full (simulated)", path)

    monkeypatch.setattr(previews, "write_html", broken)
    refused(synth("--variants", "2", "--gif", tmp_path / "a.gif", "--html", tmp_path / "a.html",
                  "--plots", tmp_path / "new-plots", "--seed", "1", out=dance), "simulated")
    assert state(tmp_path) == before
    assert not (tmp_path / "new-plots").exists()


# ----------------------------------------------------------------------------- 4. unwritable folders


def _sys_refuses() -> bool:
    import tempfile

    try:
        fd, tmp = tempfile.mkstemp(dir="/sys")
    except OSError:
        return True
    os.close(fd)
    os.unlink(tmp)
    return False


needs_sys = pytest.mark.skipif(not Path("/sys").is_dir() or not _sys_refuses(),
                               reason="needs /sys, a folder in which no file can be made")


@needs_sys
@needs_data
@needs_melody_ck
def test_an_unwritable_output_folder_is_one_line(tmp_path):
    refused(["convert", CLIP, "-o", "/sys/x.npz"], "/sys", "cannot be written")
    refused(["slim", MELODY_CK, "-o", "/sys/x.pt"], "/sys", "cannot be written")
    refused(["average", MELODY_CK, MELODY_CK, "-o", "/sys/x.pt"], "/sys", "cannot be written")
    refused(synth(out="/sys/x.npz"), "/sys", "cannot be written")
    refused(synth("--gif", "/sys/a.gif", out=tmp_path / "d.npz"), "/sys", "cannot be written")
    refused(["train", "--data", tmp_path, "--out", "/sys/run"], "/sys", "cannot be written")
    assert list(tmp_path.iterdir()) == []


@needs_data
@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        refused(["convert", CLIP, "-o", ro / "x.npz"], "cannot be written")
        refused(["train", "--data", tmp_path, "--out", ro / "run"], "cannot be written")
    finally:
        ro.chmod(0o755)


# ----------------------------------------------------------------------------- 6. config values


def test_config_values_are_range_checked(tmp_path):
    cases = [({"train": {"batch_size": -4}}, "train.batch_size", "[1, 65536]"),
             ({"train": {"lr": float("nan")}}, "train.lr", "(0, 10]"),
             ({"train": {"lr": 1e300}}, "train.lr", "1e+300"),
             ({"train": {"steps": -1}}, "train.steps", "[0, 1000000000]"),
             ({"train": {"val_lengths": [10, 0]}}, "train.val_lengths[1]", "[1, 400]"),
             ({"train": {"vfac_aug_scale": [1.2, float("inf")]}}, "train.vfac_aug_scale[1]", "(0, 100]"),
             ({"train": {"seed": -1}}, "train.seed", "[0, 4294967295]"),
             ({"train": {"min_len_start": 50, "max_len_start": 10}}, "train.min_len_start", "at most"),
             ({"model": {"tf_heads": 0}}, "model.tf_heads", "[1, 256]"),
             ({"loss": {"w_rec": -1}}, "loss.w_rec", "[0, 1000000]")]
    for k, (doc, name, rng) in enumerate(cases):
        cfg = tmp_path / f"c{k}.json"
        cfg.write_text(json.dumps(doc))  # NaN and Infinity as Python's json writes them
        refused(["train", "--data", tmp_path, "--out", tmp_path / "run", "--config", cfg], f"c{k}.json", name, rng)
    toml = tmp_path / "c.toml"
    toml.write_text("[train]\nlr = nan\n")
    refused(["train", "--data", tmp_path, "--out", tmp_path / "run", "--config", toml], "c.toml", "train.lr")
    rmi = tmp_path / "rmi.json"
    rmi.write_text(json.dumps({"optim": {"betas": [0.5, 1.0]}}))
    refused(["train", "--method", "rmi", "--data", tmp_path, "--out", tmp_path / "run", "--config", rmi],
            "optim.betas[1]", "[0, 1)")
    assert not (tmp_path / "run").exists()  # refused before the run folder is made


def test_every_shipped_config_and_checkpoint_config_is_in_range():
    from keydance.baselines.rmi import build_rmi_config
    from keydance.checkpoint import load_checkpoint
    from keydance.model import build_config
    from keydance.model.registry import family_of
    from keydance.model.transformer import build_transformer_config

    files = sorted((REPO / "configs").rglob("*.json"))
    assert files
    for f in files:
        doc = json.loads(f.read_text())
        kind = doc.get("kind") or ("rmi" if "rmi" in f.name else "keydance")
        {"rmi": build_rmi_config, "transformer": build_transformer_config, "keydance": build_config}[kind]("cpu", str(f))
    for ck in (MELODY_CK, MELODY_CK.with_name("melody-paper-network.pt"), CYPRUS_CK):
        if ck.is_file():
            c = load_checkpoint(ck)
            family_of(c["config"]).config_from_dict(c["config"])


def test_range_messages():
    from keydance.settings import Range, check_range

    with pytest.raises(KeydanceError, match=r"^x must be a number in \[0, 1\], got nan$"):
        check_range("x", math.nan, 0, 1)
    with pytest.raises(KeydanceError, match=r"^n must be a whole number at least 1, got 0.5$"):
        check_range("n", 0.5, 1, integer=True)
    with pytest.raises(KeydanceError, match=r"^f: s must be a number above 0, got 0$"):
        check_range("s", 0, 0, lo_open=True, path="f")
    assert check_range("k", 3.0, 1, 5, integer=True) == 3
    assert Range(-1e5, 1e5).text == "in [-100000, 100000]" and Range(0, 1, hi_open=True).text == "in [0, 1)"


# ----------------------------------------------------------------------------- 7. train --out a file


def test_train_out_naming_an_existing_file_is_one_line(tmp_path):
    (tmp_path / "run.txt").write_text("mine")
    refused(["train", "--data", tmp_path, "--out", tmp_path / "run.txt"], "run.txt", "existing file")
    refused(["train", "--data", tmp_path, "--out", tmp_path / "run.txt" / "sub"], "run.txt", "file is in the way")
    assert (tmp_path / "run.txt").read_text() == "mine"


# ----------------------------------------------------------------------------- 8. device and threads


@pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="needs torch")
def test_device_and_threads_are_checked(tmp_path):
    import torch

    if not torch.cuda.is_available():
        refused(["train", "--data", tmp_path, "--out", tmp_path / "run", "--device", "cuda"], "--device cuda",
                "no CUDA")
        if CYPRUS_CK.is_file() and CLIP.is_file():
            refused(synth("--device", "cuda", out=tmp_path / "d.npz"), "--device cuda", "no CUDA")
    for n in ("-1", "100000", "1.5", "nan"):
        refused(["train", "--data", tmp_path, "--out", tmp_path / "run", "--threads", n], "--threads", "[0, 512]")
        refused(["synthesize", "--checkpoint", "x.pt", "--keyframes", "a@0", "b@1", "--lengths", "10", "--out",
                 tmp_path / "d.npz", "--threads", n], "--threads")
        refused(["demo", "--out", tmp_path / "demo", "--threads", n], "--threads")
    assert not (tmp_path / "run").exists() and not (tmp_path / "demo").exists()


# ----------------------------------------------------------------------------- 9. argument errors


def test_argument_errors_are_one_line_and_help_still_shows_usage(tmp_path):
    base = ["synthesize", "--checkpoint", "x.pt", "--keyframes", "a@0", "b@1", "--lengths", "10", "--out", "d.npz"]
    refused(base + ["--variants", "abc"], "synthesize", "--variants", "'abc'", "--help")
    refused(base + ["--variants", "0"], "--variants", "[1, 64]")
    refused(base[:-2], "required", "--out")
    refused(["average", "a.pt", "b.pt", "-o", "c.pt", "--weights", "x"], "--weights")
    refused(["train", "--data", "d", "--out", "r", "--max-steps", "ten"], "--max-steps")
    refused(["no-such-command"], "invalid choice")
    code, out, err = run(["synthesize", "--help"])
    assert code == 0 and out.startswith("usage: keydance synthesize") and "--velocity-scale" in out, err
    assert "(in [0, 100])" in out and "(in [0, 512])" in out  # the ranges, in the help text


# ----------------------------------------------------------------------------- 10. bone maps (pure Python)


def _bonemap():
    """blender/keydance_blender/bonemap.py, read without Blender (it needs no bpy)."""
    path = REPO / "blender" / "keydance_blender" / "bonemap.py"
    spec = importlib.util.spec_from_file_location("keydance_bonemap", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BONES = ["rig:Hips", "rig:Spine", "Head"]
JOINTS = ["Hips", "Spine", "Head", "LeftArm"]


def test_bone_map_layouts_encodings_and_names():
    bm = _bonemap()

    def parse(data: bytes, joints=JOINTS):
        return bm.parse_bone_map(data, "bones.toml", BONES, "Armature", joints)

    want = {"rig:Hips": "Hips", "rig:Spine": "Spine"}
    assert parse(b'Hips = "rig:Hips"\nSpine = "rig:Spine"\n') == want
    assert parse(b'[bones]\nHips = "rig:Hips"\nSpine = "rig:Spine"\n') == want
    assert parse(b'\xef\xbb\xbf# joint = bone\n[bones]\nHips = "rig:Hips"\nSpine = "rig:Spine"\n') == want
    assert parse(b'Hisp = "rig:Hips"\n', joints=None) == {"rig:Hips": "Hisp"}  # no skeleton to check against
    cases = {'Hips = "rig:H\xe9ps"\n'.encode("latin-1"): "not UTF-8 text",
             b'Spine = "rig:Spine"\n[bones]\nHips = "rig:Hips"\n': "at the top level (Spine) and under [bones]",
             b'Hisp = "rig:Hips"\n': "no joint named 'Hisp' (did you mean Hips?)",
             b'"Hips\\nJOINT x" = "rig:Hips"\n': "cannot be written into a BVH file",
             b'"Hi ps" = "rig:Hips"\n': "cannot be written into a BVH file",
             b'"Hips}" = "rig:Hips"\n': "cannot be written into a BVH file",
             b'"" = "rig:Hips"\n': "cannot be written into a BVH file",
             b'Hips = "Pelvis"\n': "armature 'Armature' has no bone named Pelvis",
             b'Hips = "rig:Hips"\nSpine = "rig:Hips"\n': "'rig:Hips' is mapped to more than one joint",
             b'Head = "rig:Hips"\n': "two bones would be named 'Head'",
             b"Hips = 3\n": "must be a bone name in quotes",
             b'Hips = "rig:Hips\n': "not TOML"}
    for data, message in cases.items():
        with pytest.raises(bm.FillError) as err:
            parse(data)
        assert str(err.value).startswith("bone map bones.toml: ") and message in str(err.value), str(err.value)
        assert "\n" not in str(err.value)


def test_checkpoint_info_names_the_joints_a_bone_map_may_use():
    from keydance.checkpoint import checkpoint_info

    if not CYPRUS_CK.is_file():
        pytest.skip("needs checkpoints/cyprus.pt")
    names = checkpoint_info(CYPRUS_CK)["joint_names"]
    assert names[0] == "Hips" and "LeftForeArm" in names and len(names) == 24


# ----------------------------------------------------------------------------- 12. average, convert, JSON


@needs_melody_ck
def test_average_and_slim_refuse_an_unrelated_existing_output(tmp_path):
    mine = tmp_path / "mine.pt"
    mine.write_bytes(b"my own file")
    refused(["average", MELODY_CK, MELODY_CK, "-o", mine], "mine.pt", "not an earlier average", "--force")
    refused(["slim", MELODY_CK, "-o", mine], "mine.pt", "not an earlier slim copy", "--force")
    assert mine.read_bytes() == b"my own file"
    if CYPRUS_CK.is_file():  # a trained checkpoint (no average) is the user's to keep
        (tmp_path / "trained.pt").write_bytes(CYPRUS_CK.read_bytes())
        refused(["average", MELODY_CK, MELODY_CK, "-o", tmp_path / "trained.pt"], "not an earlier average")
    assert run(["average", MELODY_CK, MELODY_CK, "-o", tmp_path / "avg.pt"])[0] == 0
    refused(["slim", MELODY_CK, "-o", tmp_path / "avg.pt"], "not an earlier slim copy")
    assert run(["slim", MELODY_CK, "-o", tmp_path / "slim.pt"])[0] == 0
    assert run(["slim", MELODY_CK, "-o", tmp_path / "slim.pt"])[0] == 0
    assert run(["average", MELODY_CK, MELODY_CK, "-o", tmp_path / "avg.pt", "--weights", "0.3", "0.7"])[0] == 0
    assert run(["average", MELODY_CK, MELODY_CK, "-o", mine, "--force"])[0] == 0
    assert mine.read_bytes() != b"my own file"


@needs_data
def test_convert_refuses_an_unrelated_existing_output(tmp_path):
    mocap = tmp_path / "mocap.bvh"
    mocap.write_bytes(CLIP.read_bytes())  # someone's BVH, not in keydance's writer's layout
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": true}')
    before = state(tmp_path)
    refused(["convert", MELODY / "DANCE_C_2", "-o", mocap], "mocap.bvh", "--force")
    refused(["convert", CLIP, "-o", notes], "notes.json", "--force")
    assert state(tmp_path) == before
    for out in ("a.bvh", "a.npz", "a.json"):  # what keydance wrote is replaced on a rerun
        for _ in range(2):
            code, _, err = run(["convert", CLIP, "-o", tmp_path / out])
            assert code == 0, err
    from keydance.cli.app import build_parser

    convert = build_parser()._subparsers._group_actions[0].choices["convert"]
    if not any("--force" in a.option_strings for a in convert._actions):
        pytest.skip("convert has no --force yet (keydance/cli/data.py)")
    assert run(["convert", CLIP, "-o", mocap, "--force"])[0] == 0
    assert mocap.read_bytes() != CLIP.read_bytes()


@needs_data
def test_convert_reads_its_own_json(tmp_path):
    from keydance.io import load_motion

    for src, name in ((CLIP, "cyprus"), (MELODY / "DANCE_C_2", "melody")):
        js, back = tmp_path / f"{name}.json", tmp_path / f"{name}.npz"
        assert run(["convert", src, "-o", js])[0] == 0
        code, _, err = run(["convert", js, "-o", back])
        assert code == 0, err
        a, b = load_motion(src), load_motion(back)
        assert b.skeleton is not None and b.skeleton.name == name
        assert np.abs(a.positions - b.positions).max() < 1e-4 and a.joints == b.joints
        assert run(["convert", back, "-o", tmp_path / f"{name}-2.json"])[0] == 0  # .npz of a points skeleton too
    bad = tmp_path / "bad.json"
    for doc, words in (('{"fps": 30, "joints": ["a"], "parents": [-1], "positions": [[[0, 0, NaN]]]}', "finite"),
                       ('{"fps": 30, "joints": ["a"], "parents": [-1], "positions": [[1, 2]]}', "do not agree"),
                       ('{"fps": 30, "joints": ["a"], "parents": [-1]}', "missing key 'positions'"),
                       ('{"fps": 30, "joints": ["a", "b"], "parents": [1, 0], "positions": [[[0,0,0],[0,0,0]]]}',
                        "one tree")):
        bad.write_text(doc)
        refused(["convert", bad, "-o", tmp_path / "bad.npz"], "bad.json", words)


# ----------------------------------------------------------------------------- the property test


EXTREMES = [math.nan, math.inf, -math.inf, 0.0, -0.0, -1.0, 1e300, -1e300, 1e-300, 2.0**63, 1e30]
#: values near the ranges' edges and ordinary ones, so that runs also succeed
ORDINARY = [0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 30.0, 64.0, 65.0, 100.0, 101.0, 400.0, 401.0, 512.0,
            513.0, 1000.0, 1001.0, 1e5]


def _text(v: float, integer: bool) -> str:
    """The flag text a user might type for ``v``: an integer's digits where it is one."""
    if integer and math.isfinite(v) and v == int(v):
        return str(int(v))
    return repr(v)


def _finite_file(path: Path) -> bool:
    """The output of a successful run holds finite numbers only."""
    if path.suffix == ".npz":
        with np.load(path) as z:
            return all(np.isfinite(z[k]).all() for k in z.files if z[k].dtype.kind == "f")
    if path.suffix == ".pt":
        from keydance.checkpoint import load_checkpoint

        return all(bool(v.isfinite().all()) for v in load_checkpoint(path)["model"].values() if v.is_floating_point())
    return True


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    """Three 40-frame Cyprus clips, and a keydance JSON of one, for prepare and convert."""
    if not CYPRUS_23.is_dir():
        pytest.skip("needs the Cyprus data")
    from keydance.io import load_motion, save_motion

    folder = tmp_path_factory.mktemp("small")
    (folder / "clips").mkdir()
    for name in ("Andria_Afraid_v1", "Sophie_Sad", "Theodora_Pleased"):
        lines = (CYPRUS_23 / f"{name}.bvh").read_text().splitlines()
        m = lines.index("MOTION")
        (folder / "clips" / f"{name}.bvh").write_text(
            "\n".join(lines[:m + 1] + ["Frames: 40", lines[m + 2]] + lines[m + 3:m + 43]) + "\n")
    save_motion(load_motion(folder / "clips" / "Sophie_Sad.bvh"), folder / "clip.json")
    return folder


def _cases(small: Path, out: Path):
    """command -> (flag, integer?, argv for value text v); every numeric flag of the five commands."""
    def synthesize(flag, fmt=lambda v: v, integer=False):
        return flag, integer, lambda v: synth(flag, fmt(v), out=out / "d.npz")

    def train(flag, integer=False):
        # data that is no cache and has no clips: a run that passes the flag's check stops there,
        # before any training step
        return flag, integer, lambda v: ["train", "--data", out / "no-data", "--out", out / "run", "--quiet",
                                         flag, v]

    def prepare(flag, integer=False):
        return flag, integer, lambda v: ["prepare", small / "clips", "-o", out / "cache", "--quiet", flag, v]

    def convert_json(field):
        def argv(v):
            doc = json.loads((small / "clip.json").read_text())
            if field == "fps":
                doc["fps"] = float(v)
            else:
                doc["positions"][3][2][1] = float(v)
            (out / "in.json").write_text(json.dumps(doc))  # NaN and Infinity as Python writes them
            return ["convert", out / "in.json", "-o", out / "c.npz"]
        return f"JSON {field}", False, argv

    return {
        "synthesize": [synthesize("--velocity-scale"), synthesize("--variants", integer=True),
                       synthesize("--seed", integer=True), synthesize("--threads", integer=True),
                       synthesize("--part-scale", lambda v: f"trunk={v}"),
                       synthesize("--part-factors", lambda v: f"left_leg={v}"),
                       synthesize("--trajectory", lambda v: f"arc:{v}"),
                       synthesize("--trajectory", lambda v: f"spline+jump:{v}"),
                       ("--lengths", True, lambda v: ["synthesize", "--checkpoint", CYPRUS_CK, "--keyframes",
                                                      f"{CLIP}@0", f"{CLIP}@10", "--lengths", v, "--out",
                                                      out / "d.npz"])],
        "train": [train("--max-steps", True), train("--max-minutes"), train("--seed", True),
                  train("--threads", True)],
        "prepare": [prepare("--test-fraction"), prepare("--val-fraction"), prepare("--seed", True),
                    prepare("--overlap-threshold"), prepare("--min-run", True), prepare("--margin", True),
                    prepare("--min-piece", True), prepare("--split-candidates", True)],
        "average": [("--weights", False, lambda v: ["average", MELODY_CK, MELODY_CK, "-o", out / "a.pt",
                                                    "--weights", v, repr(1 - float(v))])],
        "convert": [convert_json("fps"), convert_json("positions")],
    }


def _written(out: Path) -> list[Path]:
    """The outputs of the runs: dances, the converted file, the average (not a prepared cache's
    internals, nor a run folder's logs)."""
    return [p for p in out.iterdir() if p.is_file() and p.suffix in (".npz", ".pt")]


@needs_cyprus
@needs_melody_ck
@pytest.mark.parametrize("command", ["synthesize", "train", "prepare", "average", "convert"])
def test_extreme_values_in_every_numeric_flag(small_data, tmp_path_factory, command):
    """Every numeric flag of the command, fed NaN, +-inf, 0, negative, huge and tiny values
    (hypothesis picks the flag and the value): the run succeeds and writes finite numbers only,
    or exits 2 with one stderr line. prepare's ranges are checked in keydance/cli/data.py."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    probe = tmp_path_factory.mktemp(f"extreme-{command}")
    cases = _cases(small_data, probe)[command]
    value = st.one_of(st.sampled_from(EXTREMES), st.sampled_from(ORDINARY), st.integers(-3, 40).map(float),
                      st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**70, 2**70).map(float))

    @settings(max_examples={"synthesize": 30, "average": 12}.get(command, 20), deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(case=st.sampled_from(cases), v=value, as_int=st.booleans())
    def check(case, v, as_int):
        flag, integer, argv = case
        for p in _written(probe):
            p.unlink()
        text = _text(v, integer and as_int)
        code, _, err = run(argv(text))
        seen.setdefault(code, []).append(f"{flag} {text}")
        lines = err.strip().splitlines()
        if code == 0:
            bad = [p for p in _written(probe) if not _finite_file(p)]
            assert not bad, f"{flag} {text}: non-finite output {bad}"
        else:
            assert code == 2, f"{flag} {text}: exit {code}: {err}"
            assert len(lines) == 1 and lines[0].startswith("keydance: error: "), f"{flag} {text}: {err}"
            assert "Traceback" not in err

    seen: dict[int, list[str]] = {}
    check()
    # train never gets as far as a step (no data); the others must have run with some values too
    assert 2 in seen and (0 in seen or command == "train"), seen


@needs_data
def test_rigid_bones_on_a_bvh_input_is_refused(tmp_path):
    src = CYPRUS_23 / "Andria_Afraid_v1.bvh"
    r = run_cli("convert", src, "-o", tmp_path / "out.bvh", "--rigid-bones")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--rigid-bones" in r.stderr
    assert not (tmp_path / "out.bvh").exists()
