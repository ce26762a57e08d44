"""keydance studio's API through FastAPI's test client: the page and the OpenAPI document, clips,
generation by segments with the cache, the controls (speeds, drawn path, curve, mirror,
variants), exports read back, project files, and the refusals (each a 4xx with one line of JSON):
path traversal, oversized uploads, malformed project files, unknown checkpoints. Skips where
the ``studio`` extra (FastAPI) is not installed."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
from conftest import MELODY, REPO, needs_data

pytest.importorskip("fastapi")
pytest.importorskip("httpx2" if __import__("importlib").util.find_spec("httpx2") else "httpx")

from fastapi.testclient import TestClient  # noqa: E402

CK = REPO / "checkpoints" / "melody.pt"  # every control optional: it predicts the path
PLAIN = REPO / "checkpoints" / "melody-per-frame-controls.pt"  # needs a path
CLIP = MELODY / "DANCE_C_8"
pytestmark = [needs_data, pytest.mark.skipif(not CK.is_file(), reason="checkpoints/melody.pt not found")]


@pytest.fixture(scope="module")
def client():
    from keydance.studio.server import create_app

    app = create_app([CLIP], [CK, PLAIN], max_upload=4 * 1024 * 1024)
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def clip_positions(client):
    r = client.get("/api/clips/DANCE_C_8")
    assert r.status_code == 200
    d = r.json()
    return np.asarray(d["positions"], float).reshape(d["frames"], -1, 3)


def project(*keys, **kw) -> dict:
    """A project of (frame, time[, segment, mirror]) keys of DANCE_C_8."""
    out = []
    for k in keys:
        frame, t = k[0], k[1]
        key = {"clip": "DANCE_C_8", "frame": frame, "time": t}
        if len(k) > 2 and k[2]:
            key["segment"] = k[2]
        if len(k) > 3:
            key["mirror"] = k[3]
        out.append(key)
    return {"checkpoint": "melody", "keys": out, **kw}


def generate(client, proj, status=200) -> dict:
    r = client.post("/api/generate?wait=60", json={"project": proj, "client": "test"})
    assert r.status_code == status, r.text[:300]
    body = r.json()
    if status == 200:
        assert body["state"] == "done", body
        return body["dance"]
    return body


def positions(dance, k=None) -> np.ndarray:
    c = dance["candidates"][dance["pick"] if k is None else k]
    return np.asarray(c, float).reshape(len(c), -1, 3)


def one_line_error(r, status):
    assert r.status_code == status, r.text[:300]
    body = r.json()
    assert set(body) >= {"error"} and isinstance(body["error"], str)
    assert "\n" not in body["error"] and "Traceback" not in body["error"] and body["error"]
    return body["error"]


# ----------------------------------------------------------------------------- page and docs

def test_page_and_openapi(client):
    r = client.get("/")
    assert r.status_code == 200 and "keydance studio" in r.text and "/static/studio.js" in r.text
    assert client.get("/static/studio.js").status_code == 200
    doc = client.get("/openapi.json").json()
    for path in ("/api/info", "/api/clips", "/api/clips/upload", "/api/generate", "/api/jobs/{job_id}",
                 "/api/export", "/api/project/validate", "/api/checkpoints/{name}"):
        assert path in doc["paths"], path
    assert "Project" in doc["components"]["schemas"]
    info = client.get("/api/info").json()
    assert info["checkpoints"] == ["melody", "melody-per-frame-controls"] and info["parts"][0] == "trunk"


def test_checkpoint_and_clips(client, clip_positions):
    ck = client.get("/api/checkpoints/melody").json()
    assert ck["skeleton"]["name"] == "melody" and len(ck["skeleton"]["joints"]) == 21
    assert ck["serves_predicted_path"] is True
    clips = client.get("/api/clips").json()["clips"]
    assert [c["id"] for c in clips] == ["DANCE_C_8"]
    assert clip_positions.shape == (1271, 21, 3)


# ----------------------------------------------------------------------------- generation

def test_dance_passes_through_the_keys(client, clip_positions):
    d = generate(client, project((100, 0), (200, 100), (260, 160)))
    pos = positions(d)
    assert d["frames"] == 161 and d["key_frames"] == [0, 100, 160] and pos.shape == (161, 21, 3)
    for frame, t in ((100, 0), (200, 100), (260, 160)):
        assert np.abs(pos[t] - clip_positions[frame]).max() < 0.06  # the clip payload is rounded to 0.01 cm
    assert [s["path"] for s in d["segments"]] == ["clip", "clip"]
    assert len(d["trajectory"]) == 161 and len(d["generated_factors"][0]) == 5


def test_only_changed_segments_are_generated_again(client):
    base = project((300, 0), (400, 100), (500, 200), (600, 300))
    first = generate(client, base)
    again = generate(client, base)
    assert again["generated"] == 0 and again["reused"] == 3
    assert np.array_equal(positions(first), positions(again))
    # a slider of segment 2: only segment 2 is generated again
    slid = json.loads(json.dumps(base))
    slid["keys"][1]["segment"] = {"speeds": {"right_arm": 1.6}}
    d = generate(client, slid)
    assert [s["cached"] for s in d["segments"]] == [True, False, True]
    assert not np.allclose(positions(d)[100:201], positions(first)[100:201])
    assert np.array_equal(positions(d)[:101], positions(first)[:101])
    # a key moved in time: the two segments beside it
    moved = json.loads(json.dumps(base))
    moved["keys"][2]["time"] = 210
    d = generate(client, moved)
    assert [s["cached"] for s in d["segments"]] == [True, False, False]
    assert d["frames"] == 301


def test_keys_path_changes_only_nearby_segments(client):
    seg = {"path": "keys"}
    base = project((100, 0, seg), (300, 100, seg), (500, 200, seg), (700, 300, seg), (900, 400, seg))
    generate(client, base)
    moved = json.loads(json.dumps(base))
    moved["keys"][4]["frame"] = 950  # the last key's pose: its segment and the spline of the one before
    d = generate(client, moved)
    assert [s["cached"] for s in d["segments"]] == [True, True, False, False]
    assert all(s["path"] == "keys" for s in d["segments"])


def test_speed_slider_changes_the_dance(client):
    a = generate(client, project((100, 0), (200, 100)))
    b = generate(client, project((100, 0, {"speeds": {"trunk": 2.0, "left_leg": 0.5}}), (200, 100)))
    assert np.abs(positions(a) - positions(b)).max() > 1.0
    ta, tb = np.asarray(a["target_factors"]), np.asarray(b["target_factors"])
    assert np.allclose(tb[1:, 0], 2 * ta[1:, 0], atol=0.02) and np.allclose(tb[1:, 3], 0.5 * ta[1:, 3], atol=0.02)


def test_drawn_path_and_speed_curve(client, clip_positions):
    root = clip_positions[100, 2]
    end = clip_positions[200, 2]
    mid = [(root[0] + end[0]) / 2 + 80.0, (root[2] + end[2]) / 2]
    d = generate(client, project((100, 0, {"path": "drawn", "points": [mid], "curve": [1, 2, 2, 1]}), (200, 100)))
    traj = np.asarray(d["trajectory"])
    assert d["segments"][0]["path"] == "drawn"
    assert np.linalg.norm(traj[:, [0, 2]] - mid, axis=1).min() < 3.0  # it passes through the drawn point
    plain = generate(client, project((100, 0, {"path": "drawn", "points": [mid]}), (200, 100)))
    f_curve, f_plain = np.asarray(d["target_factors"]), np.asarray(plain["target_factors"])
    assert np.allclose(f_curve[50], 2 * f_plain[50], rtol=0.05)  # the curve's middle doubles the speeds


def test_mirrored_key(client, clip_positions):
    from keydance.skeleton import get_skeleton

    skel = get_skeleton("melody")
    d = generate(client, project((100, 0), (200, 100, None, True)))
    pose = positions(d)[100]
    src = clip_positions[200]
    assert np.allclose(pose[skel.root_index], src[skel.root_index], atol=0.06)  # mirrored in place
    lh, rh = skel.index("LeftHand"), skel.index("RightHand")
    # the mirrored left hand is as far from the root as the clip's right hand was
    assert abs(np.linalg.norm(pose[lh] - pose[skel.root_index]) - np.linalg.norm(src[rh] - src[skel.root_index])) < 0.1
    assert d["segments"][0]["path"] == "predicted"  # a mirrored key has no clip path of its own


def test_variants_and_pick(client):
    d = generate(client, project((100, 0), (200, 100), variants=3, pick=2))
    assert len(d["candidates"]) == 3 and d["pick"] == 2
    c = [positions(d, k) for k in range(3)]
    assert np.abs(c[0] - c[1]).max() > 0.5 and np.abs(c[1] - c[2]).max() > 0.5
    for k in range(3):
        assert np.allclose(c[k][[0, 100]], c[0][[0, 100]])  # every variant passes through the keys


def test_job_progress_and_polling(client):
    proj = project((100, 0, {"speeds": {"left_arm": 1.3}}), (150, 50), (200, 100), (250, 150))
    r = client.post("/api/generate", json={"project": proj, "client": "poll"})
    assert r.status_code == 200
    job = r.json()
    assert job["state"] in ("queued", "running", "done") and "job" in job
    for _ in range(600):
        s = client.get(f"/api/jobs/{job['job']}").json()
        assert 0 <= s["done"] <= max(s["total"], 0) or s["state"] == "queued"
        if s["state"] == "done":
            break
        time.sleep(0.05)
    assert s["state"] == "done" and s["total"] == 3 and s["done"] == 3 and s["dance"]["frames"] == 151
    one_line_error(client.get("/api/jobs/nope"), 404)


def test_export_reads_back(client, tmp_path):
    from keydance.io import load_motion

    proj = project((100, 0), (200, 100), (260, 160))
    dance = generate(client, proj)
    for fmt in ("bvh", "npz", "json"):
        r = client.post(f"/api/export?format={fmt}", json=proj)
        assert r.status_code == 200, r.text
        assert f'filename="dance.{fmt}"' in r.headers["content-disposition"]
        path = tmp_path / f"dance.{fmt}"
        path.write_bytes(r.content)
        m = load_motion(path)
        assert m.num_frames == 161
        got = m.select(load_motion(CLIP).skeleton.joints)
        assert np.abs(got - positions(dance)).max() < 0.2, fmt
    one_line_error(client.post("/api/export?format=fbx", json=proj), 422)


def test_upload_bvh_npz_and_melody_zip(client, tmp_path):
    proj = project((100, 0), (200, 100))
    bvh = client.post("/api/export?format=bvh", json=proj).content
    r = client.post("/api/clips/upload", files={"file": ("mine.bvh", bvh, "text/plain")})
    assert r.status_code == 200, r.text
    up = r.json()
    assert up["id"].startswith("upload/mine-") and up["frames"] == 101
    d = generate(client, {"checkpoint": "melody", "keys": [{"clip": up["id"], "frame": 10, "time": 0},
                                                           {"clip": up["id"], "frame": 90, "time": 80}]})
    assert d["frames"] == 81 and d["segments"][0]["path"] == "clip"
    npz = client.post("/api/export?format=npz", json=proj).content
    assert client.post("/api/clips/upload", files={"file": ("mine.npz", npz)}).status_code == 200
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for f in CLIP.iterdir():
            z.write(f, f"DANCE_C_8/{f.name}")
    r = client.post("/api/clips/upload", files={"file": ("DANCE_C_8.zip", buf.getvalue())})
    assert r.status_code == 200, r.text
    assert r.json()["frames"] == 1271
    ids = [c["id"] for c in client.get("/api/clips").json()["clips"]]
    assert up["id"] in ids
    one_line_error(client.post("/api/clips/upload", files={"file": ("notes.txt", b"hello")}), 400)
    one_line_error(client.post("/api/clips/upload", files={"file": ("bad.zip", b"not a zip")}), 400)
    one_line_error(client.post("/api/clips/upload", files={"file": ("bad.bvh", b"HIERARCHY\nnonsense")}), 400)


def test_project_file_round_trip(client):
    proj = project((100, 0, {"path": "drawn", "points": [[10.0, 20.0]], "speeds": {"trunk": 1.5}, "curve": [1, 2]}),
                   (200, 100, None, True), variants=2, pick=1, seed=7, follow=False)
    r = client.post("/api/project/validate", content=json.dumps(proj))
    assert r.status_code == 200, r.text
    back = r.json()
    assert back["format"] == "keydance-studio" and back["version"] == 1
    assert back["keys"][0]["segment"]["speeds"] == {"trunk": 1.5} and back["keys"][1]["mirror"] is True
    assert (back["variants"], back["pick"], back["seed"], back["follow"]) == (2, 1, 7, False)
    # a saved project loads again into the same dance
    assert np.array_equal(positions(generate(client, proj)), positions(generate(client, back)))


def test_project_with_embedded_poses_needs_no_clip(client, clip_positions):
    keys = [{"clip": "elsewhere/GONE", "frame": f, "time": t, "pose": clip_positions[f].tolist(),
             "before": clip_positions[f - 1].tolist()} for f, t in ((100, 0), (200, 100))]
    d = generate(client, {"checkpoint": "melody", "keys": keys})
    assert np.allclose(positions(d)[100], clip_positions[200], atol=0.06)


# ----------------------------------------------------------------------------- refusals

@pytest.mark.parametrize("body,status", [
    (b"{not json", 400),
    (b"\xff\xfe", 400),
    (b"[1, 2]", 400),
    (json.dumps({"format": "something-else", "checkpoint": "melody"}).encode(), 400),
    (json.dumps({"checkpoint": "melody", "keys": [], "colour": "red"}).encode(), 400),
    (json.dumps({"checkpoint": "melody", "keys": [{"clip": "DANCE_C_8", "time": "soon"}]}).encode(), 400),
    (json.dumps({"checkpoint": "melody", "keys": [{"clip": "DANCE_C_8", "time": 0},
                                                  {"clip": "DANCE_C_8", "time": 500}]}).encode(), 400),
    (json.dumps({"checkpoint": "melody", "keys": [{"clip": "DANCE_C_8", "time": 50},
                                                  {"clip": "DANCE_C_8", "time": 10}]}).encode(), 400),
    (json.dumps({"checkpoint": "melody", "variants": 2, "pick": 5}).encode(), 400),
    (json.dumps({"checkpoint": "melody", "keys": [{"clip": "DANCE_C_8", "time": 0,
                                                   "segment": {"speeds": {"tail": 2}}}]}).encode(), 400),
    (json.dumps({"checkpoint": "melody", "keys": [{"clip": "DANCE_C_8", "time": 0,
                                                   "segment": {"speeds": {"trunk": 1e9}}}]}).encode(), 400),
    (b'{"checkpoint": "melody", "keys": [{"clip": "DANCE_C_8", "time": 0, "pose": [[NaN, 0, 0]]}]}', 400),
    (b"[" * 100000 + b"]" * 100000, 400),
    (json.dumps({"checkpoint": "melody-other"}).encode(), 404),
])
def test_malformed_project_files_are_refused(client, body, status):
    one_line_error(client.post("/api/project/validate", content=body), status)


def test_bad_generate_bodies_are_refused(client):
    e = one_line_error(client.post("/api/generate", content=b'{"project": ',
                                   headers={"Content-Type": "application/json"}), 422)
    assert e == "the request body is not valid JSON at character 12", e
    one_line_error(client.post("/api/generate", json={"project": {"keys": []}}), 422)
    one_line_error(client.post("/api/generate", json={"project": project((100, 0))}), 400)  # one key
    one_line_error(client.post("/api/generate", json={"project": project((100, 0), (2000, 100))}), 400)
    one_line_error(client.post("/api/generate", json={"project": project((100, 0, {"path": "predicted"}), (200, 100),
                                                                          checkpoint="melody-per-frame-controls")}),
                   400)  # a model that needs a path cannot predict it
    e = one_line_error(client.post("/api/generate", json={"project": project((100, 0, {"path": "clip"}),
                                                                              (50, 100))}), 400)
    assert "clip" in e
    one_line_error(client.get("/api/nowhere"), 404)


def test_unknown_checkpoints_are_refused(client):
    proj = project((100, 0), (200, 100))
    proj["checkpoint"] = "../checkpoints/melody"
    e = one_line_error(client.post("/api/generate", json={"project": proj}), 404)
    assert "unknown checkpoint" in e
    one_line_error(client.post("/api/export?format=bvh", json=proj), 404)
    one_line_error(client.get("/api/checkpoints/cyprus"), 404)
    one_line_error(client.get("/api/clips/DANCE_C_8?checkpoint=nope"), 404)


@pytest.mark.parametrize("url", [
    "/api/clips/..%2F..%2F..%2Fetc%2Fpasswd",
    "/api/clips/DANCE_C_8%2F..%2F..%2FDANCE_R_7",
    "/api/clips/DANCE_C_8/%2e%2e/%2e%2e/DANCE_R_7",
    "/api/clips/%2Fetc%2Fpasswd",
    "/api/clips/DANCE_C_8%2F.%2Fskeletons.json",
])
def test_path_traversal_is_refused(client, url):
    one_line_error(client.get(url), 403)


def test_path_traversal_in_a_project_is_refused(client):
    proj = project((100, 0), (200, 100))
    proj["keys"][1]["clip"] = "DANCE_C_8/../../DANCE_R_7"
    assert "outside" in one_line_error(client.post("/api/generate", json={"project": proj}), 403)


def test_links_out_of_a_root_are_refused(tmp_path):
    from keydance.studio.server import create_app

    root = tmp_path / "clips"
    root.mkdir()
    (root / "outside").symlink_to(MELODY / "DANCE_R_7", target_is_directory=True)
    with TestClient(create_app([root], [CK])) as c:
        one_line_error(c.get("/api/clips/clips/outside"), 403)
        one_line_error(c.get("/api/clips/clips/missing"), 404)


def test_oversized_uploads_are_refused(tmp_path):
    from keydance.studio.server import create_app

    with TestClient(create_app([CLIP], [CK], max_upload=1000)) as c:
        e = one_line_error(c.post("/api/clips/upload", files={"file": ("big.bvh", b"x" * 400_000)}), 413)
        assert "limit" in e
        # streamed without a length: refused as it arrives
        def chunks():
            for _ in range(100):
                yield b"y" * 10_000
        one_line_error(c.post("/api/clips/upload", content=chunks(),
                              headers={"Content-Type": "multipart/form-data; boundary=x"}), 413)
        # a zip that would unpack far beyond the cap
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("DANCE/skeletons.json", b"0" * 200_000)
        assert len(buf.getvalue()) < 1000
        one_line_error(c.post("/api/clips/upload", files={"file": ("bomb.zip", buf.getvalue())}), 413)
    with TestClient(create_app([CLIP], [CK])) as c:
        one_line_error(c.post("/api/project/validate", content=b" " * (5 * 1024 * 1024)), 413)


def test_zip_with_paths_outside_is_refused(client):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("../evil/skeletons.json", b"{}")
    one_line_error(client.post("/api/clips/upload", files={"file": ("evil.zip", buf.getvalue())}), 400)


def test_other_hosts_and_sites_are_refused(tmp_path):
    from keydance.studio.server import create_app

    with TestClient(create_app([CLIP], [CK], allowed_hosts=["127.0.0.1", "localhost"]),
                    base_url="http://127.0.0.1") as c:
        assert c.get("/api/info").status_code == 200
        one_line_error(c.get("/api/info", headers={"Host": "attacker.example"}), 403)
        one_line_error(c.get("/api/info", headers={"Origin": "http://attacker.example"}), 403)
        assert c.get("/api/info", headers={"Origin": "http://127.0.0.1"}).status_code == 200


# ----------------------------------------------------------------------------- the command

def test_studio_command_serves_on_the_loopback(tmp_path):
    import urllib.request

    p = subprocess.Popen([sys.executable, "-m", "keydance", "studio", str(CLIP), "--checkpoint", str(CK),
                          "--port", "0", "--no-browser"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=tmp_path)
    try:
        line = p.stdout.readline()
        assert line.startswith("keydance studio at http://127.0.0.1:"), line + p.stderr.read()
        url = line.split()[3]
        with urllib.request.urlopen(url + "api/info", timeout=20) as r:
            assert json.load(r)["checkpoints"] == ["melody"]
    finally:
        p.terminate()
        p.wait(timeout=20)


def test_studio_command_warns_off_the_loopback(capsys):
    from keydance.cli.app import main

    # TEST-NET-1 is not this machine's, so the bind fails (in one line) after the warning
    code = main(["studio", str(CLIP), "--checkpoint", str(CK), "--host", "192.0.2.1", "--port", "0", "--no-browser"])
    err = capsys.readouterr().err
    assert "warning: --host 192.0.2.1 is not the loopback" in err
    assert code == 2 and err.strip().splitlines()[-1].startswith("keydance: error: cannot listen on 192.0.2.1")
    assert main(["studio", "--checkpoint", str(REPO / "nope.pt"), "--no-browser"]) == 2


def test_studio_command_refuses_a_damaged_checkpoint_at_start(tmp_path, capsys):
    from keydance.cli.app import main

    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    assert main(["studio", str(CLIP), "--checkpoint", str(bad), "--port", "0", "--no-browser"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"keydance: error: {bad}") and "checkpoint" in err[0], err
