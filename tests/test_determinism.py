"""The same inputs and seed give bit-identical output on CPU: training weights, and the files
``keydance convert`` and ``keydance features`` write."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import CYPRUS_23, MELODY, needs_data, run_cli
from test_interrupted import make_tiny_cache, train_in_process

pytestmark = needs_data

STEPS = 4  # an epoch and a step: a validation, a curriculum change, scheduled sampling


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny")
    cache, cfg = make_tiny_cache(folder)
    return folder, cache, cfg


@pytest.mark.slow
def test_same_seed_same_weights(tiny):
    from keydance.checkpoint import load_checkpoint

    folder, cache, cfg = tiny
    cks = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        train_in_process(cache, folder / name, cfg, STEPS, seed=seed)
        cks.append(load_checkpoint(folder / name / "checkpoint-last.pt"))
    a, b, c = cks
    assert a["step"] == b["step"] == STEPS
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for key, state in a["optimizer"]["state"].items():
        for name, value in state.items():
            assert torch.equal(b["optimizer"]["state"][key][name], value), (key, name)
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    # the metrics the runs logged agree too, apart from the clock
    logs = [[{k: v for k, v in json.loads(line).items() if k not in ("frames_per_s", "wall_s")}
             for line in (folder / n / "metrics.jsonl").read_text().splitlines()] for n in ("a", "b")]
    assert logs[0] == logs[1]
    # and the seed matters (so the equality above is not a constant)
    assert any(not torch.equal(a["model"][k], c["model"][k]) for k in a["model"] if k.endswith("weight"))


def _small_bvh(path) -> None:
    lines = (CYPRUS_23 / "Sophie_Sad.bvh").read_text().splitlines()
    m = lines.index("MOTION")
    path.write_text("\n".join(lines[:m + 1] + ["Frames: 30", lines[m + 2]] + lines[m + 3:m + 33]) + "\n")


def _small_melody(folder) -> None:
    doc = json.loads((MELODY / "DANCE_C_2" / "skeletons.json").read_text())
    folder.mkdir()
    (folder / "skeletons.json").write_text(json.dumps(dict(length=20, center=doc["center"][:20],
                                                          skeletons=doc["skeletons"][:20])))


@pytest.mark.parametrize("command, suffix", [("convert", ".npz"), ("convert", ".bvh"), ("features", ".npz")])
def test_cli_outputs_are_byte_identical(tmp_path, command, suffix):
    _small_bvh(tmp_path / "clip.bvh")
    _small_melody(tmp_path / "dance")
    sources = [tmp_path / "clip.bvh"] + ([tmp_path / "dance"] if suffix != ".bvh" else [])
    for src in sources:
        outs = []
        for k in range(2):
            out = tmp_path / f"{src.stem}-{command}-{k}{suffix}"
            proc = run_cli(command, src, "-o", out)
            assert proc.returncode == 0, proc.stderr
            outs.append(out.read_bytes())
        assert outs[0] == outs[1], f"{command} {src.name} -> {suffix} differs between two runs"
