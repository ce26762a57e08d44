"""The Blender add-on end to end: a Cyprus clip imported with Blender's importer, three keys kept,
"Fill between keys" run headless with the shipped cyprus checkpoint, compared with the keydance
CLI on the same request and with Blender's own interpolation."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import bpy
except ImportError:  # the main venv: conftest.py marks every test here skipped
    bpy = None

REPO = Path(__file__).resolve().parents[2]
ADDON_PARENT = REPO / "blender"
KEYDANCE = REPO / ".venv" / "bin" / "keydance"
CYPRUS_CK = REPO / "checkpoints" / "cyprus.pt"
MELODY_CK = REPO / "checkpoints" / "melody.pt"
CLIP = REPO.parent / "shared" / "data" / "cyprus" / "authors-23joint" / "Andria_Afraid_v1.bvh"
MELODY_CLIP = REPO.parent / "shared" / "data" / "melody" / "DANCE_C_2"

KEYS = (1, 61, 161)  # 60 and 100 frames apart


@pytest.fixture(scope="module")
def addon():
    """The add-on, registered in a bare Blender instance, its executable set to the project's keydance."""
    import addon_utils

    if not KEYDANCE.is_file():
        pytest.skip(f"keydance executable not found at {KEYDANCE} (run `make install`)")
    if not CLIP.is_file():
        pytest.skip(f"motion data not found at {CLIP}")
    sys.path.insert(0, str(ADDON_PARENT))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    mod = addon_utils.enable("keydance_blender", default_set=True, handle_error=None)
    assert mod is not None, "the add-on did not register"
    bpy.context.preferences.addons["keydance_blender"].preferences.executable = str(KEYDANCE)
    yield mod
    addon_utils.disable("keydance_blender")
    sys.path.remove(str(ADDON_PARENT))


def _fill_module():
    from keydance_blender import fill

    return fill


def _import_clip(keys=KEYS, clip=CLIP):
    """A BVH (Andria_Afraid_v1) through Blender's importer, every F-curve cut down to keys on
    ``keys`` (``rigs.import_clip``), in a scene of frames 1 to 250."""
    from . import rigs

    obj = rigs.import_clip(str(clip), keys)
    bpy.context.scene.frame_end = 250
    return obj


def _heads(obj, frames) -> np.ndarray:
    """(F, J, 3) armature-space joint positions (bone heads), Blender units = cm here."""
    scene = bpy.context.scene
    out = []
    for f in frames:
        scene.frame_set(f)
        out.append([list(pb.head) for pb in obj.pose.bones])
    return np.array(out)


def _snapshot(obj):
    """Every key of the object's action: {(path, index): [(frame, value), ...]}."""
    return {(fc.data_path, fc.array_index): [tuple(kp.co) for kp in fc.keyframe_points]
            for fc in _fill_module().action_fcurves(obj)}


def _settings(checkpoint=CYPRUS_CK):
    s = bpy.context.scene.keydance
    s.checkpoint = str(checkpoint)
    s.path = 'follow'  # the CLI references below give --trajectory clip
    s.trajectory = 'clip'
    s.velocity_scale = 1.0
    s.foot_lock = False
    s.variants = 1
    s.scale_to_cm = 1.0
    s.part_scales = (1.0,) * 5
    s.bone_map = ""
    return s


def _keydance(*args, timeout=600):
    cli = subprocess.run([str(KEYDANCE), *map(str, args)], check=False, capture_output=True, text=True,
                         timeout=timeout)
    assert cli.returncode == 0, cli.stderr
    return cli


def _cli_reference(obj, tmp_path, checkpoint=CYPRUS_CK, extra=(), bvh_out=False) -> dict:
    """The request through the CLI on the file the add-on exports (before any renaming): keydance's
    positions (joints, (T, J, 3) cm). With bvh_out, its .bvh output read back by keydance (a points
    skeleton's dance on its rig, which is what the add-on imports) instead of its positions."""
    bvh = tmp_path / "keys.bvh"
    _fill_module().export_y_up(bpy.context, obj, str(bvh), KEYS[0], KEYS[-1], 1.0)
    out = tmp_path / ("cli.bvh" if bvh_out else "cli.npz")
    _keydance("synthesize", "--checkpoint", checkpoint, "--keyframes", *[f"{bvh}@{k - KEYS[0]}" for k in KEYS],
              "--lengths", "60", "100", "--velocity-scale", "1.0", *extra, "--out", out)
    if bvh_out:
        _keydance("convert", out, "-o", tmp_path / "cli-back.npz")
        out = tmp_path / "cli-back.npz"
    with np.load(out) as z:
        return {"joints": z["joints"].tolist(), "positions": z["positions"]}


