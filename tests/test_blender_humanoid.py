"""The Blender add-on's humanoid bone tables and its melody points, read without Blender (the
modules need no bpy): each naming convention's bones map to the body's joints, a bone map wins,
too few bones are named, and a humanoid's joints make melody points of the melody data's build."""

from __future__ import annotations

import importlib.util
import sys
import types

import numpy as np
import pytest

from conftest import REPO, needs_data

ADDON = REPO / "blender" / "keydance_blender"


def _module(name: str):
    """blender/keydance_blender/<name>.py without the package's __init__ (which needs bpy)."""
    pkg = "keydance_blender_plain"
    if pkg not in sys.modules:
        mod = types.ModuleType(pkg)
        mod.__path__ = [str(ADDON)]
        sys.modules[pkg] = mod
    full = f"{pkg}.{name}"
    if full not in sys.modules:
        spec = importlib.util.spec_from_file_location(full, ADDON / f"{name}.py")
        sys.modules[full] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[full])
    return sys.modules[full]


def _rig(table: dict[str, str], spine: list[str], extra: dict[str, str]):
    """(bones, parents) of a humanoid named by ``table`` (joint -> bone), with ``spine`` bones between
    the hips and the shoulders and ``extra`` bones ({bone: parent bone})."""
    j = table
    parents = {j["Hips"]: None}
    chain = [j["Hips"], *spine]
    for a, b in zip(chain, chain[1:]):
        parents[b] = a
    for side in ("Left", "Right"):
        for limb, parent in (("UpLeg", j["Hips"]), ("Leg", j[side + "UpLeg"]), ("Foot", j[side + "Leg"]),
                             ("ToeBase", j[side + "Foot"]), ("Shoulder", chain[-1]), ("Arm", j[side + "Shoulder"]),
                             ("ForeArm", j[side + "Arm"]), ("Hand", j[side + "ForeArm"])):
            parents[j[side + limb]] = parent
    parents[j["Neck"]], parents[j["Head"]] = chain[-1], j["Neck"]
    parents.update(extra)
    return list(parents), parents


@pytest.mark.parametrize("convention", ["Mixamo", "Rigify", "Unreal mannequin", "BVH"])
def test_each_convention_maps_without_a_bone_map(convention):
    h = _module("humanoid")
    table = h.TABLES[convention]
    spine = [f"{convention}-spine{i}" for i in range(3)]
    hand = table["LeftHand"]
    bones, parents = _rig(table, spine, {"finger1": hand, "finger2": "finger1", "ik_ctrl": None})
    m = h.map_bones(bones, parents, "rig")
    h.check_mapping(m, "rig")
    assert m.convention == convention and m.missing == []
    assert m.joints == table
    assert m.spine == spine
    assert m.left_alone(bones) == ["finger1", "finger2", "ik_ctrl"]


def test_mixamo_prefixes_and_a_bone_map_that_wins():
    h = _module("humanoid")
    table = {j: b.replace("mixamorig:", "mixamorig7:") for j, b in h.TABLES["Mixamo"].items()}
    bones, parents = _rig(table, ["s1"], {})
    m = h.map_bones(bones, parents, "rig")
    assert m.convention == "Mixamo" and m.joints["LeftHand"] == "mixamorig7:LeftHand"
    m = h.map_bones(bones, parents, "rig", {"s1": "Head"})  # {bone: joint}
    assert m.joints["Head"] == "s1" and "bone map" in m.convention


def test_too_few_and_not_humanoid():
    h = _module("humanoid")
    table = dict(h.TABLES["Mixamo"])
    bones, parents = _rig(table, ["s1"], {})
    renamed = [b if b not in (table["LeftHand"], table["RightFoot"]) else b + "_prop" for b in bones]
    parents = {renamed[bones.index(b)]: (renamed[bones.index(p)] if p else None) for b, p in parents.items()}
    m = h.map_bones(renamed, parents, "rig")
    assert m.missing == ["LeftHand", "RightFoot"]
    with pytest.raises(h.FillError, match="too few humanoid bones.*LeftHand, RightFoot"):
        h.check_mapping(m, "rig")
    with pytest.raises(h.FillError, match="'crane' is not a humanoid armature"):
        h.map_bones(["Bone", "Bone.001", "Bone.002"], {"Bone": None, "Bone.001": "Bone", "Bone.002": "Bone.001"},
                    "crane")


