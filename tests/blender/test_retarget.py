"""A production-style armature (Mixamo or Rigify deform names, finger and twist bones, scale 0.01),
built by script from the Cyprus test clip, filled without a bone map through joint positions: the
keys unchanged, the finger and twist bones untouched, the mapped joints where `keydance
synthesize` puts them. Refusals in one line with the action unchanged."""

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
KEYDANCE = REPO / ".venv" / "bin" / "keydance"
CLIP = REPO.parent / "shared" / "data" / "cyprus" / "authors-23joint" / "Andria_Afraid_v1.bvh"
KEYS = (1, 61, 161)


@pytest.fixture(scope="module")
def addon():
    import addon_utils

    if not KEYDANCE.is_file():
        pytest.skip(f"keydance executable not found at {KEYDANCE} (run `make install`)")
    if not CLIP.is_file():
        pytest.skip(f"motion data not found at {CLIP}")
    sys.path[:0] = [str(REPO / "blender"), str(Path(__file__).parent)]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    mod = addon_utils.enable("keydance_blender", default_set=True, handle_error=None)
    prefs = bpy.context.preferences.addons["keydance_blender"].preferences
    prefs.executable, prefs.models_folder = str(KEYDANCE), str(REPO / "checkpoints")
    yield mod
    addon_utils.disable("keydance_blender")


def _settings():
    s = bpy.context.scene.keydance
    s.checkpoint, s.bone_map, s.path, s.trajectory, s.variants = "", "", 'follow', 'clip', 1
    s.velocity_scale, s.part_scales, s.foot_lock = 1.0, (1.0,) * 5, False
    return s


def _snapshot(obj, bones=None):
    from keydance_blender.fill import action_fcurves

    return {(fc.data_path, fc.array_index): [tuple(kp.co) for kp in fc.keyframe_points]
            for fc in action_fcurves(obj)
            if bones is None or any(f'"{b}"' in fc.data_path for b in bones)}


def _heads(obj, frames, bones):
    out = []
    for f in frames:
        bpy.context.scene.frame_set(f)
        out.append([tuple(obj.pose.bones[b].head) for b in bones])
    return np.array(out)


def _cli(obj, mapping, tmp_path, checkpoint: Path, skeleton: str):
    """The request through `keydance synthesize` on the joints the add-on sends, mapped joints only:
    ({joint: (T, 3) cm in the model's world}, to_model)."""
    from keydance_blender import fill, markers, retarget

    skel = markers.SKELETONS[skeleton]
    to_model, _ = retarget.size_matrices(obj, mapping, fill.y_up_matrix(), skel.leg_cm)
    joints, spine = retarget.joint_positions(bpy.context, obj, mapping, KEYS[0], KEYS[-1], to_model)
    keys, out = tmp_path / "keys.npz", tmp_path / "cli.npz"
    fps = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base
    retarget.write_points(str(keys), markers.to_points(skeleton, joints, spine), fps, skeleton)
    cmd = [str(KEYDANCE), "synthesize", "--checkpoint", str(checkpoint), "--keyframes",
           *[f"{keys}@{k - KEYS[0]}" for k in KEYS], "--lengths", "60", "100", "--trajectory", "clip",
           "--velocity-scale", "1.0", "--out", str(out)]
    done = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return skel.targets(*retarget.read_points(str(out))), to_model


@pytest.mark.parametrize(("style", "model"), [("mixamo", ""), ("rigify", ""), ("mixamo", "melody.pt"),
                                              ("rigify", "cyprus.pt")])