def _check_fill(obj, ref: dict, before: np.ndarray, names: dict | None = None, cli_bound: float = 1.0) -> str:
    """After a fill of KEYS: the user's keys unchanged, a key on every frame between, the poses
    keydance's (ref; armature bone names[joint] for each of its joints) and not Blender's
    interpolation (before). Returns the measured numbers in a line."""
    fill = _fill_module()
    frames = list(range(KEYS[0], KEYS[-1] + 1))
    after = _heads(obj, frames)

    # The user's keys: the same poses, and the same keys.
    key_rows = [f - KEYS[0] for f in KEYS]
    key_err = np.linalg.norm(after[key_rows] - before[key_rows], axis=-1)
    assert key_err.max() < 0.1, key_err.max()

    # A key on every frame between (every rotation channel of every bone).
    for fc in fill.action_fcurves(obj):
        keyed = {round(kp.co.x) for kp in fc.keyframe_points}
        assert set(frames) <= keyed, fc.data_path

    # The CLI's poses, in keydance's world (Y up): armature space turned by the add-on's matrix.
    m = np.array(fill.y_up_matrix())[:3, :3]
    bones = [pb.name for pb in obj.pose.bones]
    order = [bones.index((names or {}).get(j, j)) for j in ref["joints"]]
    world = after[:, order] @ m.T
    assert world.shape == ref["positions"].shape
    per_joint = np.linalg.norm(world - ref["positions"], axis=-1)
    inner = slice(1, -1)
    assert per_joint[inner].mean() < cli_bound, per_joint[inner].mean()

    # The model ran: far from Blender's interpolation of the same keys.
    moved = np.linalg.norm(after - before, axis=-1)
    assert moved.mean() > 5.0, moved.mean()
    return (f"keys {key_err.max():.4f} cm max; add-on vs CLI {per_joint[inner].mean():.4f} cm mean, "
            f"{per_joint.max():.4f} max; vs Blender interpolation {moved.mean():.2f} cm mean")


def test_fill_between_keys_matches_the_cli(addon, tmp_path):
    obj = _import_clip()
    _settings()
    frames = list(range(KEYS[0], KEYS[-1] + 1))
    before = _heads(obj, frames)  # Blender's own interpolation of the three keys
    ref = _cli_reference(obj, tmp_path, extra=("--trajectory", "clip"))

    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    assert bpy.context.view_layer.objects.active == obj
    print(_check_fill(obj, ref, before))


def test_undo_restores_the_action(addon):
    """Blender's undo after a fill gives the action back as it was (keys and values)."""
    obj = _import_clip(keys=(1, 41, 81))
    _settings()
    name, before = obj.name, _snapshot(obj)
    bpy.ops.ed.undo_push(message="before keydance")
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    # In Blender's UI an operator with bl_options UNDO pushes its undo step when it finishes;
    # called from Python in background mode it does not, so the test pushes it.
    from keydance_blender import KEYDANCE_OT_fill

    assert 'UNDO' in KEYDANCE_OT_fill.bl_options
    bpy.ops.ed.undo_push(message="Fill between keys")
    filled = _snapshot(bpy.data.objects[name])
    assert filled != before and len(next(iter(filled.values()))) == 81
    bpy.ops.ed.undo()
    assert _snapshot(bpy.data.objects[name]) == before  # undo reloads the data: look the object up again


def test_melody_through_its_bvh_rig(addon, tmp_path):
    """A melody clip (a points skeleton) as `keydance convert` writes it on its BVH rig, filled with
    the shipped melody checkpoint: the add-on's poses are the CLI's .bvh output."""
    clip = tmp_path / "melody.bvh"
    _keydance("convert", MELODY_CLIP, "-o", clip)
    obj = _import_clip(clip=clip)
    _settings(checkpoint=MELODY_CK)
    before = _heads(obj, range(KEYS[0], KEYS[-1] + 1))
    ref = _cli_reference(obj, tmp_path, MELODY_CK, extra=("--trajectory", "clip"), bvh_out=True)
    assert len(ref["joints"]) == 30 and len(obj.pose.bones) == 30  # 21 markers + 9 branch joints
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    print("melody:", _check_fill(obj, ref, before))


def _rename_bones(obj, prefix: str) -> dict:
    """Rename every bone (Blender renames the action's paths with it); {old: new}."""
    names = {b.name: prefix + b.name for b in obj.data.bones}
    for b in list(obj.data.bones):
        b.name = names[b.name]
    return names


