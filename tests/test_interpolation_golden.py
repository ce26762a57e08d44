"""The evaluation protocol pinned by the interpolation baseline's figures (SPEC section 7), plus
small synthetic checks of the baseline itself."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from keydance.baselines.interpolation import interpolate, interpolate_batch, predict, slerp_xyzw
from keydance.errors import KeydanceError
from keydance.evaluate.protocol import LENGTHS, evaluate_method, window_starts
from keydance.evaluate.report import format_markdown, to_json
from keydance.motion import Motion
from keydance.rotations import euler_to_quat_xyzw
from keydance.skeleton import get_skeleton

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
AUTHORS = DATA / "cyprus" / "authors-23joint"

# The independent scorer's figures (SPEC section 7) at N = 10, 50, 100, 150.
GOLDEN_LRP = (16.99, 81.20, 106.21, 115.74)
GOLDEN_AVF = (0.72, 0.29, 0.17, 0.10)
GOLDEN_COUNT = (89, 84, 78, 72)  # windows pooled over the three clips


@pytest.fixture(scope="module")
def authors_result():
    if not AUTHORS.is_dir():
        pytest.skip(f"data not found at {AUTHORS}")
    from keydance.io import load_motion

    clips = [load_motion(p) for p in sorted(AUTHORS.glob("*.bvh"))]
    assert len(clips) == 3 and all(c.skeleton.name == "cyprus" for c in clips)
    return evaluate_method(predict, clips, LENGTHS)


@pytest.mark.parametrize("i,n", list(enumerate(LENGTHS)))
def test_golden_interpolation_figures(authors_result, i, n):
    m = authors_result["lengths"][n]
    assert m["count"] == GOLDEN_COUNT[i]
    assert m["LRP"] == pytest.approx(GOLDEN_LRP[i], rel=0.02)
    # AVF is a share of 72..89 transitions, printed to two decimals: 0.10 at N = 150 is 7/72 =
    # 0.097, and no count is within 2% of 0.10, so the band is 2% or the printed rounding.
    assert m["AVF"] == pytest.approx(GOLDEN_AVF[i], rel=0.02, abs=0.005)
    assert round(m["AVF"], 2) == GOLDEN_AVF[i]
    assert m["ART"] == 1.0
    # Keyframes are reproduced exactly and bones keep their lengths under slerp + FK.
    assert m["key_error"] < 1e-6 and m["bone_error"] < 1e-6


def test_golden_average_and_reports(authors_result):
    avg = authors_result["average"]
    assert avg["LRP"] == pytest.approx(np.mean(GOLDEN_LRP), rel=0.02)
    assert avg["count"] == sum(GOLDEN_COUNT)
    table = format_markdown({"interpolation": authors_result})
    assert "| interpolation | 16.99 | 81.20 | 106.21 | 115.74 |" in table
    assert '"LRP"' in to_json({"interpolation": authors_result})


def test_window_starts():
    assert window_starts(885, 10).tolist()[:3] == [0, 25, 50]
    assert window_starts(885, 10)[-1] + 10 + 1 < 885
    assert len(window_starts(885, 10)) + len(window_starts(600, 10)) + len(window_starts(750, 10)) == 89
    assert len(window_starts(12, 10)) == 1 and len(window_starts(11, 10)) == 0


# ----- synthetic checks -----

def _toy_motion(T: int = 30, seed: int = 0) -> Motion:
    """A cyprus-skeleton clip with random local rotations and a root that wanders."""
    skel = get_skeleton("cyprus")
    rng = np.random.default_rng(seed)
    J = skel.num_joints
    offsets = rng.normal(0, 10, (J, 3))
    offsets[skel.index("LeftUpLeg")] = (10, -5, 0)
    offsets[skel.index("RightUpLeg")] = (-10, -5, 0)
    rot = euler_to_quat_xyzw(rng.uniform(-40, 40, (T, J, 3)), "ZXY")
    tr = np.broadcast_to(offsets, (T, J, 3)).copy()
    tr[:, 0] = np.cumsum(rng.normal(0, 2, (T, 3)), axis=0) + (0, 90, 0)
    return Motion(list(skel.joints), np.array(skel.parents), 30.0, rotations=rot, translations=tr,
                  offsets=offsets, skeleton=skel)


def test_interpolation_keyframes_and_root():
    m = _toy_motion()
    gt = m.positions
    out = interpolate_batch(m, [0, 5, 12], 10)
    assert out.shape == (3, 11, m.num_joints, 3)
    for b, k1 in enumerate((0, 5, 12)):
        np.testing.assert_allclose(out[b, 0], gt[k1], atol=1e-9)
        np.testing.assert_allclose(out[b, -1], gt[k1 + 10], atol=1e-9)
        np.testing.assert_allclose(out[b, :, 0], gt[k1 : k1 + 11, 0], atol=1e-9)  # the given trajectory
    np.testing.assert_allclose(interpolate(m, 5, 10), out[1])
    np.testing.assert_allclose(predict(m, [(0, 10), (5, 10), (12, 10)]), out)
    with pytest.raises(KeydanceError):
        predict(m, [(0, 10), (0, 5)])
    with pytest.raises(KeydanceError):
        interpolate(m, 25, 10)


def test_slerp_halfway():
    q0 = euler_to_quat_xyzw(np.array([[[0.0, 0.0, 0.0]]]), "ZXY")
    q1 = euler_to_quat_xyzw(np.array([[[0.0, 0.0, 90.0]]]), "ZXY")  # 90 degrees about Y
    mid = slerp_xyzw(q0, -q1, np.array([0.5]))[0, 0, 0]  # -q1: the same rotation, other sign
    np.testing.assert_allclose(np.abs(mid), [0, np.sin(np.pi / 8), 0, np.cos(np.pi / 8)], atol=1e-12)


def test_position_only_interpolation_turns_the_short_way():
    m = _toy_motion()
    skel = m.skeleton
    pts = Motion.from_positions(m.positions, m.joints, m.parents, m.fps, skeleton=skel)
    out = interpolate_batch(pts, [3], 8)[0]
    np.testing.assert_allclose(out[0], m.positions[3], atol=1e-9)
    np.testing.assert_allclose(out[-1], m.positions[11], atol=1e-9)
    np.testing.assert_allclose(out[:, 0], m.positions[3:12, 0], atol=1e-9)
    # A pose turned from +170 to -170 degrees passes through 180, not through 0.
    from keydance.features import facing_angle
    from keydance.rotations import rotate_y

    pose = m.positions[0] - m.positions[0, 0]
    pose = rotate_y(pose, -facing_angle(pose, skel))  # facing +Z
    frames = np.stack([rotate_y(pose, np.deg2rad(a)) for a in np.linspace(170, 190, 5)])
    turn = Motion.from_positions(frames, m.joints, m.parents, m.fps, skeleton=skel)
    mid = interpolate_batch(turn, [0], 4)[0, 2]
    assert abs(np.rad2deg(facing_angle(mid, skel)) % 360 - 180) < 1e-6


def test_evaluate_plugs_in_any_method(tmp_path):
    import json

    from keydance.evaluate.protocol import evaluate_methods, run_evaluation
    from keydance.io import save_motion

    m = _toy_motion(T=40)
    gt = m.positions

    def oracle(motion, requests):
        return np.stack([gt[k1 : k1 + n + 1] for k1, n in requests])

    res = evaluate_methods({"oracle": oracle, "interpolation": predict}, [m], (5, 10), stride=7)
    assert res["oracle"]["lengths"][5]["count"] == len(window_starts(40, 5, 7)) == 5
    assert res["oracle"]["average"]["LRP"] == pytest.approx(0, abs=1e-9)
    assert res["oracle"]["average"]["AVF"] == 1.0
    assert res["interpolation"]["average"]["LRP"] > 1
    with pytest.raises(KeydanceError, match="shape"):
        evaluate_method(lambda motion, req: oracle(motion, req)[:, :-1], [m], (5,))

    save_motion(m, tmp_path / "toy.bvh")
    out = run_evaluation([tmp_path], lengths=(5, 10), json_path=tmp_path / "r.json",
                         markdown_path=tmp_path / "r.md")
    assert out["results"]["interpolation"]["lengths"][10]["count"] == len(window_starts(40, 10))
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["results"]["interpolation"]["lengths"]["10"]["ART"] == 1.0
    assert (tmp_path / "r.md").read_text().startswith("| LRP (cm) | 5 | 10 | avg |")
