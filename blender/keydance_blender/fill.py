"""Fill the frames between an armature's keyed poses with `keydance synthesize`.

Everything here runs inside Blender and needs only what Blender ships: the armature goes out
through Blender's BVH exporter, keydance runs as a subprocess, and the result comes back through
Blender's BVH importer. Poses are copied in armature space, so the user's rig keeps its own bone
rolls and rotation modes.

Axes: Blender's BVH exporter writes armature space as it is (Z up), and has no axis options; keydance
reads BVH as Y up (the importer's default: forward -Z, up Y). The armature is therefore exported
from a temporary copy whose rest pose is turned by the inverse of the importer's axis conversion,
so the file is Y up; the result is imported with the default axes, which turns it back.

Root path: with "keydance predicts the path" (``Request.path``) and a model that serves keydance's
``keys`` level, each key goes to keydance in a file of its own (``split_bvh``, ``split_points``)
and no --trajectory, so the model chooses the path between the keys; otherwise one file of the
whole keyed range and the panel's --trajectory (``synthesize_command``). Every key of a fill goes
in one ``keydance synthesize`` call either way.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field

import bpy
from bpy_extras.io_utils import axis_conversion

from . import choose, retarget
from .bonemap import FillError
from .choose import checkpoint_joints, load_bone_map  # noqa: F401 - the add-on's API
from .keys import action_fcurves, keyed_frames  # noqa: F401 - the add-on's API

MIN_LENGTH, MAX_LENGTH = 5, 400  # keydance's limits per segment
PARTS = ("trunk", "left_arm", "right_arm", "left_leg", "right_leg")  # keydance's body parts
TRANSFORM_PATHS = ("location", "rotation_quaternion", "rotation_euler", "rotation_axis_angle")


@dataclass
class Request:
    """What the panel asks for."""

    executable: str
    checkpoint: str
    path: str = "predict"  # predict: the model chooses the root's path (where it can); follow: the root keys
    trajectory: str = "clip"  # with path follow: clip, spline, line, arc, jump
    arc_radius: float = 150.0  # cm, for trajectory arc (> 0 turns left)
    jump_height: float = 30.0  # cm, for trajectory jump (a jump over each segment's middle)
    velocity_scale: float = 1.0
    part_scales: dict[str, float] = field(default_factory=dict)  # part -> multiplier (1 = as is)
    foot_lock: bool = False
    variants: int = 1
    scale_to_cm: float = 1.0  # Blender units times this = cm
    bone_map: str = ""  # TOML of checkpoint joint = "armature bone" pairs, or empty
    models_folder: str = ""  # the shipped models, for an empty checkpoint (default: where keydance says)
    predicted: bool = False  # set by the fill: the model chose the root's path (path predict and a model that can)

    def trajectory_spec(self) -> str:
        """keydance's --trajectory for the panel's choice."""
        if self.trajectory == "arc":
            return f"arc:{self.arc_radius:g}"
        if self.trajectory == "jump":
            return f"spline+jump:{self.jump_height:g}"
        return self.trajectory

    def part_scale_spec(self) -> str:
        """keydance's --part-scale, or '' when every part is as is."""
        return ",".join(f"{p}={self.part_scales[p]:g}" for p in PARTS if self.part_scales.get(p, 1.0) != 1.0)


def find_executable(preference: str) -> str:
    """The keydance executable: the preference if set, else the one on PATH."""
    if preference:
        path = bpy.path.abspath(preference)
        if os.path.isfile(path) and os.access(path, os.X_OK):
            return path
        raise FillError(f"keydance executable not found at {path} (add-on preferences)")
    found = shutil.which("keydance")
    if found is None:
        raise FillError("keydance executable not found: the add-on preference is empty and there is "
                        f"no 'keydance' on PATH ({os.environ.get('PATH', '')})")
    return found