def test_bone_map_fills_a_renamed_armature(addon, tmp_path):
    """The cyprus armature with every bone renamed, and a TOML of checkpoint joint = "bone" pairs:
    the same fill as the armature with keydance's names. Without the map keydance names the
    missing joints and the add-on points to the map."""
    obj = _import_clip()
    s = _settings()
    before = _heads(obj, range(KEYS[0], KEYS[-1] + 1))
    ref = _cli_reference(obj, tmp_path, extra=("--trajectory", "clip"))
    names = _rename_bones(obj, "rig:")
    _cancelled_unchanged("missing joint.*bone map")
    mapping = tmp_path / "bones.toml"
    mapping.write_text("# keydance joint = armature bone\n[bones]\n"
                       + "".join(f'{ours} = "{theirs}"\n' for ours, theirs in names.items()))
    s.bone_map = str(mapping)
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    assert all(b.name.startswith("rig:") for b in obj.data.bones)  # the user's names stay
    print("renamed:", _check_fill(obj, ref, before, names=names))


def test_bad_bone_maps(addon, tmp_path):
    obj = _import_clip()
    s = _settings()
    cases = {"no-such-bone.toml": ('Hips = "Pelvis"\n', "has no bone named Pelvis"),
             "not-toml.toml": ("Hips = Pelvis\n", "not TOML"),
             "twice.toml": ('Hips = "Spine"\nChest = "Spine"\n', "'Spine' is mapped to more than one"),
             "clash.toml": ('Hips = "Spine"\n', "two bones would be named 'Hips'"),
             "number.toml": ("Hips = 3\n", "must be a bone name in quotes")}
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        s.bone_map = str(tmp_path / name)
        _cancelled_unchanged(message)
        with pytest.raises(_fill_module().FillError, match=message):
            _fill_module().load_bone_map(s.bone_map, obj)
    s.bone_map = str(tmp_path / "missing.toml")
    _cancelled_unchanged("bone map .*missing.toml")


def test_bone_map_encodings_layouts_and_joint_names(addon, tmp_path):
    """Issue 42: a map that is not UTF-8 is one status-bar line (not a UnicodeDecodeError out of
    the operator); top-level pairs beside a [bones] table are refused, not dropped; a joint the
    checkpoint's skeleton lacks (a typo) and a joint name that would break a BVH line are refused;
    a UTF-8 file with a byte-order mark reads as any other."""
    obj = _import_clip()
    s = _settings()
    cases = {"latin1.toml": ('Hips = "H\u00e9ps"\n'.encode("latin-1"), "not UTF-8"),
             "mixed.toml": (b'Spine = "Spine"\n[bones]\nHips = "Hips"\n', "top level .* and under \\[bones\\]"),
             "typo.toml": (b'Hisp = "Hips"\n', "no joint named 'Hisp' \\(did you mean Hips\\?\\)"),
             "newline.toml": (b'"Hips\\nJOINT x" = "Hips"\n', "cannot be written into a BVH file"),
             "brace.toml": (b'"Hi{ps" = "Hips"\n', "cannot be written into a BVH file")}
    for name, (data, message) in cases.items():
        (tmp_path / name).write_bytes(data)
        s.bone_map = str(tmp_path / name)
        _cancelled_unchanged(message)
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf# keydance joint = armature bone\n[bones]\nHips = \"Hips\"\n")
    assert _fill_module().load_bone_map(str(bom), obj) == {"Hips": "Hips"}


def test_jump_and_part_scales_reach_keydance(addon, tmp_path):
    """The panel's jump trajectory and part scales are keydance's --trajectory and --part-scale."""
    obj = _import_clip()
    s = _settings()
    s.trajectory, s.jump_height = 'jump', 40.0
    s.part_scales = (1.0, 1.5, 1.0, 1.0, 0.75)
    before = _heads(obj, range(KEYS[0], KEYS[-1] + 1))
    ref = _cli_reference(obj, tmp_path, extra=("--trajectory", "spline+jump:40",
                                               "--part-scale", "left_arm=1.5,right_leg=0.75"))
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    print("jump:", _check_fill(obj, ref, before))
    req = _fill_module().Request(executable="", checkpoint="", trajectory="arc", arc_radius=-120)
    assert req.trajectory_spec() == "arc:-120" and req.part_scale_spec() == ""


def _cancelled_unchanged(message: str):
    """The operator cancels with an error report matching ``message`` and leaves the action as it was.
    (Called from Python, an operator that reports an error and returns {'CANCELLED'} raises
    RuntimeError carrying the report.)"""
    armature = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    before = _snapshot(armature)
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.keydance.fill_between_keys()
    assert _snapshot(armature) == before


