"""The studio's BVH in Blender, as a new user gets it: ``keydance studio DANCE_C_8`` serving on a
free loopback port (the project venv's keydance, with the ``studio`` extra), three keys picked from
the clip, the right arm's speed slider moved, the dance exported as BVH over the studio's API and
imported by Blender's own BVH importer. Blender must give one bone per joint, one frame per dance
frame, and bones where the studio's dance puts the joints."""

from __future__ import annotations

import json
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

try:
    import bpy
except ImportError:  # the main venv: conftest.py marks every test here skipped
    bpy = None

REPO = Path(__file__).resolve().parents[2]
PYTHON = REPO / ".venv" / "bin" / "python"
KEYDANCE = REPO / ".venv" / "bin" / "keydance"
CK = REPO / "checkpoints" / "melody.pt"
CLIP = REPO.parent / "shared" / "data" / "melody" / "DANCE_C_8"
# (clip frame, dance frame): segments of 60 and 100 frames.
KEYS = ((100, 0), (160, 60), (260, 160))


@pytest.fixture(scope="module")
def studio():
    """The URL of ``keydance studio CLIP`` started as a user starts it (``--port 0``: a free
    port, read from the line it prints), stopped after the module."""
    if not KEYDANCE.is_file() or not CLIP.is_dir():
        pytest.skip("needs the project venv (make install) and ../shared/data/melody")
    has = subprocess.run([str(PYTHON), "-c", "import fastapi, uvicorn"], check=False, capture_output=True)
    if has.returncode != 0:
        pytest.skip("the project venv lacks the studio extra (make test-blender installs it)")
    proc = subprocess.Popen([str(KEYDANCE), "studio", str(CLIP), "--checkpoint", str(CK), "--port", "0",
                             "--no-browser"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("keydance studio at http://127.0.0.1:"), (line, proc.stderr.read()[-2000:])
        url = line.split()[3]
        end = time.time() + 60
        while True:
            try:
                _get(url + "api/info")
                break
            except (urllib.error.URLError, ConnectionError):
                assert time.time() < end and proc.poll() is None, "the studio did not answer"
                time.sleep(0.2)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def _get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=60) as r:
        return json.loads(r.read())


def _post(url: str, body: dict) -> bytes:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=120) as r:
        return r.read()


def _project(right_arm: float) -> dict:
    keys = [{"clip": "DANCE_C_8", "frame": f, "time": t} for f, t in KEYS]
    keys[0]["segment"] = {"speeds": {"right_arm": right_arm}}
    return {"checkpoint": "melody", "keys": keys}


def _dance(url: str, project: dict) -> np.ndarray:
    answer = json.loads(_post(url + "api/generate?wait=110", {"project": project, "client": "blender-test"}))
    assert answer["state"] == "done", answer
    d = answer["dance"]
    return np.array(d["candidates"][d["pick"]]).reshape(d["frames"], -1, 3)


def test_studio_bvh_imports_in_blender(studio, tmp_path):
    from bpy_extras.io_utils import axis_conversion

    # Three keys; the right arm's slider moved on the first segment: the dance changes there.
    plain, faster = _dance(studio, _project(1.0)), _dance(studio, _project(1.8))
    assert plain.shape == faster.shape == (161, 21, 3)  # the melody skeleton's 21 markers
    moved = np.linalg.norm(faster - plain, axis=-1)
    assert moved[1:60].max() > 1.0, moved[1:60].max()

    bvh, npz = tmp_path / "dance.bvh", tmp_path / "dance.npz"
    bvh.write_bytes(_post(studio + "api/export?format=bvh", _project(1.8)))
    npz.write_bytes(_post(studio + "api/export?format=npz", _project(1.8)))
    with np.load(npz) as z:
        joints, ref = [str(j) for j in z["joints"]], z["positions"]
    assert ref.shape == (161, 21, 3)
    drawn = np.linalg.norm(ref - faster, axis=-1)  # the export is the dance the page draws
    assert drawn.max() < 0.5, drawn.max()  # the page's copy is rounded to 0.1 cm

    # Blender's own importer on the studio's file.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert bpy.ops.import_anim.bvh(filepath=str(bvh)) == {'FINISHED'}
    obj = bpy.context.view_layer.objects.active
    assert obj.type == 'ARMATURE'
    bones = [pb.name for pb in obj.pose.bones]
    # The points skeleton on its BVH rig: the 21 markers and the 9 joints where its branches meet.
    assert len(bones) == 30 and set(joints) <= set(bones), bones
    action = obj.animation_data.action
    first, last = (round(f) for f in action.frame_range)
    assert last - first + 1 == 161, (first, last)

    # The bones' heads (armature space, turned to keydance's Y up) are the studio's joints.
    scene, order, m = bpy.context.scene, [bones.index(j) for j in joints], np.array(
        axis_conversion(from_forward='-Z', from_up='Y').inverted())  # the importer's default axes, undone
    err = []
    for k in range(0, 161, 8):
        scene.frame_set(first + k)
        heads = np.array([list(obj.pose.bones[i].head) for i in order]) @ m.T
        err.append(np.linalg.norm(heads - ref[k], axis=-1).max())
    assert max(err) < 0.05, max(err)
    print(f"studio BVH in Blender: 161 frames, 30 bones, largest marker error {max(err):.4f} cm")