def check_request(obj, scene, bones=None) -> list[int]:
    """The user's keyed frames (of ``bones``, default any), or FillError saying why this armature
    cannot be filled."""
    if obj is None or obj.type != 'ARMATURE':
        raise FillError("the active object is not an armature")
    frames = keyed_frames(obj, scene, bones)
    if len(frames) < 2:
        raise FillError(f"'{obj.name}' needs keys on at least two frames in the scene range "
                        f"({scene.frame_start}-{scene.frame_end}); it has {len(frames)}")
    for a, b in itertools.pairwise(frames):
        if not MIN_LENGTH <= b - a <= MAX_LENGTH:
            raise FillError(f"keyed frames {a} and {b} are {b - a} frames apart; keydance fills "
                            f"{MIN_LENGTH} to {MAX_LENGTH} frames per segment")
    return frames


def rename_bvh_joints(path: str, names: dict[str, str]) -> None:
    """Rename the ROOT and JOINT lines of a BVH file in place ({old: new})."""
    if not names:
        return
    with open(path, encoding="utf-8") as fh:
        lines = fh.read().split("\n")
    for i, line in enumerate(lines):
        if line.startswith("MOTION"):
            break
        head = line.lstrip()
        kw, _, name = head.partition(" ")
        if kw in ("ROOT", "JOINT") and name.strip() in names:
            lines[i] = f"{line[:len(line) - len(head)]}{kw} {names[name.strip()]}"
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines))


def y_up_matrix():
    """Blender armature space (Z up) -> the BVH space keydance reads (Y up): the inverse of what
    Blender's BVH importer applies with its default axes."""
    return axis_conversion(from_forward='-Z', from_up='Y').to_4x4().inverted()


def export_y_up(context, obj, path: str, frame_start: int, frame_end: int, scale_to_cm: float) -> None:
    """Write the armature's frames frame_start..frame_end to a Y-up BVH in cm with Blender's exporter."""
    tmp = obj.copy()
    tmp.data = obj.data.copy()
    context.scene.collection.objects.link(tmp)
    try:
        tmp.data.transform(y_up_matrix())
        with context.temp_override(active_object=tmp, object=tmp, selected_objects=[tmp]):
            bpy.ops.export_anim.bvh(filepath=path, frame_start=frame_start, frame_end=frame_end,
                                    global_scale=scale_to_cm)
    finally:
        data = tmp.data
        bpy.data.objects.remove(tmp)
        bpy.data.armatures.remove(data)


def synthesize_command(req: Request, keyframes: list[str], lengths: list[int], out: str,
                       predict: bool = False) -> list[str]:
    """The ``keydance synthesize`` command line of a fill: every key of the fill in one request
    (``keyframes``: CLIP@FRAME each, ``lengths`` between them). ``predict``: no --trajectory, so
    a model that serves keydance's ``keys`` level chooses the root's path itself (the keyframes
    then come from one file each, so keydance reads no path from between them); else the
    panel's trajectory through the root keys. The speeds: --velocity-scale and --part-scale
    only where a slider is off 1.0 (all at 1.0, the model chooses the speeds when it predicts
    the path, and the keys' own as Blender interpolates them when it follows them)."""
    cmd = [req.executable, "synthesize", "--checkpoint", bpy.path.abspath(req.checkpoint),
           "--keyframes", *keyframes, "--lengths", *map(str, lengths)]
    if not predict:
        cmd += ["--trajectory", req.trajectory_spec()]
    if float(req.velocity_scale) != 1.0:
        cmd += ["--velocity-scale", repr(float(req.velocity_scale))]
    if req.part_scale_spec():
        cmd += ["--part-scale", req.part_scale_spec()]
    if req.foot_lock:
        cmd.append("--foot-lock")
    if req.variants > 1:
        cmd += ["--variants", str(req.variants)]
    return cmd + ["--out", out]


def run_keydance(req: Request, keyframes: list[str], lengths: list[int], out: str, predict: bool = False) -> None:
    """keydance synthesize (``synthesize_command``); its one-line error becomes FillError as it is."""
    cmd = synthesize_command(req, keyframes, lengths, out, predict)
    try:
        done = subprocess.run(cmd, check=False, capture_output=True, text=True)
    except OSError as e:
        raise FillError(f"could not run {req.executable}: {e}") from e
    if done.returncode != 0:
        lines = [ln for ln in done.stderr.strip().splitlines() if ln.strip()]
        message = lines[-1] if lines else f"keydance exited with status {done.returncode}"
        if "missing joint" in message:
            message += " (bones named otherwise: set a bone map in the keydance panel)"
        raise FillError(message)


