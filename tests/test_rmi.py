"""The RMI baseline (Harvey et al. 2020): its components, a tiny training run, batch in-betweening."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import MELODY, prepared_cache, REPO, needs_data, run_cli

from keydance.baselines.rmi import RMIConfig, RMIModelConfig, RMINet, build_rmi_config, rmi_losses
from keydance.checkpoint import load_checkpoint
from keydance.errors import KeydanceError
from keydance.skeleton import get_skeleton

TINY_MODEL = {"enc_hidden": [16, 8], "lstm_hidden": 16, "dec_hidden": [16, 8]}
TINY = {"train": {"batches_per_epoch": 2, "batch_size": 4, "checkpoint_every": 1, "val_max_windows": 4,
                  "val_lengths": [8], "log_every": 1},
        "model": TINY_MODEL}
CLIPS = ("DANCE_C_4", "DANCE_W_1")


def tiny_net() -> RMINet:
    cfg = RMIModelConfig(enc_hidden=(16, 8), lstm_hidden=16, dec_hidden=(16, 8))
    return RMINet(cfg, get_skeleton("melody"))


def random_batch(net: RMINet, B: int = 3, N: int = 12, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    J = net.J
    return dict(local=torch.randn(B, N + 1, J - 1, 3, generator=g) * 20,
                root=torch.randn(B, N + 1, 3, generator=g) * 30, facing=torch.randn(B, N + 1, generator=g),
                contacts=(torch.rand(B, N + 1, 4, generator=g) > 0.5).float(),
                vel=torch.randn(B, N + 1, J, 3, generator=g), vfac=torch.rand(B, N + 1, 5, generator=g))


def test_components_and_forward_contract():
    net = tiny_net()
    assert all(isinstance(getattr(net, n), torch.nn.Module)
               for n in ("state_encoder", "offset_encoder", "target_encoder", "decoder"))
    assert sum(isinstance(m, (torch.nn.LSTM, torch.nn.LSTMCell)) for m in net.modules()) == 1
    z = net.tta_embedding(torch.tensor([3.0, 4.0, 30.0, 80.0]))
    assert z.shape == (4, 8)
    assert not torch.allclose(z[0], z[1]) and torch.allclose(z[2], z[3])  # clamped at tta_max = 30
    assert RMINet(RMIModelConfig(), get_skeleton("melody")).lstm.hidden_size == 1024  # the paper's size
    net.eval()
    b = random_batch(net)
    out = net(b)
    B, N1 = b["root"].shape[:2]
    assert out["positions"].shape == (B, N1 - 1, net.J, 3)
    for k, shape in dict(root=(B, N1 - 1, 3), local=(B, N1 - 1, net.J - 1, 3), facing=(B, N1 - 1),
                         contacts=(B, N1 - 1, 4)).items():
        assert out[k].shape == shape, k
    # No trajectory control: the in-between root, pose and factors of the batch are never read.
    b2 = dict(b)
    for k in ("root", "local", "facing", "vfac"):
        b2[k] = b[k].clone()
        b2[k][:, 1:-1] += 100.0
    assert torch.equal(net(b2)["positions"], out["positions"])
    losses = rmi_losses(net.train()(b), b, net, RMIConfig().loss)
    assert set(losses) == {"total", "pos", "root", "contacts"} and torch.isfinite(losses["total"])


def test_scheduled_target_noise():
    net = tiny_net().train()
    tta = torch.arange(40, 0, -1).float()  # frames to the target, 40 .. 1
    noise = net.target_noise(6, tta, torch.Generator().manual_seed(1))  # (B, K, 2 e2)
    norm = noise.abs().sum((0, 2))
    assert torch.all(norm[tta <= 5] == 0)
    assert torch.all(norm[tta > 5] > 0)
    full = noise[:, tta >= 30]
    assert torch.allclose(full, full[:, :1].expand_as(full))  # full strength, one draw per sequence
    assert torch.allclose(noise[:, tta == 10], 0.2 * full[:, :1], atol=1e-6)  # linear: (10 - 5) / 25
    net.eval()
    assert torch.all(net.target_noise(6, tta) == 0)
    b = random_batch(net, N=40)
    assert torch.equal(net(b)["positions"], net(b)["positions"])


def test_config_rejects_unknown_keys(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"model": {"lstm_size": 3}}))
    with pytest.raises(KeydanceError, match="unknown config key"):
        build_rmi_config("cpu", str(p))
    assert build_rmi_config("paper").model.lstm_hidden == 1024
    assert build_rmi_config("cpu").train.batch_size == 64  # the main cpu preset's, for matched budgets


def test_where_a_config_came_from_is_kept_for_errors_not_saved(tmp_path):
    """RMIConfig.source, like RunConfig's: set from the file, not a setting, not in to_dict."""
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"train": {"steps": 5}}))
    cfg = build_rmi_config("cpu", str(p))
    assert cfg.source == str(p) and "source" not in cfg.to_dict()
    assert RMIConfig.from_dict(cfg.to_dict()) == cfg
    p.write_text(json.dumps({"source": "other.json"}))
    with pytest.raises(KeydanceError, match="unknown config key source"):
        build_rmi_config("cpu", str(p))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return prepared_cache(tmp_path_factory, CLIPS)


