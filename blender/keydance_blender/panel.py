"""The panel's report on the active armature: the model the fill will use, whether it predicts
the root's path, which bones it keys and which it leaves alone. Computed from names, and from
what ``keydance models`` says (asked in the background, ``models.query(wait=False)``: the panel
never waits for keydance; it says it is asking, and is drawn again when keydance has answered)."""

from __future__ import annotations

import os

import bpy

from . import models
from .bonemap import FillError
from .choose import auto_choice, load_bone_map, predicts_path, shipped_listing
from .fill import find_executable
from .humanoid import check_mapping, map_bones

SHOWN = 6  # bone names listed per line


def _names(names: list[str]) -> str:
    more = len(names) - SHOWN
    return ", ".join(names[:SHOWN]) + (f" and {more} more" if more > 0 else "")


def _redraw_when_answered():
    """A timer (``bpy.app.timers``): while keydance is answering, look again in half a second;
    then draw the keydance panels again."""
    if models.asking():
        return 0.5
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == 'VIEW_3D':
                area.tag_redraw()
    return None


def _ask_later() -> None:
    if not bpy.app.timers.is_registered(_redraw_when_answered):
        bpy.app.timers.register(_redraw_when_answered, first_interval=0.5)


def path_line(name: str, serves: bool | None) -> tuple[str, str]:
    """The report's line on who chooses the root's path (Root path: keydance predicts the path)."""
    if serves is None:
        return ('TIME', f"Asking keydance whether {name} predicts the path ...")
    if serves:
        return ('CURVE_PATH', f"Path: predicted by {name}")
    return ('INFO', f"Path: {name} cannot predict the path; the fill follows your root keys")


def rig_report(obj, settings, prefs, wait: bool = False) -> list[tuple[str, str]]:
    """(icon, line) pairs: the model chosen (an empty Checkpoint), whether it predicts the path
    (Root path: keydance predicts the path), the mapped and the untouched bones. ``wait``: wait
    for keydance's answers (the tests) instead of saying that it is being asked."""
    try:
        renamed = load_bone_map(settings.bone_map, obj) if settings.bone_map else {}
        executable = find_executable(prefs.executable)
    except FillError as e:
        return [('ERROR', str(e))]
    predict = getattr(settings, "path", "predict") == 'predict'
    lines = []
    if not settings.checkpoint:
        listing = shipped_listing(executable, prefs.models_folder, wait=wait)
        if listing is None and not prefs.models_folder:
            _ask_later()
            return [('TIME', "Asking keydance where its shipped models are ...")]
        choice, _, why = auto_choice(obj, listing if listing is not None else bpy.path.abspath(prefs.models_folder),
                                     renamed)
        if choice is None:
            return [('ERROR', why)]
        lines.append(('CHECKMARK', f"Model: {choice.describe()}"))
        if not choice.beats_blender:
            lines.append(('INFO', "No shipped model beats Blender's own interpolation on this skeleton"))
        if predict:
            serves = choice.predicts_path  # None: the folder's files by name
            if serves is None and listing is not None:  # an older keydance: it cannot say (False)
                serves = predicts_path(executable, choice.checkpoint, wait=wait)
            lines.append(path_line(os.path.basename(choice.checkpoint), serves))
        if choice.route == "direct":
            return lines + [('BONE_DATA', f"All {len(obj.data.bones)} bones keyed, joint for joint")]
    elif predict:
        checkpoint = bpy.path.abspath(settings.checkpoint)
        if os.path.isfile(checkpoint):
            lines.append(path_line(os.path.basename(checkpoint), predicts_path(executable, checkpoint, wait=wait)))
    if any(icon == 'TIME' for icon, _ in lines):
        _ask_later()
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