def lengths_of(frames: list[int]) -> list[int]:
    return [b - a for a, b in itertools.pairwise(frames)]


def clip_keys(path: str, frames: list[int]) -> list[str]:
    """The keyframes of one exported clip of frames[0]..frames[-1]: CLIP@FRAME each."""
    return [f"{path}@{f - frames[0]}" for f in frames]


def _key_rows(frames: list[int]) -> list[list[int]]:
    """Each key's rows of a clip of frames[0]..frames[-1]: the key alone for the first, the frame
    before and the key for the others (so each keeps the velocity it has in the animation)."""
    return [[f - frames[0]] if i == 0 else [f - frames[0] - 1, f - frames[0]] for i, f in enumerate(frames)]


def split_bvh(path: str, frames: list[int]) -> list[str]:
    """The exported BVH of frames[0]..frames[-1] as one file per key (``_key_rows``) beside it
    (``<stem>-k<i>.bvh``, same hierarchy): the keyframes CLIP@FRAME of a request whose keys come
    from different clips, so keydance takes no root path or speeds from between them."""
    with open(path, encoding="utf-8") as fh:
        lines = fh.read().split("\n")
    m = next(i for i, ln in enumerate(lines) if ln.strip() == "MOTION")
    rows = [ln for ln in lines[m + 3:] if ln.strip()]
    stem, ext = os.path.splitext(path)
    out = []
    for i, take in enumerate(_key_rows(frames)):
        name = f"{stem}-k{i}{ext}"
        with open(name, "w", encoding="utf-8") as fh:
            fh.write("\n".join([*lines[:m + 1], f"Frames: {len(take)}", lines[m + 2], *(rows[r] for r in take)])
                     + "\n")
        out.append(f"{name}@{len(take) - 1}")
    return out


def split_points(path: str, frames: list[int]) -> list[str]:
    """``split_bvh`` for keydance's .npz of positions (the positions route)."""
    import numpy as np

    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    stem, ext = os.path.splitext(path)
    out = []
    for i, take in enumerate(_key_rows(frames)):
        name = f"{stem}-k{i}{ext}"
        with open(name, "wb") as fh:
            np.savez(fh, **{**data, "positions": data["positions"][take]})
        out.append(f"{name}@{len(take) - 1}")
    return out


def variant_paths(out: str, k: int) -> list[str]:
    """keydance's names for K variants: OUT, OUT-v1, ..."""
    stem, ext = os.path.splitext(out)
    return [out] + [f"{stem}-v{i}{ext}" for i in range(1, k)]


def import_poses(context, path: str, obj, first: int, last: int, scale_to_cm: float,
                 renamed: dict[str, str] | None = None) -> dict:
    """Armature-space pose matrices {frame: {bone: Matrix}} for the original armature's bones,
    read from a keydance BVH imported with Blender's importer (default axes: Y up -> Z up); the
    file's joint of a bone is ``renamed.get(bone, bone)``."""
    renamed = renamed or {}
    before = set(bpy.data.objects)
    actions_before = set(bpy.data.actions)
    bpy.ops.import_anim.bvh(filepath=path, frame_start=first, global_scale=1.0 / scale_to_cm,
                            update_scene_fps=False, update_scene_duration=False, use_fps_scale=False)
    new = [o for o in bpy.data.objects if o not in before]
    try:
        imp = next(o for o in new if o.type == 'ARMATURE')
        src = {b.name: renamed.get(b.name, b.name) for b in obj.data.bones}
        missing = [j for j in src.values() if j not in imp.data.bones]
        if missing:
            raise FillError(f"keydance's result has no bones named {', '.join(missing[:5])}")
        poses = {}
        for f in range(first, last + 1):
            context.scene.frame_set(f)
            poses[f] = {}
            for b in obj.data.bones:
                ip = imp.pose.bones[src[b.name]]
                # the joint's rigid motion from rest, independent of the importer's bone rolls,
                # with the joint where keydance put it (its location keys, where the bone has them,
                # follow a points rig's stretching bones; rotations do not depend on it)
                delta = ip.matrix @ imp.data.bones[src[b.name]].matrix_local.inverted()
                pose = delta @ b.matrix_local
                pose.translation = ip.matrix.translation
                poses[f][b.name] = pose
        return poses
    finally:
        for o in new:
            data = o.data
            bpy.data.objects.remove(o)
            if isinstance(data, bpy.types.Armature):
                bpy.data.armatures.remove(data)
        for a in set(bpy.data.actions) - actions_before:
            bpy.data.actions.remove(a)


