"""A weight average of checkpoints (``keydance.checkpoint.average_checkpoints``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from keydance.checkpoint import average_checkpoints, build_model, load_checkpoint, save_checkpoint
from keydance.errors import KeydanceError

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "melody.pt"


def _learned(k: str, v: torch.Tensor) -> bool:
    return v.is_floating_point() and not k.endswith(("_mean", "_std", "part_weights"))


@pytest.fixture()
def pair(tmp_path):
    a = load_checkpoint(SHIPPED)
    b = {**a, "model": {k: v + 0.5 * torch.randn_like(v) if _learned(k, v) else v.clone()
                        for k, v in a["model"].items()}}
    save_checkpoint(a, tmp_path / "a.pt")
    save_checkpoint(b, tmp_path / "b.pt")
    return tmp_path, a, b


def test_average_is_the_mean_of_learned_weights_and_keeps_the_statistics(pair):
    tmp, a, b = pair
    out = average_checkpoints([tmp / "a.pt", tmp / "b.pt"], tmp / "soup.pt", weights=[0.25, 0.75])
    soup = load_checkpoint(tmp / "soup.pt")
    moved = 0
    for k, v in a["model"].items():
        if _learned(k, v):
            assert torch.allclose(soup["model"][k], 0.25 * v + 0.75 * b["model"][k], atol=1e-6), k
            moved += not torch.equal(soup["model"][k], v)
        else:
            assert torch.equal(soup["model"][k], v), k
    assert moved > 10
    assert "optimizer" not in soup and soup["split"] == a["split"]
    assert [d["weight"] for d in out["averaged_of"]] == [0.25, 0.75]
    net, _, _ = build_model(soup)  # it loads as the network it was
    assert sum(p.numel() for p in net.parameters()) > 0


def test_average_refuses_measured_buffers_that_differ(pair):
    tmp, a, _ = pair
    c = {**a, "model": {**a["model"], "local_std": a["model"]["local_std"] * 1.01}}
    save_checkpoint(c, tmp / "c.pt")
    with pytest.raises(KeydanceError, match="local_std") as err:
        average_checkpoints([tmp / "a.pt", tmp / "c.pt"], tmp / "soup.pt")
    assert "c.pt" in str(err.value) and not (tmp / "soup.pt").exists()


def test_average_refuses_another_network_or_split_or_bad_weights(pair):
    tmp, a, _ = pair
    save_checkpoint({**a, "config": {**a["config"], "ablation": "one_lstm"}}, tmp / "d.pt")
    with pytest.raises(KeydanceError, match="different network"):
        average_checkpoints([tmp / "a.pt", tmp / "d.pt"], tmp / "soup.pt")
    save_checkpoint({**a, "split": {**a["split"], "x": "test"}}, tmp / "e.pt")
    with pytest.raises(KeydanceError, match="split"):
        average_checkpoints([tmp / "a.pt", tmp / "e.pt"], tmp / "soup.pt")
    with pytest.raises(KeydanceError, match="sum to 1"):
        average_checkpoints([tmp / "a.pt", tmp / "b.pt"], tmp / "soup.pt", weights=[0.5, 0.6])
    with pytest.raises(KeydanceError, match="overwrite one of its inputs"):
        average_checkpoints([tmp / "a.pt", tmp / "b.pt"], tmp / "b.pt")
    assert torch.equal(load_checkpoint(tmp / "b.pt")["model"]["local_std"], a["model"]["local_std"])
    with pytest.raises(KeydanceError, match="at least two"):
        average_checkpoints([tmp / "a.pt"], tmp / "soup.pt")
    assert not (tmp / "soup.pt").exists()


@pytest.mark.slow
def test_average_and_slim_commands(pair):
    from conftest import run_cli

    tmp, a, b = pair
    r = run_cli("average", tmp / "a.pt", tmp / "b.pt", "--weights", "0.25", "0.75", "-o", tmp / "soup.pt")
    assert r.returncode == 0, r.stderr
    assert "a.pt (step" in r.stdout and "x 0.75" in r.stdout
    ref = average_checkpoints([tmp / "a.pt", tmp / "b.pt"], tmp / "ref.pt", weights=[0.25, 0.75])
    soup = load_checkpoint(tmp / "soup.pt")
    assert all(torch.equal(soup["model"][k], ref["model"][k]) for k in ref["model"])

    info = json.loads(run_cli("info", tmp / "soup.pt", "--json").stdout)
    assert info["averaged_of"] == f"a.pt (step {a['step']}) x 0.25, b.pt (step {b['step']}) x 0.75"
    counts = [list(a["split"].values()).count(s) for s in ("train", "val", "test")]
    assert info["split"] == "{} train, {} val, {} test".format(*counts) and min(counts) > 0

    r = run_cli("slim", tmp / "soup.pt", "-o", tmp / "soup-slim.pt")
    assert r.returncode == 0, r.stderr
    assert "optimizer" not in load_checkpoint(tmp / "soup-slim.pt")
    assert json.loads(run_cli("info", tmp / "soup-slim.pt", "--json").stdout)["slim_of"] == f"soup.pt (step {a['step']})"


@pytest.mark.slow
def test_average_and_slim_commands_refuse_bad_input_in_one_line(pair):
    from conftest import run_cli

    tmp, _, _ = pair
    before = (tmp / "b.pt").read_bytes()
    for args, what in ((("average", tmp / "a.pt", tmp / "missing.pt", "-o", tmp / "soup.pt"), "missing.pt"),
                       (("average", tmp / "a.pt", tmp / "b.pt", "-o", tmp / "b.pt"), "overwrite"),
                       (("average", tmp / "a.pt", tmp / "b.pt", "--weights", "0.5", "-o", tmp / "soup.pt"),
                        "sum to 1"),
                       (("slim", tmp / "b.pt", "-o", tmp / "b.pt"), "overwrite")):
        r = run_cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and what in r.stderr and "Traceback" not in r.stderr
    assert (tmp / "b.pt").read_bytes() == before and not (tmp / "soup.pt").exists()


def test_a_runs_checkpoints_are_named_with_their_run_folder(pair):
    tmp, a, b = pair
    for run, ck in (("run-a", a), ("run-b", b)):
        (tmp / run).mkdir()
        save_checkpoint(ck, tmp / run / "checkpoint-last.pt")
    out = average_checkpoints([tmp / "run-a" / "checkpoint-last.pt", tmp / "run-b" / "checkpoint-last.pt"],
                              tmp / "soup.pt")
    assert [d["source"] for d in out["averaged_of"]] == ["run-a/checkpoint-last.pt", "run-b/checkpoint-last.pt"]
