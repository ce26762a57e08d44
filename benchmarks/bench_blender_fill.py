"""The Blender add-on's fill against Blender's own interpolation of the same keys, headless.

For each test clip and gap: the clip imported with Blender's BVH importer (the recording), its
F-curves cut down to keys every GAP frames (Blender's default Bezier F-curves through the keyed
rotations and locations: Blender's interpolation), then "Fill between keys" with the model the
add-on picks (and any other model that can drive the armature). The mean joint error (cm, over the
recording's joints and the in-between frames) of each against the recording.

    .venv-blender/bin/python benchmarks/bench_blender_fill.py [--gaps 30 60 120] [--out table.md]

Clips: the melody split's test clips (DANCE_C_8, DANCE_R_7, DANCE_W_10) through `keydance
convert`, the Cyprus test clip (Andria_Afraid_v1, checkpoints/cyprus.pt's split) and a
Mixamo-named armature built from it (tests/blender/rigs.py: finger and twist bones, scale 0.01).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
KEYDANCE = REPO / ".venv" / "bin" / "keydance"
MELODY_TEST = ("DANCE_C_8", "DANCE_R_7", "DANCE_W_10")
CYPRUS_TEST = DATA / "cyprus" / "authors-23joint" / "Andria_Afraid_v1.bvh"
SPAN = 960  # frames from the first key to the last: 8 gaps of 120, 16 of 60, 32 of 30


def _setup():
    import bpy  # first: it makes Blender's own modules importable
    import addon_utils

    sys.path[:0] = [str(REPO / "blender"), str(REPO / "tests" / "blender")]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("keydance_blender", default_set=True, handle_error=None)
    prefs = bpy.context.preferences.addons["keydance_blender"].preferences
    prefs.executable, prefs.models_folder = str(KEYDANCE), str(REPO / "checkpoints")


def heads(obj, frames, bones) -> np.ndarray:
    """(F, J, 3) the bones' heads in armature space (cm for every armature here)."""
    import bpy

    out = []
    for f in frames:
        bpy.context.scene.frame_set(f)
        out.append([tuple(obj.pose.bones[b].head) for b in bones])
    return np.array(out)


def _build(case: str, keys, tmp: str):
    """(armature, the recording's bones) for a case, keyed on keys."""
    import rigs

    if case == "mixamo":
        obj, added = rigs.production_rig(str(CYPRUS_TEST), keys, "mixamo")
        return obj, [b.name for b in obj.data.bones if b.name not in added]
    if case.endswith(".bvh"):
        obj = rigs.import_clip(case, keys)
        return obj, [b.name for b in obj.data.bones]
    if case == "Andria_Afraid_v1":
        obj = rigs.import_clip(str(CYPRUS_TEST), keys)
        return obj, [b.name for b in obj.data.bones]
    bvh = os.path.join(tmp, f"{case}.bvh")
    if not os.path.exists(bvh):
        subprocess.run([str(KEYDANCE), "convert", str(DATA / "melody" / case), "-o", bvh], check=True,
                       capture_output=True)
    obj = rigs.import_clip(bvh, keys)
    from keydance_blender.markers import MELODY_JOINTS

    return obj, list(MELODY_JOINTS)


def measure(case: str, gap: int, tmp: str, checkpoints) -> dict:
    """{method: mean error cm} for one case and gap; checkpoints: '' (the add-on's choice) or paths."""
    import bpy

    every = list(range(1, 1 + SPAN + 1))
    obj, bones = _build(case, every, tmp)  # keyed on every frame: the recording
    truth = heads(obj, every, bones)
    keys = list(range(1, 1 + SPAN + 1, gap))
    inside = [i for i, f in enumerate(every) if f not in keys]
    out = {}
    for ck in checkpoints:
        obj, bones = _build(case, keys, tmp)
        if "blender" not in out:
            out["blender"] = float(np.linalg.norm(heads(obj, every, bones) - truth, axis=-1)[inside].mean())
        s = bpy.context.scene.keydance
        s.checkpoint, s.bone_map, s.variants = ck, "", 1
        bpy.context.view_layer.objects.active = obj
        if not ck:
            from keydance_blender.choose import auto_choice

            out["chosen"] = Path(auto_choice(obj, str(REPO / "checkpoints"), {})[0].checkpoint).name
        t = time.time()
        bpy.ops.keydance.fill_between_keys()
        name = Path(ck).name if ck else "add-on's choice"
        out[name] = float(np.linalg.norm(heads(obj, every, bones) - truth, axis=-1)[inside].mean())
        print(f"  {case} gap {gap} {name}: {out[name]:.2f} cm (Blender {out['blender']:.2f}), "
              f"{time.time() - t:.0f} s", flush=True)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaps", type=int, nargs="+", default=[30, 60, 120])
    ap.add_argument("--cases", nargs="+", default=[*MELODY_TEST, "Andria_Afraid_v1", "mixamo"])
    ap.add_argument("--out", help="also write the Markdown table here")
    ap.add_argument("--explicit", nargs="+", metavar="CK", help="only these checkpoints (file names in checkpoints/)")
    args = ap.parse_args(argv)
    _setup()
    ck = REPO / "checkpoints"
    models = {"Andria_Afraid_v1": ["", str(ck / "cyprus.pt"), str(ck / "melody.pt")]}
    if args.explicit:
        models = {c: [str(ck / m) for m in args.explicit] for c in args.cases}
    rows = ["| clip | gap | Blender (cm) | fill (cm) | fill / Blender | model | other models (cm) |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases:
            for gap in args.gaps:
                r = measure(case, gap, tmp, models.get(case, [""]))
                chosen = r.pop("chosen", "?")
                others = ", ".join(f"{k} {v:.2f}" for k, v in r.items() if k not in ("blender", "add-on's choice"))
                fill = r.get("add-on's choice", min(v for k, v in r.items() if k != "blender"))
                rows.append(f"| {case} | {gap} | {r['blender']:.2f} | {fill:.2f} | {fill / r['blender']:.2f} | "
                            f"{chosen} | {others} |")
                print(rows[-1], flush=True)
    table = "\n".join(rows)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")


if __name__ == "__main__":
    main()