def test_not_an_armature(addon):
    _import_clip()
    _settings()
    empty = bpy.data.objects.new("not-an-armature", None)
    bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = empty
    _cancelled_unchanged("not an armature")
    with pytest.raises(_fill_module().FillError, match="not an armature"):
        _fill_module().check_request(empty, bpy.context.scene)


def test_fewer_than_two_keys(addon):
    obj = _import_clip(keys=(1,))
    _settings()
    _cancelled_unchanged("at least two frames")
    with pytest.raises(_fill_module().FillError, match="at least two frames"):
        _fill_module().check_request(obj, bpy.context.scene)


def test_segment_too_short(addon):
    obj = _import_clip(keys=(1, 4))
    _settings()
    _cancelled_unchanged("3 frames apart")
    with pytest.raises(_fill_module().FillError, match="3 frames apart"):
        _fill_module().check_request(obj, bpy.context.scene)


def test_missing_executable(addon):
    _import_clip()
    _settings()
    prefs = bpy.context.preferences.addons["keydance_blender"].preferences
    prefs.executable = "/nonexistent/keydance"
    try:
        _cancelled_unchanged("not found at /nonexistent/keydance")
        with pytest.raises(_fill_module().FillError, match="/nonexistent/keydance"):
            _fill_module().find_executable(prefs.executable)
    finally:
        prefs.executable = str(KEYDANCE)


def test_keydance_error_passed_through(addon, tmp_path):
    """A melody rig with the cyprus checkpoint: keydance refuses it (exit 2), nothing changes."""
    clip = tmp_path / "melody.bvh"
    _keydance("convert", MELODY_CLIP, "-o", clip)
    obj = _import_clip(clip=clip)
    _settings(checkpoint=CYPRUS_CK)
    _cancelled_unchanged("keydance: error")
    req = _fill_module().Request(executable=str(KEYDANCE), checkpoint=str(CYPRUS_CK))
    with pytest.raises(_fill_module().FillError, match="keydance: error"):
        _fill_module().fill(bpy.context, obj, req)


def _zip_addon(out: Path) -> Path:
    """The zip `make blender-addon` builds without Blender's CLI: the folder's files at the top level."""
    import zipfile

    src = ADDON_PARENT / "keydance_blender"
    with zipfile.ZipFile(out, "w") as z:
        for f in sorted(src.glob("*.py")) + sorted(src.glob("*.toml")):
            z.write(f, f.name)
    return out


def test_zip_installs_as_an_extension(tmp_path):
    """Blender's extension validator accepts the zip, and Blender installs and enables it (in a fresh
    Blender process with its own user folder, so nothing outside tmp_path is touched)."""
    import os

    zipped = _zip_addon(tmp_path / "keydance_blender.zip")
    cli = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    check = subprocess.run([sys.executable, str(cli), "validate", str(zipped)], check=False,
                           capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    script = (
        "import bpy\n"
        f"r = bpy.ops.extensions.package_install_files(filepath={str(zipped)!r}, repo='user_default', "
        "enable_on_install=True)\n"
        "assert r == {'FINISHED'}, r\n"
        "assert 'bl_ext.user_default.keydance' in bpy.context.preferences.addons.keys()\n"
        "assert hasattr(bpy.types.Scene, 'keydance') and hasattr(bpy.ops.keydance, 'fill_between_keys')\n"
        "print('installed')\n"
    )
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    run = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True, text=True,
                         env=env, timeout=120)
    assert run.returncode == 0 and "installed" in run.stdout, run.stdout[-2000:] + run.stderr[-2000:]


def test_variants_become_actions(addon):
    """--variants 2: two new actions '<action>.keydance.v0/.v1', different from each other; the
    original action keeps its keys."""
    obj = _import_clip(keys=(1, 41, 81))
    s = _settings()
    s.variants = 2
    original = obj.animation_data.action
    before = _snapshot(obj)
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    names = [f"{original.name}.keydance.v{k}" for k in range(2)]
    assert obj.animation_data.action.name == names[0]
    poses = []
    for name in names:
        obj.animation_data.action = bpy.data.actions[name]
        assert _fill_module().keyed_frames(obj, bpy.context.scene) == list(range(1, 82))
        poses.append(_heads(obj, range(1, 82)))
    apart = np.linalg.norm(poses[0] - poses[1], axis=-1)
    assert apart[[0, 40, 80]].max() < 0.1 and apart.mean() > 0.5, apart.mean()
    obj.animation_data.action = original
    assert _snapshot(obj) == before
