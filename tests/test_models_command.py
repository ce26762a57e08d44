"""``keydance models``: the shipped models' folder (beside the installed package, wherever the
command is run from) and each model's facts, as text and as JSON, which the Blender add-on reads."""

from __future__ import annotations

import json

import pytest
from conftest import REPO, run_cli

CHECKPOINTS = REPO / "checkpoints"
PLAIN = CHECKPOINTS / "melody-per-frame-controls.pt"
FIELDS = {"path", "name", "version", "skeleton", "family", "levels", "predicts_path"}


@pytest.fixture(scope="module")
def shipped():
    """``keydance models --json`` run from a folder outside the repository."""
    if not any(CHECKPOINTS.glob("*.pt")):
        pytest.skip("no shipped models")
    return json.loads(_ok("models", "--json", cwd="/").stdout)


def _ok(*args, cwd=None):
    done = run_cli(*args, cwd=cwd)
    assert done.returncode == 0, done.stderr
    return done


def test_the_shipped_folder_is_beside_the_package(shipped):
    from keydance.cli.models import shipped_folder
    from keydance.demo import DEFAULT_CHECKPOINT

    assert shipped_folder() == DEFAULT_CHECKPOINT.parent == CHECKPOINTS  # the editable install's checkout
    assert shipped["folder"] == str(CHECKPOINTS.resolve())
    assert [m["name"] for m in shipped["models"]] == sorted(p.name for p in CHECKPOINTS.glob("*.pt"))


def test_each_model_is_described(shipped):
    from keydance.synthesis.levels import LEVELS, serves
    from keydance.synthesis.pipeline import load_model

    by_name = {m["name"]: m for m in shipped["models"]}
    for m in shipped["models"]:
        assert set(m) == FIELDS, m
        assert m["path"] == str((CHECKPOINTS / m["name"]).resolve())
        net, skel, ck = load_model(m["path"])
        assert m["skeleton"] == skel.name and m["version"] == ck.get("version")
        assert m["levels"] == [lv for lv in LEVELS if serves(net, lv)]
        assert m["predicts_path"] == serves(net, "keys") == ("keys" in m["levels"])
    assert by_name["melody.pt"]["skeleton"] == "melody" and by_name["cyprus.pt"]["skeleton"] == "cyprus"
    assert by_name["cyprus.pt"]["predicts_path"] is False  # a paper network takes every control


def test_text_lists_the_folder_and_the_models(shipped):
    out = _ok("models", cwd="/").stdout.splitlines()
    assert out[0] == f"models folder: {CHECKPOINTS.resolve()}"
    assert [ln.split(":")[0].split(" (")[0] for ln in out[1:]] == [m["name"] for m in shipped["models"]]
    cyprus = next(ln for ln in out if ln.startswith("cyprus.pt"))
    assert "skeleton cyprus" in cyprus and "needs a root path" in cyprus


@pytest.mark.slow
def test_a_model_that_predicts_the_path(tmp_path):
    """A checkpoint trained with model.controls (here the plain Transformer widened) serves the
    keys level; files and folders given are described in place of the shipped folder, an
    unreadable file in a folder as an error entry, and a named one refused in one line."""
    torch = pytest.importorskip("torch")
    from keydance.checkpoint import load_checkpoint, save_checkpoint
    from keydance.model.transformer import build_transformer_config, widen_plain_weights

    if not PLAIN.is_file():
        pytest.skip("no plain checkpoint")
    ck = load_checkpoint(PLAIN)
    cfg = build_transformer_config("cpu", str(REPO / "configs" / "controls" / "c1.json"))
    folder = tmp_path / "mine"
    folder.mkdir()
    save_checkpoint({**ck, "model": widen_plain_weights(ck, cfg), "config": cfg.to_dict()}, folder / "controls.pt")
    (folder / "broken.pt").write_bytes(b"not a checkpoint")
    (folder / "notes.txt").write_text("not a model")
    del torch

    doc = json.loads(_ok("models", "--json", folder).stdout)
    assert doc["folder"] == str(folder.resolve())
    broken, mine = doc["models"]
    assert broken["name"] == "broken.pt" and "error" in broken and "predicts_path" not in broken
    assert mine["name"] == "controls.pt" and mine["predicts_path"] is True and mine["levels"][-1] == "keys"
    assert mine["family"] == "transformer" and mine["skeleton"] == "melody"

    doc = json.loads(_ok("models", "--json", folder / "controls.pt", PLAIN).stdout)
    assert doc["folder"] is None and [m["predicts_path"] for m in doc["models"]] == [True, False]
    assert "predicts the root path" in _ok("models", folder / "controls.pt").stdout

    for bad, said in ((folder / "broken.pt", "not a readable checkpoint"), (tmp_path / "nope.pt", "no such")):
        done = run_cli("models", bad)
        assert done.returncode == 2 and done.stdout == ""
        assert done.stderr.count("\n") == 1 and said in done.stderr, done.stderr


def test_no_shipped_folder(tmp_path, monkeypatch, capsys):
    """An install without the repository's checkpoints/ (not editable): one line saying so."""
    import keydance.demo
    from keydance.cli.app import main

    monkeypatch.setattr(keydance.demo, "DEFAULT_CHECKPOINT", tmp_path / "checkpoints" / "melody.pt")
    assert main(["models", "--json"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"keydance: error: no shipped models folder at {tmp_path / 'checkpoints'}")
    assert err.count("\n") == 1
