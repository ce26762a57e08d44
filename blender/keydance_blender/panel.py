"""The panel's report on the active armature: the model the fill will use, which bones it keys
and which it leaves alone. Computed from names only (no keydance process), so it can be drawn."""

from __future__ import annotations

import bpy

from . import models
from .bonemap import FillError
from .choose import auto_choice, load_bone_map
from .humanoid import check_mapping, map_bones

SHOWN = 6  # bone names listed per line


def _names(names: list[str]) -> str:
    more = len(names) - SHOWN
    return ", ".join(names[:SHOWN]) + (f" and {more} more" if more > 0 else "")


def rig_report(obj, settings, prefs) -> list[tuple[str, str]]:
    """(icon, line) pairs: the model chosen (an empty Checkpoint), the mapped and the untouched bones."""
    try:
        renamed = load_bone_map(settings.bone_map, obj) if settings.bone_map else {}
    except FillError as e:
        return [('ERROR', str(e))]
    lines = []
    if not settings.checkpoint:
        folder = bpy.path.abspath(prefs.models_folder) if prefs.models_folder else models.default_folder(prefs.executable)
        choice, _, why = auto_choice(obj, folder, renamed)
        if choice is None:
            return [('ERROR', why)]
        lines.append(('CHECKMARK', f"Model: {choice.describe()}"))
        if not choice.beats_blender:
            lines.append(('INFO', "No shipped model beats Blender's own interpolation on this skeleton"))
        if choice.route == "direct":
            return lines + [('BONE_DATA', f"All {len(obj.data.bones)} bones keyed, joint for joint")]
    bones = [b.name for b in obj.data.bones]
    if settings.checkpoint and models.armature_kind([renamed.get(b, b) for b in bones]) != "humanoid":
        return lines + [('BONE_DATA', f"All {len(bones)} bones keyed, joint for joint")]
    try:
        mapping = map_bones(bones, {b.name: b.parent.name if b.parent else None for b in obj.data.bones},
                            obj.name, renamed)
        check_mapping(mapping, obj.name)
    except FillError as e:
        return lines + [('ERROR', str(e))]
    keyed = [b for b in bones if b in set(mapping.joints.values()) | set(mapping.spine)]
    alone = mapping.left_alone(bones)
    lines.append(('BONE_DATA', f"Keyed ({mapping.convention}): {len(keyed)} bones: {_names(keyed)}"))
    lines.append(('LOCKED', f"Left alone: {len(alone)} bones" + (f": {_names(alone)}" if alone else "")))
    return lines


def draw_rig(layout, context, obj, settings, prefs) -> None:
    box = layout.box()
    for icon, line in rig_report(obj, settings, prefs):
        box.label(text=line, icon=icon)