@needs_data
def test_melody_points_of_a_humanoid_have_the_melody_build():
    """The Cyprus clip's joints as melody points: the bones the markers add (forearm, heel, head) are
    within a few cm of the melody data's medians."""
    from keydance.io import load_motion
    from keydance.kinematics import median_bone_lengths

    mk = _module("markers")
    cy = load_motion(REPO.parent / "shared" / "data" / "cyprus" / "authors-23joint" / "Andria_Afraid_v1.bvh")
    pts = mk.to_melody({j: cy.select([j])[:, 0] for j in cy.skeleton.joints})
    mel = load_motion(REPO.parent / "shared" / "data" / "melody" / "DANCE_C_8")
    skel = mel.skeleton
    ours = dict(zip(skel.bones[:, 0].tolist(), median_bone_lengths(pts, skel)))
    theirs = dict(zip(skel.bones[:, 0].tolist(), median_bone_lengths(mel.select(skel.joints), skel)))
    for name in ("LeftHeel", "RightHeel", "HeadBack"):
        j = skel.joints.index(name)
        assert abs(ours[j] - theirs[j]) < 4.0, (name, ours[j], theirs[j])
    assert list(skel.parents) == mk.MELODY_PARENTS and list(skel.joints) == mk.MELODY_JOINTS
    assert np.isfinite(pts).all() and pts.shape == (cy.num_frames, 21, 3)


def test_scores_by_the_nearest_gap(tmp_path):
    """The add-on's scores file: each route's score at the measured gap nearest the armature's."""
    models = _module("models")
    path = tmp_path / "scores.toml"
    path.write_text('[[score]]\nmodel = "m.pt"\nroute = "direct"\narmature = "cyprus"\n'
                    "gaps = [30, 60, 120]\nscores = [1.1, 0.9, 0.8]\n")
    scores = models.load_scores(str(path))
    by_gap = scores["m.pt", "direct", "cyprus"]
    assert [models.score_at(by_gap, g) for g in (5, 40, 45, 100, 400)] == [1.1, 1.1, 0.9, 0.8, 0.8]
    assert models.score_at(None, 60) is None and models.load_scores(str(tmp_path / "none.toml")) == {}
    shipped = models.load_scores()  # the benchmark's, shipped with the add-on
    assert {k[2] for k in shipped} == {"melody", "cyprus", "humanoid"}
    assert all(len(v) == 3 and all(0.2 < s < 3.0 for s in v.values()) for v in shipped.values())


@needs_data
def test_cyprus_joints_of_a_humanoid_spine():
    """The Cyprus clip's own hips-to-neck chain as a rig's spine: its five spine joints come back
    where they are (the fractions are the Cyprus skeleton's)."""
    from keydance.io import load_motion

    mk = _module("markers")
    cy = load_motion(REPO.parent / "shared" / "data" / "cyprus" / "authors-23joint" / "Sophie_Sad.bvh")
    p = {j: cy.select([j])[:, 0] for j in cy.skeleton.joints}
    spine = cy.select(["Hips", "Spine", "Spine2", "Spine4", "Neck"])  # a rig with three spine bones
    pts = mk.to_cyprus(p, spine)
    assert pts.shape == (cy.num_frames, 24, 3)
    assert np.allclose(pts, cy.select(mk.CYPRUS_JOINTS)[:, :], atol=3.0)
    full = mk.to_cyprus(p, cy.select(["Hips", "Spine", "Spine1", "Spine2", "Spine3", "Spine4", "Neck"]))
    assert np.abs(full - cy.select(mk.CYPRUS_JOINTS)).max() < 0.05
