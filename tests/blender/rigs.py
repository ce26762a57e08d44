"""Production-style armatures built by script from a Cyprus BVH (Blender as the bpy module): the
clip imported with Blender's importer, its bones renamed to Mixamo's or Rigify's deform names,
finger and twist bones added (with their own keys), and the object scaled as a Mixamo import is.
Used by the tests and by benchmarks/bench_blender_fill.py."""

from __future__ import annotations

import bpy

SIDES = {"Left": ("L", "l"), "Right": ("R", "r")}
RIGIFY = {"Hips": "DEF-spine", "Spine": "DEF-spine.001", "Spine1": "DEF-spine.002", "Spine2": "DEF-spine.003",
          "Spine3": "DEF-chest.001", "Spine4": "DEF-chest.002", "Neck": "DEF-spine.004", "Head": "DEF-spine.006",
          **{side + a: b.format(s=mark[0]) for side, mark in SIDES.items() for a, b in (
              ("UpLeg", "DEF-thigh.{s}"), ("Leg", "DEF-shin.{s}"), ("Foot", "DEF-foot.{s}"),
              ("ToeBase", "DEF-toe.{s}"), ("Shoulder", "DEF-shoulder.{s}"), ("Arm", "DEF-upper_arm.{s}"),
              ("ForeArm", "DEF-forearm.{s}"), ("Hand", "DEF-hand.{s}"))}}
FINGERS = ("Thumb", "Index", "Middle", "Ring", "Pinky")


def import_clip(path: str, keys) -> bpy.types.Object:
    """The BVH through Blender's importer, every F-curve cut down to keys on ``keys``; the scene
    cleared first."""
    from keydance_blender.fill import action_fcurves

    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    for a in list(bpy.data.actions):
        bpy.data.actions.remove(a)
    bpy.ops.import_anim.bvh(filepath=str(path))
    obj = bpy.context.view_layer.objects.active
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, max(scene.frame_end, max(keys))
    for fc in action_fcurves(obj):
        values = [fc.evaluate(f) for f in keys]
        fc.keyframe_points.clear()
        for f, v in zip(keys, values):
            fc.keyframe_points.insert(f, v)
    return obj


def _names(style: str, joint: str) -> str:
    return f"mixamorig:{joint}" if style == "mixamo" else RIGIFY[joint]


def _extra_bones(obj, style: str) -> list[str]:
    """Finger bones (three per finger) under each hand, and a twist bone under each upper arm and
    forearm, halfway along it; their names."""
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode='EDIT')
    eb = obj.data.edit_bones
    added = []
    for side, (mark, _) in SIDES.items():
        hand = eb[_names(style, side + "Hand")]
        along = (hand.tail - hand.head)
        for i, finger in enumerate(FINGERS):
            parent, head = hand, hand.tail + (i - 2) * 0.15 * along.length * along.normalized().orthogonal()
            for k in range(1, 4):
                name = (f"mixamorig:{side}Hand{finger}{k}" if style == "mixamo"
                        else f"DEF-f_{finger.lower()}.0{k}.{mark}")
                b = eb.new(name)
                b.head, b.tail, b.parent = head, head + 0.3 * along, parent
                parent, head = b, b.tail
                added.append(name)
        for limb in ("Arm", "ForeArm"):
            bone = eb[_names(style, side + limb)]
            name = f"mixamorig:{side}{limb}Twist" if style == "mixamo" else f"{bone.name}.001"
            t = eb.new(name)
            t.head, t.tail, t.parent = (bone.head + bone.tail) / 2, bone.tail, bone
            added.append(name)
    bpy.ops.object.mode_set(mode='OBJECT')
    return added


def _key_extras(obj, names: list[str], keys) -> None:
    """The added bones' own animation: a curl on each keyed frame and one frame between."""
    frames = sorted(set(keys) | {(keys[0] + keys[1]) // 2})
    for i, f in enumerate(frames):
        for k, name in enumerate(names):
            pb = obj.pose.bones[name]
            pb.rotation_mode = 'XYZ'
            pb.rotation_euler = (0.1 * ((i + k) % 5), 0.05 * (i % 3), 0.0)
            pb.keyframe_insert("rotation_euler", frame=f, group=name)


def production_rig(path: str, keys, style: str = "mixamo", scale: float = 0.01) -> tuple[bpy.types.Object, list]:
    """A Mixamo- or Rigify-named armature (style 'mixamo' or 'rigify') from a Cyprus clip, keyed
    on ``keys``, with finger and twist bones that have their own keys, the object scaled by
    ``scale``; (the object, the added bones' names)."""
    obj = import_clip(path, keys)
    for b in list(obj.data.bones):
        b.name = _names(style, b.name)  # Blender renames the action's paths with it
    added = _extra_bones(obj, style)
    _key_extras(obj, added, keys)
    obj.scale = (scale,) * 3
    return obj, added
