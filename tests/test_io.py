"""Readers and writers: the Cyprus oracle, melody, BVH round trips, synthetic BVH fixtures,
joint removal and skeleton recognition."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from conftest import (
    BANDAI_DANCE,
    CYPRUS_23,
    CYPRUS_CLIPS,
    CYPRUS_RAW,
    FINGERS,
    MELODY,
    REPO,
    chain_bvh_text,
    needs_data,
)

from keydance.errors import KeydanceError
from keydance.io import bvh, load_motion, save_motion

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


# ----- 1. the authors' 23-joint files are an oracle for reading raw BVH and removing fingers -----

@needs_data
@pytest.mark.parametrize("clip", CYPRUS_CLIPS)
def test_raw_cyprus_without_fingers_reproduces_authors_file(clip):
    raw = load_motion(CYPRUS_RAW / f"{clip}.bvh", drop_joints=FINGERS)
    authors = load_motion(CYPRUS_23 / f"{clip}.bvh")
    assert raw.joints == authors.joints
    assert len(raw.joints) == 24  # Hips + 23
    assert np.array_equal(raw.parents, authors.parents)
    assert raw.positions.shape == authors.positions.shape
    err = np.abs(raw.positions - authors.positions).max()
    assert err < 1e-3, f"{clip}: max joint position error {err} cm"


@needs_data
def test_raw_cyprus_has_54_joints_with_six_channels():
    motion = bvh.load(CYPRUS_RAW / "Sophie_Sad.bvh")
    assert motion.num_joints == 54
    assert motion.has_position_channels.all()
    assert motion.num_frames == 600
    assert motion.fps == pytest.approx(30.0, rel=1e-5)


# ----- 2. melody: center + skeletons for the kept points -----

@needs_data
@pytest.mark.parametrize("dance", ["DANCE_C_2", "DANCE_W_24"])
def test_melody_loader_is_center_plus_skeletons(dance):
    folder = MELODY / dance
    doc = json.loads((folder / "skeletons.json").read_text())
    toml = tomllib.loads((REPO / "keydance" / "skeletons" / "melody.toml").read_text())
    columns = [entry[2] for entry in toml["joints"]]
    assert sorted(columns) == list(range(21))
    center = np.array(doc["center"], dtype=np.float64)  # (T, 3)
    points = np.array(doc["skeletons"], dtype=np.float64)  # (T, 23, 3)
    expected = center[:, None, :] + points[:, columns, :]
    motion = load_motion(folder)
    assert motion.joints == [entry[0] for entry in toml["joints"]]
    assert motion.num_frames == doc["length"]
    assert motion.fps == 25.0
    assert not motion.has_rotations
    assert np.array_equal(motion.positions, expected)


# ----- 4. BVH read -> write -> read -----

ROUND_TRIP_FILES = [CYPRUS_RAW / f"{c}.bvh" for c in CYPRUS_CLIPS] + [BANDAI_DANCE]


@needs_data
@pytest.mark.parametrize("path", ROUND_TRIP_FILES, ids=lambda p: p.stem)
def test_bvh_write_read_round_trip(path, tmp_path):
    first = load_motion(path)
    out = tmp_path / "again.bvh"
    save_motion(first, out, inputs=[path])
    second = load_motion(out)
    assert second.joints == first.joints
    assert np.array_equal(second.parents, first.parents)
    assert second.num_frames == first.num_frames
    assert second.fps == pytest.approx(first.fps, rel=1e-6)
    assert second.channel_orders == first.channel_orders
    err = np.abs(second.positions - first.positions).max()
    assert err < 1e-4, f"{path.name}: round trip moved a joint by {err} cm"


# ----- 6. synthetic BVH: rotation orders, position channels off the root, End Sites, CRLF, tabs -----

# Hand-computed FK of frame 1 (v_parent = R v_local, R of an intrinsic order = product in order):
#   Root: (1, 2, 3), R_root = Rz(90), which maps +Y to -X and +X to +Y.
#   Mid  = Root + Rz90 (0, 10, 0) = (-9, 2, 3); Side = Root + Rz90 (3, 0, 0) = (1, 5, 3).
#   Tip's position channels (0, 0, 4) replace its OFFSET; R_tip = Rx(90).
#   YXZ on Mid: R_mid = Ry90 Rx90.  Tip  = Mid + Rz90 Ry90 Rx90 (0,0,4) = Mid + (4, 0, 0)  = (-5, 2, 3)
#                                   Tip2 = Tip + Rz90 Ry90 Rx90 Rx90 (0,0,1) = Tip + (0,-1,0) = (-5, 1, 3)
#   XYZ on Mid: R_mid = Rx90 Ry90.  Tip  = Mid + Rz90 Rx90 Ry90 (0,0,4) = Mid + (0, 4, 0)  = (-9, 6, 3)
#                                   Tip2 = Tip + Rz90 Rx90 Ry90 Rx90 (0,0,1) = Tip + (0,0,-1) = (-9, 6, 2)
FRAME0 = {"Root": (0, 0, 0), "Mid": (0, 10, 0), "Tip": (0, 15, 0), "Tip2": (0, 15, 1), "Side": (3, 0, 0)}
CASES = {
    "YXZ": ("Yrotation Xrotation Zrotation",
            {"Root": (1, 2, 3), "Mid": (-9, 2, 3), "Tip": (-5, 2, 3), "Tip2": (-5, 1, 3), "Side": (1, 5, 3)}),
    "XYZ": ("Xrotation Yrotation Zrotation",
            {"Root": (1, 2, 3), "Mid": (-9, 2, 3), "Tip": (-9, 6, 3), "Tip2": (-9, 6, 2), "Side": (1, 5, 3)}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_synthetic_bvh_matches_hand_computed_fk(case, tmp_path):
    channels, frame1 = CASES[case]
    path = tmp_path / "chain.bvh"
    path.write_bytes(chain_bvh_text(channels).encode())
    assert b"\r\n" in path.read_bytes() and b"\t" in path.read_bytes()
    motion = load_motion(path)
    assert motion.joints == ["Root", "Mid", "Tip", "Tip2", "Side"]
    assert motion.parents.tolist() == [-1, 0, 1, 2, 0]
    assert motion.channel_orders == ["XYZ", case, "ZYX", "ZXY", "ZXY"]
    assert motion.has_position_channels.tolist() == [True, False, True, False, False]
    assert motion.fps == pytest.approx(25.0)
    assert set(motion.end_sites) == {3, 4}
    np.testing.assert_allclose(motion.end_sites[3], [0, 0, 2])
    np.testing.assert_allclose(motion.end_sites[4], [1, 0, 0])
    for t, expected in enumerate([FRAME0, frame1]):
        for name, xyz in expected.items():
            np.testing.assert_allclose(motion.positions[t, motion.joints.index(name)], xyz, atol=1e-9,
                                       err_msg=f"{case} frame {t} joint {name}")


def test_synthetic_bvh_round_trip_keeps_orders_and_position_channels(tmp_path):
    path = tmp_path / "chain.bvh"
    path.write_bytes(chain_bvh_text("Yrotation Xrotation Zrotation").encode())
    motion = load_motion(path)
    out = tmp_path / "out.bvh"
    save_motion(motion, out, inputs=[path])
    again = load_motion(out)
    assert again.channel_orders == motion.channel_orders
    assert again.has_position_channels.tolist() == motion.has_position_channels.tolist()
    np.testing.assert_allclose(again.positions, motion.positions, atol=1e-5)
    np.testing.assert_allclose(again.end_sites[3], [0, 0, 2])


def _random_chain_bvh(path, frames: int = 40, seed: int = 0) -> None:
    """Root -> A (YXZ) -> B (XZY, position channels) -> C (ZYX) -> D (YZX); Root -> E (ZXY)."""
    rng = np.random.default_rng(seed)
    spec = [  # name, depth, offset, channels
        ("ROOT Root", 0, (1, 90, 2), "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"),
        ("JOINT A", 1, (0, 10, 0), "3 Yrotation Xrotation Zrotation"),
        ("JOINT B", 2, (4, 8, -1), "6 Xposition Yposition Zposition Xrotation Zrotation Yrotation"),
        ("JOINT C", 3, (0, 0, 7), "3 Zrotation Yrotation Xrotation"),
        ("JOINT D", 4, (2, 3, 1), "3 Yrotation Zrotation Xrotation"),
    ]
    lines = ["HIERARCHY"]
    for head, depth, off, chans in spec:
        pad = "  " * depth
        lines += [pad + head, pad + "{", f"{pad}  OFFSET {off[0]} {off[1]} {off[2]}", f"{pad}  CHANNELS {chans}"]
    lines += ["        End Site", "        {", "          OFFSET 0 1 0", "        }"]
    for depth in range(4, 0, -1):
        lines.append("  " * depth + "}")
    lines += ["  JOINT E", "  {", "    OFFSET -3 0 0", "    CHANNELS 3 Zrotation Xrotation Yrotation",
              "    End Site", "    {", "      OFFSET -1 0 0", "    }", "  }", "}"]
    rows = []
    for _ in range(frames):
        root = np.r_[rng.normal(0, 20, 3), rng.uniform(-180, 180, 3)]
        a = rng.uniform(-120, 120, 3)
        b = np.r_[np.array([4, 8, -1]) + rng.normal(0, 2, 3), rng.uniform(-120, 120, 3)]
        c, d, e = (rng.uniform(-120, 120, 3) for _ in range(3))
        rows.append(" ".join(f"{v:.6f}" for v in np.r_[root, a, b, c, d, e]))
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333"] + rows
    path.write_text("\n".join(lines) + "\n")


def test_drop_middle_joint_keeps_global_positions_and_rotations(tmp_path):
    path = tmp_path / "random.bvh"
    _random_chain_bvh(path)
    full = load_motion(path)
    assert full.joints == ["Root", "A", "B", "C", "D", "E"]
    dropped = full.drop_joints(["B"])
    assert dropped.joints == ["Root", "A", "C", "D", "E"]
    assert dropped.parents.tolist() == [-1, 0, 1, 2, 0]
    keep = [full.joints.index(n) for n in dropped.joints]
    np.testing.assert_allclose(dropped.positions, full.positions[:, keep], atol=1e-9)
    np.testing.assert_allclose(dropped.global_rotations(), full.global_rotations()[:, keep], atol=1e-9)
    # C now hangs from A at a moving offset: it must get position channels when written out.
    assert dropped.has_position_channels[dropped.joints.index("C")]
    out = tmp_path / "dropped.bvh"
    save_motion(dropped, out)
    again = load_motion(out)
    assert again.joints == dropped.joints
    np.testing.assert_allclose(again.positions, full.positions[:, keep], atol=1e-4)


def test_drop_two_nonadjacent_middle_joints(tmp_path):
    path = tmp_path / "random.bvh"
    _random_chain_bvh(path, seed=3)
    full = load_motion(path)
    dropped = load_motion(path, drop_joints="^(A|C)$")
    assert dropped.joints == ["Root", "B", "D", "E"]
    assert dropped.parents.tolist() == [-1, 0, 1, 0]
    keep = [full.joints.index(n) for n in dropped.joints]
    np.testing.assert_allclose(dropped.positions, full.positions[:, keep], atol=1e-9)
    np.testing.assert_allclose(dropped.global_rotations(), full.global_rotations()[:, keep], atol=1e-9)


def test_dropping_the_root_is_refused(tmp_path):
    path = tmp_path / "random.bvh"
    _random_chain_bvh(path, frames=3)
    with pytest.raises(KeydanceError, match="root"):
        load_motion(path).drop_joints(["Root"])


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation", 1),
     r":17: CHANNELS says 3 but lists 2"),
    (lambda t: t.replace("Frames: 2", "Frames: 3"), r"header says 3 frames but the file has 2 rows"),
    (lambda t: t.replace("1 2 3 0 0 90", "1 2 x 0 0 90"), r":39: expected a number, found 'x'"),
    (lambda t: t.replace("1 2 3 0 0 90\t", "1 2 3 0 0\t"), r":39: expected 21 values per frame, found 20"),
    (lambda t: t.replace("OFFSET 0 10 0", "OFFSET 0 10"), r":8: OFFSET needs three numbers"),
    (lambda t: t.split("MOTION")[0], r"no MOTION section"),
])
def test_bad_bvh_names_file_and_line(tmp_path, edit, message):
    path = tmp_path / "bad.bvh"
    path.write_text(edit(chain_bvh_text("Yrotation Xrotation Zrotation")))
    with pytest.raises(KeydanceError, match=message) as info:
        load_motion(path)
    assert str(path) in str(info.value)


# ----- 7. skeleton recognition (the CLI side, --skeleton and KEYDANCE_SKELETONS, is in test_cli) -----

@needs_data
@pytest.mark.parametrize("path, name", [
    (CYPRUS_RAW / "Sophie_Sad.bvh", "cyprus"),
    (CYPRUS_23 / "Sophie_Sad.bvh", "cyprus"),
    (BANDAI_DANCE, "bandai"),
    (MELODY / "DANCE_W_24", "melody"),
], ids=["cyprus-raw", "cyprus-authors", "bandai", "melody"])
def test_skeleton_is_recognised(path, name):
    assert load_motion(path).skeleton.name == name


def test_unknown_joint_names_give_no_skeleton(tmp_path):
    path = tmp_path / "chain.bvh"
    path.write_text(chain_bvh_text("Yrotation Xrotation Zrotation"))
    assert load_motion(path).skeleton is None