def test_production_rig_filled_without_a_bone_map(addon, tmp_path, style, model):
    """Filled by the model the add-on picks (model ''), or by each shipped model through joint positions."""
    import rigs
    from keydance_blender import models, retarget
    from keydance_blender.choose import auto_choice

    obj, added = rigs.production_rig(str(CLIP), KEYS, style)
    s = _settings()
    s.checkpoint = str(REPO / "checkpoints" / model) if model else ""
    checkpoint = Path(s.checkpoint or auto_choice(obj, str(REPO / "checkpoints"), {})[0].checkpoint)
    mapping = retarget.armature_mapping(obj, {})
    assert mapping.convention == {"mixamo": "Mixamo", "rigify": "Rigify"}[style]
    assert not set(added) & (set(mapping.joints.values()) | set(mapping.spine))
    frames = list(range(KEYS[0], KEYS[-1] + 1))
    named = list(mapping.joints.values())
    before, extras = _heads(obj, frames, named), _snapshot(obj, added)
    keyed_before = {k: [p for p in v if round(p[0]) in KEYS] for k, v in _snapshot(obj).items()}
    ref, to_model = _cli(obj, mapping, tmp_path, checkpoint, models.SHIPPED[checkpoint.name])

    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    after = _heads(obj, frames, named)
    rows = [f - KEYS[0] for f in KEYS]
    assert np.abs(after[rows] - before[rows]).max() < 1e-3  # the keyed poses
    keyed_after = {k: [p for p in v if round(p[0]) in KEYS] for k, v in _snapshot(obj).items()}
    assert all(keyed_after[k] == v for k, v in keyed_before.items() if v)  # the keys themselves
    assert _snapshot(obj, added) == extras  # fingers and twist bones: their own keys, untouched
    hips = _snapshot(obj, [mapping.joints["Hips"]])
    assert all({round(p[0]) for p in v} == set(frames) for v in hips.values())  # frame 31 too (a finger key)
    inner = [i for i, f in enumerate(frames) if f not in KEYS]
    moved = np.linalg.norm(after - before, axis=-1)[inner].mean()
    assert moved > 3.0, moved  # not Blender's interpolation
    m = np.array(to_model)
    err = {j: np.linalg.norm(after[inner, named.index(mapping.joints[j])] @ m.T - ref[j][inner], axis=-1).mean()
           for j in ref}
    mean = float(np.mean(list(err.values())))
    # The rig's bones keep their lengths; the melody markers' lengths vary by 1 to 5 cm within a
    # clip (checkpoints/README.md), and the aimed chains cannot follow that, so the melody points
    # are matched less closely than the Cyprus joints (docs/blender.md).
    assert mean < (3.0 if models.SHIPPED[checkpoint.name] == "cyprus" else 6.0), err
    print(f"{style}, {checkpoint.name}: moved {moved:.2f} cm from Blender's; mapped joints vs CLI {mean:.2f} cm mean "
          f"(worst {max(err, key=err.get)} {max(err.values()):.2f})")


def _cancelled_unchanged(obj, message: str):
    before = _snapshot(obj)
    bpy.context.view_layer.objects.active = obj
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.keydance.fill_between_keys()
    assert _snapshot(obj) == before


def test_too_few_mappable_bones(addon):
    import rigs

    obj, _ = rigs.production_rig(str(CLIP), KEYS, "mixamo")
    _settings()
    for name in ("mixamorig:LeftHand", "mixamorig:RightForeArm"):
        obj.data.bones[name].name = name.replace("mixamorig:", "prop_")
    _cancelled_unchanged(obj, r"too few humanoid bones.*no bone for LeftHand, RightForeArm")


def test_a_bone_map_names_what_the_tables_do_not(addon, tmp_path):
    """Bones named otherwise (a left hand and a right forearm no table knows): a bone map of
    joint = "bone" pairs maps them, and the fill keys them."""
    import rigs

    obj, _ = rigs.production_rig(str(CLIP), KEYS, "mixamo")
    s = _settings()
    for name in ("mixamorig:LeftHand", "mixamorig:RightForeArm"):
        obj.data.bones[name].name = name.replace("mixamorig:", "custom_")
    (tmp_path / "map.toml").write_text('[bones]\nLeftHand = "custom_LeftHand"\nRightForeArm = "custom_RightForeArm"\n')
    s.bone_map = str(tmp_path / "map.toml")
    before = _heads(obj, range(1, 162), ["custom_RightForeArm", "custom_LeftHand"])
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    from keydance_blender.fill import action_fcurves

    keyed = {round(kp.co.x) for fc in action_fcurves(obj) if '"custom_RightForeArm"' in fc.data_path
             for kp in fc.keyframe_points}
    assert set(range(1, 162)) <= keyed  # the mapped forearm is keyed on every frame
    moved = np.linalg.norm(_heads(obj, range(1, 162), ["custom_RightForeArm", "custom_LeftHand"]) - before, axis=-1)
    assert moved.mean() > 1.0, moved.mean()


def test_bone_map_naming_a_missing_bone(addon, tmp_path):
    import rigs

    obj, _ = rigs.production_rig(str(CLIP), KEYS, "mixamo")
    s = _settings()
    (tmp_path / "map.toml").write_text('[bones]\nLeftHand = "mixamorig:LeftPalm"\n')
    s.bone_map = str(tmp_path / "map.toml")
    _cancelled_unchanged(obj, "has no bone named mixamorig:LeftPalm")


