"""The Blender add-on's fill against Blender's own interpolation of the same keys, headless.

For each test clip and gap: the clip imported with Blender's BVH importer (the recording), its
F-curves cut down to keys every GAP frames (Blender's default Bezier F-curves through the keyed
rotations and locations: Blender's interpolation), then "Fill between keys" with each shipped model
that can drive the armature. The mean joint error (cm, over the recording's joints and the
in-between frames) of each against the recording. The scores it writes are what the add-on picks
its model by (the best at the armature's gap: the table's "model" column).

    .venv-blender/bin/python benchmarks/bench_blender_fill.py --out table.md \
        --scores blender/keydance_blender/scores.toml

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


KIND = {"Andria_Afraid_v1": "cyprus", "mixamo": "humanoid"}  # else a melody rig
#: the shipped models each case is filled with (every one that can drive its armature)
MELODY_MODELS = ("melody.pt", "melody-paper-network.pt")
MODELS = {"Andria_Afraid_v1": ("cyprus.pt", *MELODY_MODELS), "mixamo": (*MELODY_MODELS, "cyprus.pt")}  # else MELODY_MODELS


def measure(case: str, gap: int, tmp: str, checkpoints) -> dict:
    """{'blender': error, checkpoint file name: error} (mean cm) for one case and gap."""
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
        s.checkpoint, s.bone_map, s.variants = str(ck), "", 1
        bpy.context.view_layer.objects.active = obj
        t = time.time()
        bpy.ops.keydance.fill_between_keys()
        out[ck.name] = float(np.linalg.norm(heads(obj, every, bones) - truth, axis=-1)[inside].mean())
        print(f"  {case} gap {gap} {ck.name}: {out[ck.name]:.2f} cm (Blender {out['blender']:.2f}), "
              f"{time.time() - t:.0f} s", flush=True)
    return out


def route(model: str, kind: str) -> str:
    """The add-on's route for a chosen checkpoint (``choose.route``)."""
    from keydance_blender.models import SHIPPED

    skeleton = SHIPPED[model]
    return "positions" if kind not in (skeleton, "melody") else "direct"


def write_scores(path: Path, results: dict, gaps) -> None:
    """scores.toml: each (model, route, armature kind)'s fill / Blender at each gap, the mean over
    that kind's clips."""
    groups: dict = {}
    for (case, gap), r in results.items():
        kind = KIND.get(case, "melody")
        for model, err in r.items():
            if model != "blender":
                groups.setdefault((model, route(model, kind), kind), {}).setdefault(gap, []).append(err / r["blender"])
    lines = ["# fill error / Blender's interpolation error (mean over the clips), per gap between keys:",
             "# written by `benchmarks/bench_blender_fill.py --scores` (docs/blender.md)"]
    for (model, rt, kind), by_gap in sorted(groups.items()):
        gs = [g for g in gaps if g in by_gap]
        lines += ["", "[[score]]", f'model = "{model}"', f'route = "{rt}"', f'armature = "{kind}"',
                  f"gaps = {gs}", "scores = [" + ", ".join(f"{np.mean(by_gap[g]):.3f}" for g in gs) + "]"]
    path.write_text("\n".join(lines) + "\n")


def table(results: dict) -> str:
    rows = ["| clip | gap | Blender (cm) | fill (cm) | fill / Blender | model (route) | other models (cm) |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for (case, gap), r in results.items():
        fills = {k: v for k, v in r.items() if k != "blender"}
        best = min(fills, key=fills.get)
        others = ", ".join(f"{k} {v:.2f}" for k, v in fills.items() if k != best) or "-"
        rows.append(f"| {case} | {gap} | {r['blender']:.2f} | {fills[best]:.2f} | {fills[best] / r['blender']:.2f} | "
                    f"{best} ({route(best, KIND.get(case, 'melody'))}) | {others} |")
    return "\n".join(rows)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaps", type=int, nargs="+", default=[30, 60, 120])
    ap.add_argument("--cases", nargs="+", default=[*MELODY_TEST, "Andria_Afraid_v1", "mixamo"],
                    help="clip names, 'mixamo', or BVH paths")
    ap.add_argument("--models", nargs="+", metavar="CK", help="checkpoints/ files to fill with (default: each "
                    "shipped model that can drive the case's armature)")
    ap.add_argument("--out", help="also write the Markdown table here")
    ap.add_argument("--scores", help="write the add-on's scores.toml here")
    args = ap.parse_args(argv)
    _setup()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases:
            names = args.models or MODELS.get(case, MELODY_MODELS)
            for gap in args.gaps:
                results[case, gap] = measure(case, gap, tmp, [REPO / "checkpoints" / n for n in names])
    text = table(results)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.scores:
        write_scores(Path(args.scores), results, args.gaps)


if __name__ == "__main__":
    main()
