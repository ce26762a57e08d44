"""The panel's root path and speeds: "keydance predicts the path" (the default) and "follow my root
keys", the five speed sliders, the `keydance synthesize` command line each makes, and a real fill
per option with a checkpoint that predicts the path (on a melody rig, joint for joint, and on a
Mixamo armature, through joint positions) and with one that cannot. And the shipped models found
by asking the keydance executable (`keydance models --json`), wherever it is installed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

try:
    import bpy
except ImportError:  # the main venv: conftest.py marks every test here skipped
    bpy = None

from .test_addon import (CLIP, CYPRUS_CK, KEYDANCE, KEYS, MELODY_CLIP, REPO, _check_fill, _cli_reference,
                         _fill_module, _heads, _import_clip, _keydance, _settings, _snapshot, addon)  # noqa: F401

CHECKPOINTS = REPO / "checkpoints"
pytestmark = pytest.mark.usefixtures("addon")  # test_addon's: the add-on registered, its executable set


def _prefs(models_folder: str = ""):
    prefs = bpy.context.preferences.addons["keydance_blender"].preferences
    prefs.executable, prefs.models_folder = str(KEYDANCE), models_folder
    return prefs


@pytest.fixture
def commands(monkeypatch):
    """Every `keydance synthesize` command line the add-on runs, as it runs it."""
    fill = _fill_module()
    made, build = [], fill.synthesize_command

    def record(*args, **kwargs):
        made.append(build(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(fill, "synthesize_command", record)
    return made


def _value(cmd: list[str], flag: str):
    return cmd[cmd.index(flag) + 1] if flag in cmd else None


def _keyframes(cmd: list[str]) -> list[str]:
    i = cmd.index("--keyframes") + 1
    return cmd[i:cmd.index("--lengths")]


def test_command_lines(tmp_path):
    """Predict: no --trajectory, and no speed option while every slider is at 1.0 (the model
    chooses); follow: the panel's trajectory. A slider off 1.0 is --part-scale (or
    --velocity-scale); all keys go in one request."""
    fill = _fill_module()
    req = fill.Request(executable="keydance", checkpoint=str(CYPRUS_CK))
    assert req.path == "predict"  # the panel's default
    keys = ["a.bvh@0", "b.bvh@1", "c.bvh@1"]
    predict = fill.synthesize_command(req, keys, [60, 100], "out.bvh", predict=True)
    assert predict[:4] == ["keydance", "synthesize", "--checkpoint", str(CYPRUS_CK)]
    assert _keyframes(predict) == keys and _value(predict, "--lengths") == "60" and "100" in predict
    for flag in ("--trajectory", "--velocity-scale", "--part-scale", "--part-factors", "--velocity-curve"):
        assert flag not in predict, flag
    follow = fill.synthesize_command(req, keys, [60, 100], "out.bvh", predict=False)
    assert _value(follow, "--trajectory") == "clip" and "--part-scale" not in follow
    req.trajectory, req.jump_height = "jump", 25.0
    assert _value(fill.synthesize_command(req, keys, [60, 100], "o.bvh"), "--trajectory") == "spline+jump:25"
    req.part_scales = dict(zip(fill.PARTS, (1.0, 1.5, 1.0, 1.0, 0.75)))
    req.velocity_scale = 1.2
    for predicted in (True, False):
        cmd = fill.synthesize_command(req, keys, [60, 100], "o.bvh", predict=predicted)
        assert _value(cmd, "--part-scale") == "left_arm=1.5,right_leg=0.75"
        assert _value(cmd, "--velocity-scale") == "1.2"

    # One file per key: the first key alone, every other with the frame before it.
    bvh = tmp_path / "keys.bvh"
    fill.export_y_up(bpy.context, _import_clip(), str(bvh), KEYS[0], KEYS[-1], 1.0)
    args = fill.split_bvh(str(bvh), list(KEYS))
    assert args == [f"{tmp_path / 'keys'}-k0.bvh@0", f"{tmp_path / 'keys'}-k1.bvh@1", f"{tmp_path / 'keys'}-k2.bvh@1"]
    rows = [ln for ln in bvh.read_text().split("MOTION")[1].splitlines()[3:] if ln.strip()]
    for arg, take in zip(args, ([0], [59, 60], [159, 160])):
        text = Path(arg.rpartition("@")[0]).read_text()
        assert text.split("MOTION")[0] == bvh.read_text().split("MOTION")[0]  # the same hierarchy
        motion = text.split("MOTION")[1].splitlines()
        assert motion[1] == f"Frames: {len(take)}" and [ln for ln in motion[3:] if ln.strip()] == [rows[r] for r in take]


def test_models_come_from_the_executable(tmp_path):
    """An empty Models folder: the add-on asks `keydance models --json`, which names the folder
    beside the installed package, wherever the executable is (here a wrapper in another folder,
    where a path guessed from the executable would miss). A keydance without the command is
    one line naming the way out; with a Models folder set, its files are used by name."""
    from keydance_blender import choose, models, panel

    models.forget()
    listing = choose.shipped_listing(str(KEYDANCE), "")
    assert not listing.error and Path(listing.folder) == CHECKPOINTS
    names = {m["name"] for m in listing.models}
    assert {"melody.pt", "cyprus.pt"} <= names and names == {p.name for p in CHECKPOINTS.glob("*.pt")}
    for m in listing.models:
        assert isinstance(m["predicts_path"], bool) and m["skeleton"] in ("melody", "cyprus"), m

    elsewhere = tmp_path / "other-env" / "bin"
    elsewhere.mkdir(parents=True)
    wrapper = elsewhere / "keydance"
    wrapper.write_text(f'#!/bin/sh\nexec "{KEYDANCE}" "$@"\n')
    wrapper.chmod(0o755)
    assert Path(choose.shipped_listing(str(wrapper), "").folder) == CHECKPOINTS

    # The panel does not wait for keydance: first it says it is asking, then it names the model.
    obj = _import_clip()
    s = _settings(checkpoint="")
    s.path = 'predict'
    prefs = _prefs()
    prefs.executable = str(wrapper)
    models.forget()
    assert panel.rig_report(obj, s, prefs) == [('TIME', "Asking keydance where its shipped models are ...")]
    lines = [text for _, text in panel.rig_report(obj, s, prefs, wait=True)]
    assert lines[0].startswith("Model: cyprus.pt, joint for joint"), lines
    cyprus = next(m for m in listing.models if m["name"] == "cyprus.pt")
    assert next(t for t in lines if t.startswith("Path:")) == (
        "Path: predicted by cyprus.pt" if cyprus["predicts_path"]
        else "Path: cyprus.pt cannot predict the path; the fill follows your root keys")

    old = elsewhere / "old-keydance"
    old.write_text("#!/bin/sh\necho \"keydance: error: argument command: invalid choice: 'models' "
                   "(choose from 'convert', 'synthesize')\" >&2\nexit 2\n")
    old.chmod(0o755)
    prefs.executable = str(old)
    choice, _, why = choose.auto_choice(obj, choose.shipped_listing(str(old), ""), {})
    assert choice is None and "has no 'models' command" in why and "Models folder" in why
    choice, _, _ = choose.auto_choice(obj, choose.shipped_listing(str(old), str(CHECKPOINTS)), {})
    assert Path(choice.checkpoint) == CYPRUS_CK and choice.predicts_path is None
    before = _snapshot(obj)
    with pytest.raises(RuntimeError, match="has no 'models' command"):
        bpy.ops.keydance.fill_between_keys()
    assert _snapshot(obj) == before
    _prefs()


def _root(obj) -> int:
    return [pb.name for pb in obj.pose.bones].index(next(b.name for b in obj.data.bones if b.parent is None))


def _predicted_reference(obj, tmp_path, checkpoint, extra=()) -> dict:
    """The CLI on the files a predicted-path fill sends: one per key, no --trajectory; its .bvh
    read back by keydance (a points rig's dance, as the add-on imports it)."""
    fill = _fill_module()
    bvh = tmp_path / "ref.bvh"
    fill.export_y_up(bpy.context, obj, str(bvh), KEYS[0], KEYS[-1], 1.0)
    out, back = tmp_path / "ref-out.bvh", tmp_path / "ref-back.npz"
    _keydance("synthesize", "--checkpoint", checkpoint, "--keyframes", *fill.split_bvh(str(bvh), list(KEYS)),
              "--lengths", "60", "100", *extra, "--out", out)
    _keydance("convert", out, "-o", back)
    with np.load(back) as z:
        return {"joints": z["joints"].tolist(), "positions": z["positions"]}


def test_predict_and_follow_on_a_melody_rig(tmp_path, controls_ck, commands):
    """A melody rig filled with a checkpoint that predicts the path: "keydance predicts the path"
    sends one file per key and no --trajectory, and the root leaves the path Blender interpolates;
    "follow my root keys" keeps that path; the speed sliders are --part-scale. Each fill is the
    CLI's on the same request."""
    from keydance_blender import models, panel

    clip = tmp_path / "melody.bvh"
    _keydance("convert", MELODY_CLIP, "-o", clip)
    frames = range(KEYS[0], KEYS[-1] + 1)
    inner = slice(1, -1)
    roots = {}
    for path, scales in (("predict", (1.0,) * 5), ("follow", (1.0,) * 5), ("predict", (1.0, 1.5, 1.0, 1.0, 0.75))):
        obj = _import_clip(clip=clip)
        s = _settings(checkpoint=controls_ck)
        s.path, s.part_scales = path, scales
        before = _heads(obj, frames)
        if path == "predict" and scales[1] == 1.0:
            models.forget()
            lines = [text for _, text in panel.rig_report(obj, s, _prefs(), wait=True)]
            assert "Path: predicted by controls.pt" in lines, lines
        speeds = () if scales[1] == 1.0 else ("--part-scale", "left_arm=1.5,right_leg=0.75")
        ref = (_predicted_reference(obj, tmp_path, controls_ck, speeds) if path == "predict"
               else _cli_reference(obj, tmp_path, controls_ck, extra=("--trajectory", "clip"), bvh_out=True))
        assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
        cmd = commands[-1]
        if path == "predict":
            assert "--trajectory" not in cmd and [k.rpartition("@")[0][-7:] for k in _keyframes(cmd)] == [
                "-k0.bvh", "-k1.bvh", "-k2.bvh"]
        else:
            assert _value(cmd, "--trajectory") == "clip" and len({k.rpartition("@")[0] for k in _keyframes(cmd)}) == 1
        assert _value(cmd, "--part-scale") == (speeds[1] if speeds else None)
        line = _check_fill(obj, ref, before)
        after = _heads(obj, frames)
        r = _root(obj)
        roots[path, scales] = after[:, r]
        off_path = np.linalg.norm(after[inner, r] - before[inner, r], axis=-1).mean()
        print(f"{path} {scales}: {line}; root {off_path:.3f} cm from Blender's path (mean)")
        if path == "follow":  # the root on the path Blender interpolates through the root keys
            assert off_path < 0.05, off_path
        else:  # the model's own path, through the keyed roots
            assert off_path > 5.0, off_path
            assert np.abs(after[[0, 60, 160], r] - before[[0, 60, 160], r]).max() < 0.1
    faster = np.linalg.norm(roots["predict", (1.0, 1.5, 1.0, 1.0, 0.75)] - roots["predict", (1.0,) * 5], axis=-1)
    print(f"sliders: the root moved {faster[inner].mean():.2f} cm (mean)")
    assert faster[inner].mean() > 1.0  # the sliders changed the fill


def test_predict_through_joint_positions(controls_ck, commands):
    """A Mixamo armature with the path-predicting checkpoint: one .npz per key, no --trajectory;
    the hips take another path than with "follow my root keys", the keys stay as they were."""
    from . import rigs

    hips = {}
    for path in ("predict", "follow"):
        obj, _ = rigs.production_rig(str(CLIP), KEYS, "mixamo")
        s = _settings(checkpoint=controls_ck)
        s.path = path
        _prefs()
        frames = list(range(KEYS[0], KEYS[-1] + 1))
        before = _heads(obj, frames)
        assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
        cmd = commands[-1]
        assert ("--trajectory" in cmd) == (path == "follow")
        assert all(k.rpartition("@")[0].endswith(f"-k{i}.npz") for i, k in enumerate(_keyframes(cmd))) == (
            path == "predict")
        after = _heads(obj, frames)
        rows = [f - KEYS[0] for f in KEYS]
        assert np.abs(after[rows] - before[rows]).max() < 1e-3
        hips[path] = after[:, [pb.name for pb in obj.pose.bones].index("mixamorig:Hips")]
    apart = np.linalg.norm(hips["predict"] - hips["follow"], axis=-1)
    print(f"mixamo: hips {apart.mean():.2f} cm apart between predict and follow (mean)")
    assert apart[[0, 60, 160]].max() < 1e-3 and apart.mean() > 2.0, apart.mean()


def test_predict_with_a_model_that_cannot(tmp_path, commands):
    """cyprus.pt needs a root path: "keydance predicts the path" says so in the panel and fills as
    "follow my root keys" does (the path through the root keys), the CLI's --trajectory clip."""
    from keydance_blender import models, panel

    obj = _import_clip()
    s = _settings()
    s.path = 'predict'
    models.forget()
    listing = models.query(str(KEYDANCE), [str(CYPRUS_CK)])
    if listing.models[0]["predicts_path"]:
        pytest.skip("this cyprus.pt predicts the path")
    lines = [text for _, text in panel.rig_report(obj, s, _prefs(), wait=True)]
    assert lines[0] == "Path: cyprus.pt cannot predict the path; the fill follows your root keys", lines
    before = _heads(obj, range(KEYS[0], KEYS[-1] + 1))
    ref = _cli_reference(obj, tmp_path, extra=("--trajectory", "clip"))
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    assert _value(commands[-1], "--trajectory") == "clip"
    print("cannot predict:", _check_fill(obj, ref, before))


def test_imports_point_one_way():
    """The add-on's modules import each other without a cycle (at module level or inside functions)."""
    import ast

    folder = REPO / "blender" / "keydance_blender"
    names = {p.stem for p in folder.glob("*.py")}
    graph = {}
    for p in folder.glob("*.py"):
        edges = set()
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                edges |= {node.module} if node.module else {a.name for a in node.names}
        graph[p.stem] = (edges & names) - {p.stem}
    graph.pop("__init__")  # the package registers its modules; none imports it

    def reach(start):
        seen, todo = set(), list(graph[start])
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo += graph.get(m, ())
        return seen

    assert not [m for m in graph if m in reach(m)], graph
    assert "fill" not in reach("choose") and "keys" in graph["choose"] and "keys" in graph["fill"]