@needs_data
def test_a_two_step_rmi_run_saves_an_rmi_checkpoint(cache, tmp_path):
    """The quick smoke test of RMI training (``test_train_then_inbetween`` is the whole path)."""
    from keydance.baselines.rmi import build_rmi
    from keydance.training.loop import train_rmi

    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    summary = train_rmi(cache, str(tmp_path / "run"), max_steps=2, config=build_rmi_config("cpu", str(cfg)),
                        progress=False)
    assert summary["step"] == 2
    net, _, skel = build_rmi(load_checkpoint(tmp_path / "run" / "checkpoint-last.pt"))
    assert type(net).__name__ == "RMINet" and skel.name == "melody"


@pytest.mark.slow
@needs_data
def test_train_then_inbetween(cache, tmp_path):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "keydance", "train", "--method", "rmi", "--data", str(cache), "--out", str(run),
           "--max-steps", "3", "--config", str(cfg), "--quiet", "--threads", "1"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    ck = load_checkpoint(run / "checkpoint-last.pt")
    assert ck["config"]["kind"] == "rmi" and ck["step"] == 3 and ck["epoch"] == 1
    assert ck["skeleton"]["name"] == "melody" and "local_std" in ck["model"]
    assert (run / "checkpoint-best.pt").is_file()
    again = subprocess.run(r.args, capture_output=True, text=True, env=env, timeout=120)
    assert again.returncode == 2 and "--resume" in again.stderr and "Traceback" not in again.stderr

    clip, k1, N = MELODY / "DANCE_C_4", 30, 12
    req = tmp_path / "req.jsonl"
    req.write_text(json.dumps({"clip": str(clip), "start": k1, "length": N}) + "\n")
    out = tmp_path / "out.npz"
    r = run_cli("inbetween", "--method", "rmi", "--checkpoint", run / "checkpoint-last.pt",
                "--requests", req, "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    from keydance.io import load_motion

    skel = get_skeleton("melody")
    motion = load_motion(clip, skeleton=skel)
    gt = motion.select(skel.joints)
    with np.load(out) as z:
        pos = z["positions_0"]
    assert pos.shape == (N + 1, skel.num_joints, 3) and np.isfinite(pos).all()
    np.testing.assert_allclose(pos[0], gt[k1], atol=1e-6)
    np.testing.assert_allclose(pos[N], gt[k1 + N], atol=1e-6)
    # RMI as published: the network's own motion, never the following step (it once ran by default)
    from keydance.baselines.rmi import build_rmi
    from keydance.features import motion_features
    from keydance.synthesis.inference import generate, requests_from_motion

    net, _, _ = build_rmi(ck)
    reqs = requests_from_motion(gt, motion_features(motion, skel), [k1], N)
    own, followed = generate(net, reqs, skel, follow=False)[0], generate(net, reqs, skel, follow=True)[0]
    np.testing.assert_allclose(pos, own, atol=1e-4)
    assert np.abs(followed - own).max() > 1e-2