def basis_matrices(obj, pose: dict) -> dict:
    """Armature-space pose matrices -> each bone's matrix_basis (its keyable local transform)."""
    out = {}
    for b in obj.data.bones:
        if b.parent is None:
            out[b.name] = b.matrix_local.inverted() @ pose[b.name]
        else:
            p = b.parent
            out[b.name] = (b.matrix_local.inverted() @ p.matrix_local @ pose[p.name].inverted()
                           @ pose[b.name])
    return out


def _has_key(fcurves: dict, path: str, index: int, frame: int) -> bool:
    fc = fcurves.get((path, index))
    return fc is not None and any(round(kp.co.x) == frame for kp in fc.keyframe_points)


def _bone_path(pb, attr: str) -> str:
    return f'pose.bones["{bpy.utils.escape_identifier(pb.name)}"].{attr}'


def _channels(pb, animated: set[str]) -> list[str]:
    """The properties the fill keys on a bone: its rotation in its own rotation mode, and its
    location for a root bone or one whose location is already animated (keydance keeps bone lengths)."""
    mode = pb.rotation_mode
    rot = {'QUATERNION': "rotation_quaternion", 'AXIS_ANGLE': "rotation_axis_angle"}.get(mode, "rotation_euler")
    moves = pb.bone.parent is None or _bone_path(pb, "location") in animated
    return (["location"] if moves else []) + [rot]


def hold_user_keys(context, obj, frames: list[int], animated: set[str], bones=None) -> None:
    """Key every channel the fill will write (on ``bones``, default all) on the user's keyed frames
    where it has no key yet, with the value it has now, so the new keys cannot change those poses."""
    for f in frames:
        context.scene.frame_set(f)
        fcurves = {(fc.data_path, fc.array_index): fc for fc in action_fcurves(obj)}
        for pb in _pose_bones(obj, bones):
            for attr in _channels(pb, animated):
                path = _bone_path(pb, attr)
                for i in range(len(getattr(pb, attr))):
                    if not _has_key(fcurves, path, i, f):
                        pb.keyframe_insert(attr, index=i, frame=f, group=pb.name)


def _pose_bones(obj, bones=None) -> list:
    return list(obj.pose.bones) if bones is None else [obj.pose.bones[b] for b in bones]


def write_keys(obj, poses: dict, user_frames: list[int], animated: set[str], progress=None, bones=None) -> int:
    """Key the poses (of ``bones``, default all) on every frame strictly between the user's keyed
    frames; returns keys written."""
    keep = set(user_frames)
    prev_euler = {}
    n = 0
    for k, f in enumerate(sorted(poses)):
        if f in keep or not user_frames[0] < f < user_frames[-1]:
            continue
        basis = basis_matrices(obj, poses[f])
        for pb in _pose_bones(obj, bones):
            loc, quat, _ = basis[pb.name].decompose()
            chans = _channels(pb, animated)
            if "location" in chans:
                pb.location = loc
            if pb.rotation_mode == 'QUATERNION':
                pb.rotation_quaternion = quat
            elif pb.rotation_mode == 'AXIS_ANGLE':
                axis, angle = quat.to_axis_angle()
                pb.rotation_axis_angle = (angle, *axis)
            else:
                e = quat.to_euler(pb.rotation_mode, prev_euler.get(pb.name, pb.rotation_euler))
                prev_euler[pb.name] = e
                pb.rotation_euler = e
            for attr in chans:
                pb.keyframe_insert(attr, frame=f, group=pb.name)
                n += 1
        if progress is not None:
            progress(k)
    return n


