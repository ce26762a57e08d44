"""The user's keys on an armature: its action's F-curves and the frames they key.

Read by both ``choose`` (the keys' spacing picks the model) and ``fill`` (the keyed frames are the
fill's keyframes); it imports neither, so the add-on's modules depend one way.
"""

from __future__ import annotations

import bpy


def action_fcurves(obj) -> list:
    """The F-curves of the object's action (Blender 4.4+ slotted actions, or the older list)."""
    ad = obj.animation_data
    if ad is None or ad.action is None:
        return []
    action = ad.action
    if hasattr(action, "fcurves") and not hasattr(action, "layers"):
        return list(action.fcurves)
    from bpy_extras import anim_utils

    bag = anim_utils.action_get_channelbag_for_slot(action, ad.action_slot)
    return list(bag.fcurves) if bag is not None else []


def keyed_frames(obj, scene, bones=None) -> list[int]:
    """Frames (scene frame numbers) that carry a key on any F-curve of the object (of ``bones``,
    default any), in the scene range."""
    paths = None if bones is None else tuple(f'pose.bones["{bpy.utils.escape_identifier(b)}"]' for b in bones)
    frames = {round(kp.co.x) for fc in action_fcurves(obj) if paths is None or fc.data_path.startswith(paths)
              for kp in fc.keyframe_points}
    return sorted(f for f in frames if scene.frame_start <= f <= scene.frame_end)