def test_non_humanoid_armature(addon):
    import rigs

    obj = rigs.import_clip(str(CLIP), KEYS)
    _settings()
    for i, b in enumerate(list(obj.data.bones)):
        b.name = f"tentacle.{i:03d}"
    _cancelled_unchanged(obj, "not a humanoid armature")


def test_the_best_shipped_model_by_default(addon, tmp_path):
    """An empty Checkpoint: the Cyprus armature gets its own model joint for joint, the Mixamo one
    the best-scoring shipped model through joint positions; the panel names the model, the keyed
    bones and the ones left alone, and says when no shipped model beats Blender's own interpolation."""
    import rigs
    from keydance_blender import models, panel
    from keydance_blender.choose import auto_choice, key_gap

    s = _settings()
    prefs = bpy.context.preferences.addons["keydance_blender"].preferences
    folder = str(REPO / "checkpoints")
    obj = rigs.import_clip(str(CLIP), KEYS)
    gap = key_gap(obj, bpy.context.scene)
    assert gap == 100  # keys 60 and 100 apart: the median
    found = models.candidates(folder, [b.name for b in obj.data.bones], True, gap)
    assert {(Path(c.checkpoint).name, c.route) for c in found} == {
        ("cyprus.pt", "direct"), ("melody.pt", "positions"), ("melody-paper-network.pt", "positions")}
    assert auto_choice(obj, folder, {})[0] == found[0] and found[0].score == min(c.score for c in found)

    obj, added = rigs.production_rig(str(CLIP), KEYS, "mixamo")
    choice, mapping, _ = auto_choice(obj, folder, {})
    body = [*mapping.joints.values(), *mapping.spine]
    assert key_gap(obj, bpy.context.scene) == 30 and key_gap(obj, bpy.context.scene, body) == gap  # a finger key at 31
    found = models.candidates(folder, [b.name for b in obj.data.bones], True, gap)
    assert {c.route for c in found} == {"positions"} and len(found) == 3  # every shipped model
    assert choice == found[0] and choice.score == min(c.score for c in found) and mapping is not None
    lines = [text for _, text in panel.rig_report(obj, s, prefs)]
    assert lines[0].startswith(f"Model: {Path(choice.checkpoint).name}, through joint positions")
    assert any(t.startswith(f"Left alone: {len(added)} bones: ") and "HandThumb1" in t for t in lines), lines
    assert any("Keyed (Mixamo)" in t and "mixamorig:Hips" in t for t in lines), lines
    said = any("No shipped model beats Blender" in t for t in lines)
    assert said == (choice.score >= models.BEATS_BLENDER_BELOW)

    bvh = tmp_path / "melody.bvh"
    subprocess.run([str(KEYDANCE), "convert", str(REPO.parent / "shared" / "data" / "melody" / "DANCE_C_2"), "-o",
                    str(bvh)], check=True, capture_output=True)
    obj = rigs.import_clip(str(bvh), KEYS)
    choice = auto_choice(obj, folder, {})[0]
    found = models.candidates(folder, [b.name for b in obj.data.bones], True, key_gap(obj, bpy.context.scene))
    assert {(Path(c.checkpoint).name, c.route) for c in found} == {("melody.pt", "direct"),
                                                                   ("melody-paper-network.pt", "direct")}
    assert choice == found[0] and choice.score == min(c.score for c in found)
    said = any("No shipped model beats Blender" in t for _, t in panel.rig_report(obj, s, prefs))
    assert said == (not choice.beats_blender)
    (tmp_path / "empty").mkdir()
    assert auto_choice(obj, str(tmp_path / "empty"), {})[0] is None


def test_variants_through_joint_positions(addon):
    """Two variants on the Mixamo armature: two new actions that differ between the keys, the same
    on them, and the original action kept."""
    import rigs

    obj, added = rigs.production_rig(str(CLIP), (1, 41, 81), "mixamo")
    s = _settings()
    s.variants = 2
    original, before = obj.animation_data.action, _snapshot(obj)
    assert bpy.ops.keydance.fill_between_keys() == {'FINISHED'}
    hips = ["mixamorig:Hips", "mixamorig:LeftHand", "mixamorig:RightFoot"]
    poses = []
    for k in range(2):
        obj.animation_data.action = bpy.data.actions[f"{original.name}.keydance.v{k}"]
        poses.append(_heads(obj, range(1, 82), hips))
    apart = np.linalg.norm(poses[0] - poses[1], axis=-1)
    assert apart[[0, 40, 80]].max() < 1e-3 and apart.mean() > 0.5, apart.mean()
    obj.animation_data.action = original
    assert _snapshot(obj) == before