def _direct_poses(context, obj, req: Request, frames: list[int], renamed: dict, tmp: str, step) -> list[dict]:
    """The armature's own skeleton through BVH files: each variant's {frame: {bone: matrix}}."""
    bvh, out = os.path.join(tmp, "keys.bvh"), os.path.join(tmp, "out.bvh")
    export_y_up(context, obj, bvh, frames[0], frames[-1], req.scale_to_cm)
    rename_bvh_joints(bvh, renamed)
    keys = split_bvh(bvh, frames) if req.predicted else clip_keys(bvh, frames)
    step(5)
    run_keydance(req, keys, lengths_of(frames), out, req.predicted)
    step(50)
    poses = [import_poses(context, p, obj, frames[0], frames[-1], req.scale_to_cm, renamed)
             for p in variant_paths(out, req.variants)]
    step(60)
    return poses


def generate(context, obj, req: Request, frames: list[int], step) -> tuple:
    """(each variant's poses, the bones to key (None: all), channels to key as animated, the keyed
    frames): through joint positions the keyed frames are the keyed bones' (a finger's own key
    between the body's is not a key of the body)."""
    route = choose.route(obj, req)
    req.checkpoint = route.checkpoint
    req.predicted = req.path == "predict" and route.predicts_path
    with tempfile.TemporaryDirectory(prefix="keydance-") as tmp:
        if route.mapping is None:
            return _direct_poses(context, obj, req, frames, route.renamed, tmp, step), None, set(), frames
        bones = retarget.Solver(obj, route.mapping).keyed_bones
        frames = check_request(obj, context.scene, bones)

        def run(keys, key_frames, out):
            args = split_points(keys, key_frames) if req.predicted else clip_keys(keys, key_frames)
            run_keydance(req, args, lengths_of(key_frames), out, req.predicted)
        poses = retarget.generate(context, obj, route.mapping, tmp, frames, run, y_up_matrix(), req.variants, step,
                                  route.skeleton)
    hips = obj.pose.bones[route.mapping.joints["Hips"]]
    return poses, bones, {_bone_path(hips, "location")}, frames


def fill(context, obj, req: Request, progress=None) -> list[str]:
    """Fill obj's action between its keyed frames. With req.variants > 1 the K results go to new
    actions '<action>.keydance.v0' ... (v0 assigned, the original kept); returns the actions written.
    Raises FillError before anything is changed."""
    scene = context.scene
    frames = check_request(obj, scene)
    req.executable = find_executable(req.executable)
    step = progress or (lambda _v: None)
    saved = (scene.frame_current, scene.frame_start, scene.frame_end, context.view_layer.objects.active,
             [o for o in context.view_layer.objects if o.select_get()])
    try:
        all_poses, bones, located, frames = generate(context, obj, req, frames, step)
        # From here on the action changes (the operator's undo step restores it).
        original = obj.animation_data.action
        written = []
        for k, poses in enumerate(all_poses):
            if req.variants > 1:
                action = original.copy()
                action.name = f"{original.name}.keydance.v{k}"
                slot = obj.animation_data.action_slot if hasattr(obj.animation_data, "action_slot") else None
                obj.animation_data.action = action
                if slot is not None and hasattr(action, "slots"):
                    obj.animation_data.action_slot = action.slots[slot.identifier]
            animated = {fc.data_path for fc in action_fcurves(obj)} | located
            hold_user_keys(context, obj, frames, animated, bones)
            base, span = 60 + 40.0 * k / len(all_poses), 40.0 / len(all_poses) / max(len(poses), 1)
            write_keys(obj, poses, frames, animated, lambda i, base=base, span=span: step(base + span * i), bones)
            written.append(obj.animation_data.action.name)
        if req.variants > 1:
            original.use_fake_user = True
            obj.animation_data.action = bpy.data.actions[written[0]]
        return written
    finally:
        frame, start, end, active, selected = saved
        scene.frame_start, scene.frame_end = start, end
        scene.frame_set(frame)
        for o in context.view_layer.objects:
            o.select_set(o in selected)
        context.view_layer.objects.active = active
