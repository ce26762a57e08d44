"""keydance for Blender: fill the frames between an armature's keyed poses.

The add-on calls the `keydance` command line (a separate install, with torch) over BVH files, so
Blender's own Python needs nothing beyond what Blender ships. See blender/README.md.
"""

from __future__ import annotations

import os
import shutil

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from . import fill as _fill
from . import panel as _panel

ADDON_ID = __package__


class KEYDANCE_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    executable: StringProperty(
        name="keydance executable",
        description="Path of the keydance command (empty: the one found on PATH)",
        subtype='FILE_PATH',
        default=shutil.which("keydance") or "",
    )

    models_folder: StringProperty(
        name="Models folder", subtype='DIR_PATH', default="",
        description="The shipped models, for an empty Checkpoint (empty: the folder the keydance executable "
                    "names, keydance models, wherever keydance is installed)")

    def draw(self, context):
        self.layout.prop(self, "executable")
        self.layout.prop(self, "models_folder")


class KeydanceSettings(bpy.types.PropertyGroup):
    checkpoint: StringProperty(name="Checkpoint", subtype='FILE_PATH',
                               description="keydance checkpoint (.pt); empty: the best shipped model for the armature")
    path: EnumProperty(
        name="Root path",
        description="Who decides where the root travels between your keys",
        items=[
            ('predict', "keydance predicts the path",
             "The model chooses the root's path between your keyed root positions (keydance synthesize without "
             "--trajectory). A model that cannot predict it (the panel says so) follows your root keys instead"),
            ('follow', "Follow my root keys",
             "The root's path through your keyed root positions, as Trajectory shapes it (keydance --trajectory)"),
        ],
        default='predict',
    )
    trajectory: EnumProperty(
        name="Trajectory",
        description="With Follow my root keys: the root's path between the keys (keydance --trajectory)",
        items=[
            ('clip', "Armature's root keys", "The root's own path as Blender interpolates its keys"),
            ('spline', "Spline", "A smooth path through the keyed roots"),
            ('line', "Line", "Straight lines between the keyed roots"),
            ('arc', "Arc", "A circular arc of the given radius between the keyed roots"),
            ('jump', "Jump", "A spline with a jump of the given height over each segment's middle"),
        ],
        default='clip',
    )
    arc_radius: FloatProperty(name="Arc radius (cm)", description="keydance --trajectory arc:RADIUS "
                              "(> 0 turns left, < 0 right)", default=150.0)
    jump_height: FloatProperty(name="Jump height (cm)", description="keydance --trajectory spline+jump:HEIGHT",
                               default=30.0, min=0.0)
    velocity_scale: FloatProperty(name="Velocity scale", description="Multiplies every body part's speed "
                                  "(keydance --velocity-scale; 1.0: not sent)", default=1.0, min=0.05, soft_max=3.0)
    part_scales: FloatVectorProperty(
        name="Speed per body part", size=len(_fill.PARTS), default=(1.0,) * len(_fill.PARTS), min=0.05,
        soft_max=3.0,
        description="A speed multiplier for each of " + ", ".join(_fill.PARTS) + " (keydance --part-scale). "
                    "All at 1.0: no speed is sent, so the model chooses each part's speed (keydance predicts the "
                    "path) or keeps the speeds of your keys as Blender interpolates them (follow my root keys). "
                    "Off 1.0 with a predicted path: each part moves at the training data's typical speed times "
                    "its slider")
    bone_map: StringProperty(name="Bone map", subtype='FILE_PATH',
                             description='TOML of checkpoint joint = "armature bone" pairs, for an armature '
                             "whose bones are named otherwise (empty: the names as they are)")
    foot_lock: BoolProperty(name="Foot lock", description="Pin planted feet (keydance --foot-lock)",
                            default=False)
    variants: IntProperty(name="Variants", description="Candidates to generate, each its own action "
                          "'<action>.keydance.vK' (keydance --variants)", default=1, min=1, max=8)
    scale_to_cm: FloatProperty(name="Units to cm", description="Centimetres per Blender unit "
                               "(1 for a BVH imported at scale 1, 100 for metres)", default=1.0, min=1e-4)


def preferences(context):
    return context.preferences.addons[ADDON_ID].preferences


class KEYDANCE_OT_fill(bpy.types.Operator):
    """Generate the frames between the active armature's keyed frames with keydance"""

    bl_idname = "keydance.fill_between_keys"
    bl_label = "Fill between keys"
    bl_options = {'REGISTER', 'UNDO'}  # noqa: RUF012 - Blender reads a plain class attribute

    def execute(self, context):
        s = context.scene.keydance
        req = _fill.Request(executable=preferences(context).executable, checkpoint=s.checkpoint, path=s.path,
                            trajectory=s.trajectory, arc_radius=s.arc_radius, jump_height=s.jump_height,
                            velocity_scale=s.velocity_scale, part_scales=dict(zip(_fill.PARTS, s.part_scales)),
                            foot_lock=s.foot_lock, variants=s.variants, scale_to_cm=s.scale_to_cm,
                            bone_map=s.bone_map, models_folder=preferences(context).models_folder)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            written = _fill.fill(context, context.active_object, req, progress=wm.progress_update)
        except _fill.FillError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        finally:
            wm.progress_end()
        name = os.path.basename(req.checkpoint)
        how = ("the path predicted by the model" if req.predicted
               else f"{name} cannot predict the path: it followed your root keys" if s.path == 'predict'
               else "the path through your root keys")
        self.report({'INFO'}, f"keydance filled {', '.join(written)} with {name} ({how})")
        return {'FINISHED'}


class KEYDANCE_PT_panel(bpy.types.Panel):
    bl_label = "keydance"
    bl_idname = "KEYDANCE_PT_panel"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "keydance"

    def draw(self, context):
        layout = self.layout
        obj = context.active_object
        if obj is None or obj.type != 'ARMATURE':
            layout.label(text="Select an armature", icon='INFO')
        s = context.scene.keydance
        if obj is not None and obj.type == 'ARMATURE':
            frames = _fill.keyed_frames(obj, context.scene)
            layout.label(text=f"{obj.name}: {len(frames)} keyed frames", icon='ARMATURE_DATA')
        layout.prop(s, "checkpoint")
        layout.prop(s, "bone_map")
        if obj is not None and obj.type == 'ARMATURE':
            _panel.draw_rig(layout, context, obj, s, preferences(context))
        layout.column(heading="Root path").prop(s, "path", expand=True)  # one option a line
        if s.path == 'follow':
            layout.prop(s, "trajectory")
            if s.trajectory == 'arc':
                layout.prop(s, "arc_radius")
            elif s.trajectory == 'jump':
                layout.prop(s, "jump_height")
        layout.prop(s, "velocity_scale")
        col = layout.column(align=True, heading="Speed per body part")
        for i, part in enumerate(_fill.PARTS):
            col.prop(s, "part_scales", index=i, text=part.replace("_", " "))
        for name in ("foot_lock", "variants", "scale_to_cm"):
            layout.prop(s, name)
        layout.operator(KEYDANCE_OT_fill.bl_idname, icon='ANIM')


CLASSES = (KEYDANCE_AP_preferences, KeydanceSettings, KEYDANCE_OT_fill, KEYDANCE_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.keydance = PointerProperty(type=KeydanceSettings)


def unregister():
    del bpy.types.Scene.keydance
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
