"""The network, its losses and the training loop (issue: model and training)."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import MELODY, needs_data, run_cli

from keydance.checkpoint import load_checkpoint
from keydance.model import KeydanceNet, build_config, preset
from keydance.model.config import LossConfig, ModelConfig
from keydance.skeleton import get_skeleton
from keydance.training.losses import compute_losses

TINY = {
    "train": {"batches_per_epoch": 2, "batch_size": 4, "checkpoint_every": 1, "val_max_windows": 4,
              "val_lengths": [8], "log_every": 1},
    "model": {"enc_hidden": [32, 16], "dec_hidden": [32, 16], "lstm_hidden": 16, "tf_heads": 2,
              "tf_head_dim": 8, "tf_ff": 16, "ctrl_out": 16},
}
CLIPS = ("DANCE_C_4", "DANCE_W_1", "DANCE_R_2")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    if not MELODY.is_dir():
        pytest.skip("melody data not found")
    out = tmp_path_factory.mktemp("cache") / "melody"
    r = run_cli("prepare", *[MELODY / c for c in CLIPS], "-o", out, "--quiet", "--test-fraction", "0.34")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.json"
    p.write_text(json.dumps(TINY))
    return p


def train_cli(cache, cfg, out, *extra):
    r = run_cli("train", "--preset", "cpu", "--config", cfg, "--data", cache, "--out", out, "--quiet",
                "--threads", "1", *extra)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


@needs_data
@pytest.mark.slow
def test_resume_continues_exactly(cache, tiny_config, tmp_path):
    train_cli(cache, tiny_config, tmp_path / "straight", "--max-steps", "6")
    train_cli(cache, tiny_config, tmp_path / "split", "--max-steps", "3")
    mid = load_checkpoint(tmp_path / "split" / "checkpoint-last.pt")
    assert mid["step"] == 3
    train_cli(cache, tiny_config, tmp_path / "split", "--max-steps", "6", "--resume")
    a = load_checkpoint(tmp_path / "straight" / "checkpoint-last.pt")
    b = load_checkpoint(tmp_path / "split" / "checkpoint-last.pt")
    assert a["step"] == b["step"] == 6 and a["epoch"] == b["epoch"] == 3
    for k in a["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6, rtol=0), k
    # The weights did move: the test would not pass with a frozen model by accident.
    assert not torch.allclose(mid["model"]["lstm1.weight_ih"], b["model"]["lstm1.weight_ih"])
    for k in a["optimizer"]["state"]:
        assert torch.allclose(a["optimizer"]["state"][k]["exp_avg"], b["optimizer"]["state"][k]["exp_avg"], atol=1e-6)


@needs_data
@pytest.mark.slow
def test_refuses_to_overwrite_a_run(cache, tiny_config, tmp_path):
    train_cli(cache, tiny_config, tmp_path / "run", "--max-steps", "1")
    r = run_cli("train", "--preset", "cpu", "--config", tiny_config, "--data", cache, "--out", tmp_path / "run",
                "--max-steps", "2", "--quiet")
    assert r.returncode == 2 and "--resume" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
@needs_data
def test_torchrun_two_processes(cache, tiny_config, tmp_path):
    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    cmd = ([torchrun] if torchrun else [sys.executable, "-m", "torch.distributed.run"]) + [
        "--standalone", "--nproc_per_node", "2", "-m", "keydance", "train", "--preset", "cpu",
        "--config", str(tiny_config), "--data", str(cache), "--out", str(tmp_path / "ddp"),
        "--max-steps", "2", "--quiet", "--threads", "1"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    cks = sorted(p.name for p in (tmp_path / "ddp").glob("*.pt"))
    assert "checkpoint-last.pt" in cks
    ck = load_checkpoint(tmp_path / "ddp" / "checkpoint-last.pt")
    assert ck["step"] == 2
    # Only rank 0 logs: one record per step in the metrics log.
    steps = [json.loads(x)["step"] for x in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()
             if "validation" not in x]
    assert steps == [1, 2]


@pytest.mark.slow
@needs_data
def test_torchrun_stops_every_rank_on_sigterm(cache, tmp_path):
    """SIGTERM to torchrun reaches both ranks; they agree on the step to stop after (no rank left
    waiting in an all-reduce), and rank 0 saves it."""
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({**TINY, "train": {**TINY["train"], "val_every": 1000, "checkpoint_every": 1000}}))
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "keydance",
           "train", "--preset", "cpu", "--config", str(cfg), "--data", str(cache), "--out", str(run),
           "--max-steps", "400", "--quiet", "--threads", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    log = run / "metrics.jsonl"
    deadline = time.monotonic() + 240
    while not (log.is_file() and len(log.read_text().splitlines()) >= 3):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)  # torchrun itself exits non-zero on a signal
    steps = [json.loads(x)["step"] for x in log.read_text().splitlines() if "validation" not in x]
    ck = load_checkpoint(run / "checkpoint-last.pt")
    assert 3 <= ck["step"] < 400, err[-3000:]
    assert ck["step"] >= steps[-1] and ck["step"] - steps[-1] < TINY["train"].get("log_every", 10)


@needs_data
@pytest.mark.slow
def test_info_and_plot(cache, tiny_config, tmp_path):
    train_cli(cache, tiny_config, tmp_path / "run", "--max-steps", "4")
    r = run_cli("info", tmp_path / "run" / "checkpoint-last.pt", "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["step"] == 4 and info["epoch"] == 2 and info["preset"] == "cpu" and info["skeleton"] == "melody"
    net = KeydanceNet(build_config("cpu", str(tiny_config)).model, get_skeleton("melody"))
    assert info["parameters"] == sum(p.numel() for p in net.parameters())
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    vals = [x for x in lines if "validation" in x]
    assert len(vals) == 2 and all(math.isfinite(v["validation"]["8"]["LRP"]) for v in vals)
    r = run_cli("plot-training", tmp_path / "run")
    assert r.returncode == 0, r.stderr
    png = (tmp_path / "run" / "training.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


# ----- ablation switches -----

def _count(net):
    return sum(p.numel() for p in net.parameters())


def test_ablations_change_the_model_as_described():
    skel = get_skeleton("melody")
    base = preset("cpu").model
    whole = KeydanceNet(base, skel)
    nets = {}
    for name in ("one_lstm", "condition_fc", "one_decoder", "no_vfac"):
        cfg = ModelConfig(**{**base.__dict__, name: True})
        nets[name] = KeydanceNet(cfg, skel)
    names = {n: {m for m, _ in net.named_children()} for n, net in nets.items()}
    assert whole.lstm2 is not None and nets["one_lstm"].lstm2 is None
    assert type(whole.trajectory_controller).__name__ == "TransformerController"
    assert type(nets["condition_fc"].trajectory_controller).__name__ == "FCController"
    assert type(nets["condition_fc"].velocity_factor_controller).__name__ == "FCController"
    assert whole.root_decoder is not None and nets["one_decoder"].root_decoder is None
    assert nets["no_vfac"].velocity_factor_controller is None
    assert "velocity_factor_controller" not in names["no_vfac"]
    for n, net in nets.items():
        assert _count(net) != _count(whole), n
    # No velocity-factor controller: exactly that controller's parameters and LSTM 1's inputs go.
    vf = _count(whole.velocity_factor_controller)
    lstm_in = 4 * base.lstm_hidden * base.ctrl_out
    assert _count(whole) - _count(nets["no_vfac"]) == vf + lstm_in
    # Every switch leaves a model that runs.
    batch = _random_batch(skel, B=2, N=6)
    for n, net in nets.items():
        out = net(batch)
        assert out["positions"].shape == (2, 6, skel.num_joints, 3), n
    cfg = build_config("cpu", ablation="no_key_loss")
    assert cfg.train.no_key_loss and not any(getattr(cfg.model, a) for a in ("one_lstm", "no_vfac"))


def test_paper_preset_sizes():
    cfg = preset("paper")
    m = cfg.model
    assert (m.enc_hidden, m.dec_hidden, m.lstm_hidden, m.tf_heads, m.tf_head_dim, m.tf_ff, m.window) == \
        ((512, 256), (512, 256), 256, 8, 32, 256, 7)
    assert (cfg.train.lr, cfg.train.batch_size) == (1e-4, 128)
    net = KeydanceNet(m, get_skeleton("melody"))
    assert net.position_encoder.out_features == 512  # one FC of 512 added to LSTM 2's input
    assert len(net.trajectory_controller.encoder) == 2 and len(net.trajectory_controller.decoder) == 2


# ----- losses against hand computation -----

def _random_batch(skel, B, N, seed=0):
    g = torch.Generator().manual_seed(seed)
    J = skel.num_joints
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return dict(local=r(B, N + 1, J - 1, 3) * 20, root=r(B, N + 1, 3) * 5, facing=r(B, N + 1) * 0.3,
                contacts=(r(B, N + 1, 4) > 0).float(), vel=r(B, N + 1, J, 3), vfac=r(B, N + 1, 5).abs(),
                bones=r(B, len(skel.bones)).abs() * 10 + 10)


def _hand_losses(pred, batch, net, cfg: LossConfig):
    """Each term of SPEC 5, written out with loops over frames and joints."""
    u = cfg.length_unit_cm
    P = {k: v.double().numpy() for k, v in pred.items()}
    G = {k: v.double().numpy() for k, v in batch.items()}
    B, N = P["root"].shape[:2]
    J = net.J
    bones = net.bone_index.numpy()
    feet = net.contact_index.numpy()
    W = net.part_weights.double().numpy()
    std_l, std_r, std_v = net.local_std.double().numpy(), net.droot_std.double().numpy(), net.vel_std.double().numpy()
    key0 = net.to_global(batch["local"][:, 0], batch["root"][:, 0], batch["facing"][:, 0]).double().numpy()
    t = {k: 0.0 for k in ("rec", "bone", "contact", "velocity", "root", "key", "vfac")}
    m = cfg.key_frames
    for b in range(B):
        for i in range(N):
            g = i + 1
            t["rec"] += (np.mean(((P["local"][b, i] - G["local"][b, g]) / std_l) ** 2)
                         + 0.1 * np.mean(((P["root"][b, i] - G["root"][b, g]) / std_r) ** 2)
                         + 0.5 * ((np.cos(P["facing"][b, i]) - np.cos(G["facing"][b, g])) ** 2
                                  + (np.sin(P["facing"][b, i]) - np.sin(G["facing"][b, g])) ** 2)
                         + np.mean((P["contacts"][b, i] - G["contacts"][b, g]) ** 2)
                         + np.mean(((P["vel"][b, i] - G["vel"][b, g]) / std_v) ** 2)) / (B * N)
            pos = P["positions"][b, i] / u
            prev = (key0[b] if i == 0 else P["positions"][b, i - 1]) / u
            for k, (c, p) in enumerate(bones):
                t["bone"] += (np.linalg.norm(pos[c] - pos[p]) - G["bones"][b, k] / u) ** 2 / (B * N)
            for f_i, j in enumerate(feet):
                t["contact"] += P["contacts"][b, i, f_i] * np.linalg.norm(P["vel"][b, i, j] / u) / (B * N)
            for j in range(J):
                t["velocity"] += np.sum((P["vel"][b, i, j] / u - (pos[j] - prev[j])) ** 2) / (B * N)
            r_prev = G["root"][b, 0] if i == 0 else P["root"][b, i - 1]
            f_prev = G["facing"][b, 0] if i == 0 else P["facing"][b, i - 1]
            t["root"] += (np.sum(((P["root"][b, i] - r_prev) / u) ** 2)) / (B * N) + (P["facing"][b, i] - f_prev) ** 2 / (B * N)
            p_t = np.concatenate([P["root"][b, i][None], P["local"][b, i]]) / u
            p1 = np.concatenate([G["root"][b, 0][None], G["local"][b, 0]]) / u
            p2 = np.concatenate([G["root"][b, N][None], G["local"][b, N]]) / u
            if N > 2 * m:
                if i < m:
                    t["key"] += np.sum((p_t - p1) ** 2) / (2 * m * B)
                if i >= N - m:
                    t["key"] += np.sum((p_t - p2) ** 2) / (2 * m * B)
            else:
                w = (i + 1) / N
                t["key"] += ((1 - w) * np.sum((p_t - p1) ** 2) + w * np.sum((p_t - p2) ** 2)) / (N * B)
            speed = np.sqrt(np.sum((P["positions"][b, i] - (key0[b] if i == 0 else P["positions"][b, i - 1])) ** 2, -1))
            t["vfac"] += np.sum(((W @ speed - G["vfac"][b, g]) / u) ** 2) / (B * N)
    t["con"] = t["bone"] + t["contact"] + t["velocity"]
    t["total"] = (cfg.w_rec * t["rec"] + cfg.w_con * t["con"] + cfg.w_root * t["root"] + cfg.w_key * t["key"]
                  + cfg.w_vfac * t["vfac"])
    return t


@pytest.mark.parametrize("N", [4, 13])  # N <= 2m and N > 2m take the two branches of L_key
def test_loss_terms_match_hand_computation(N):
    skel = get_skeleton("melody")
    cfg = build_config("cpu", None)
    cfg.model.__dict__.update(TINY["model"])
    torch.manual_seed(0)
    net = KeydanceNet(cfg.model, skel)
    g = torch.Generator().manual_seed(3)
    for name in ("local_std", "droot_std", "vel_std"):
        getattr(net, name).copy_(torch.rand(getattr(net, name).shape, generator=g) + 0.5)
    batch = _random_batch(skel, B=3, N=N)
    pred = net(batch, beta=0.0)
    got = {k: v.detach() for k, v in compute_losses(pred, batch, net, cfg.loss, batch["bones"]).items()}
    want = _hand_losses({k: v.detach() for k, v in pred.items()}, batch, net, cfg.loss)
    for k, v in want.items():
        assert abs(float(got[k]) - v) <= 1e-4 * max(1.0, abs(v)), (k, float(got[k]), v)
    # The loss weights are the paper's.
    assert (cfg.loss.w_rec, cfg.loss.w_con, cfg.loss.w_root, cfg.loss.w_key, cfg.loss.w_vfac) == (0.3, 0.2, 0.15, 0.2, 0.15)
    no_key = compute_losses(pred, batch, net, cfg.loss, batch["bones"], use_key=False)
    assert abs(float(got["total"] - no_key["total"].detach()) - 0.2 * want["key"]) < 1e-4 * max(1, want["key"])


def test_velocity_factors_of_prediction_are_differentiable():
    skel = get_skeleton("melody")
    cfg = build_config("cpu")
    cfg.model.__dict__.update(TINY["model"])
    net = KeydanceNet(cfg.model, skel)
    batch = _random_batch(skel, B=2, N=5)
    pred = net(batch)
    loss = compute_losses(pred, batch, net, cfg.loss, batch["bones"])["vfac"]
    loss.backward()
    grads = [p.grad for p in net.state_decoder.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
