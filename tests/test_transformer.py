"""The whole-window Transformer family ("transformer"): its forward contract (exact keyframes,
the given root path, any length 5..400), checkpoint round trip, exact resume, batch
independence in inbetween, and the registry's families by name."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import MELODY, prepared_cache, needs_data, run_cli

from keydance.checkpoint import load_checkpoint, save_checkpoint
from keydance.errors import KeydanceError
from keydance.features import FEATURE_VERSION
from keydance.model.registry import FAMILY_MODULES, build_from_checkpoint, family_of
from keydance.model.transformer import (TransformerConfig, TransformerModelConfig, TransformerNet,
                                        build_transformer_config, relative_buckets)
from keydance.skeleton import get_skeleton

TINY_MODEL = {"d_model": 16, "heads": 2, "layers": 2, "ff": 32}
TINY = {"kind": "transformer", "model": TINY_MODEL,
        "train": {"batches_per_epoch": 2, "batch_size": 4, "checkpoint_every": 1, "val_max_windows": 4,
                  "val_lengths": [8], "log_every": 1, "steps": 6, "min_len_start": 5, "max_len_start": 20,
                  "max_len_stop": 20, "warmup_steps": 2, "val_every": 3, "vfac_aug": 0.25}}
CLIPS = ("DANCE_C_4", "DANCE_W_1")


def tiny_net(seed: int = 0) -> TransformerNet:
    torch.manual_seed(seed)
    net = TransformerNet(TransformerModelConfig(**TINY_MODEL), get_skeleton("melody"))
    with torch.no_grad():  # a trained-looking head: the untrained one outputs the interpolation
        net.head.weight.normal_(0.0, 0.2)
    return net.eval()


def random_batch(J: int, B: int = 3, N: int = 12, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return dict(local=torch.randn(B, N + 1, J - 1, 3, generator=g) * 20,
                root=torch.randn(B, N + 1, 3, generator=g) * 30, facing=torch.randn(B, N + 1, generator=g),
                contacts=(torch.rand(B, N + 1, 4, generator=g) > 0.5).float(),
                vel=torch.randn(B, N + 1, J, 3, generator=g), vfac=torch.rand(B, N + 1, 5, generator=g))


@pytest.mark.parametrize("N", [5, 70, 400])
def test_keyframes_exact_and_root_on_the_trajectory(N):
    net = tiny_net()
    b = random_batch(net.J, B=2, N=N)
    with torch.no_grad():
        out = net(b)
    key2 = net.to_global(b["local"][:, N], b["root"][:, N], b["facing"][:, N])
    assert out["positions"].shape == (2, N, net.J, 3)
    assert torch.equal(out["positions"][:, -1], key2)  # keyframe k2 exactly
    assert torch.equal(out["root"], b["root"][:, 1:])  # the given root path, every frame
    key1 = net.to_global(b["local"][:, 0], b["root"][:, 0], b["facing"][:, 0])
    assert torch.allclose(out["vel"][:, 0], out["positions"][:, 0] - key1)  # velocities from keyframe k1 on
    # The in-between frames are generated (not the interpolation), and never read from the batch.
    assert (out["local"][:, :-1] - b["local"][:, 1:-1]).abs().max() > 1.0
    b2 = {k: v.clone() for k, v in b.items()}
    for k in ("local", "facing", "contacts", "vel"):
        b2[k][:, 1:-1] += 50.0
    with torch.no_grad():
        assert torch.equal(net(b2)["positions"], out["positions"])


def test_relative_buckets_clip_far_distances_and_keep_sign():
    b = relative_buckets(400, 32, 128)
    assert b.shape == (400, 400) and int(b.min()) == 0 and int(b.max()) == 31
    assert b[0, 0] == 0 and b[0, 1] != b[1, 0]  # the sign of a distance is its own bucket
    assert b[0, 200] == b[0, 399] == b[0, 128]  # beyond max_distance: one bucket
    assert torch.equal(b[10, 20:30], b[110, 120:130])  # relative: the same wherever the frames are


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    net = tiny_net()
    cfg = TransformerConfig(model=TransformerModelConfig(**TINY_MODEL))
    skel = get_skeleton("melody")
    path = tmp_path / "t.pt"
    save_checkpoint({"model": net.state_dict(), "config": cfg.to_dict(), "skeleton": skel.to_dict(),
                     "feature_version": FEATURE_VERSION}, path)
    again, cfg2, _ = build_from_checkpoint(load_checkpoint(path))
    assert type(again) is TransformerNet and cfg2 == cfg
    b = random_batch(net.J, N=30)
    with torch.no_grad():
        assert torch.equal(again(b)["positions"], net(b)["positions"])


def test_registry_builds_each_family_by_name():
    skel = get_skeleton("melody")
    assert set(FAMILY_MODULES) == {"keydance", "rmi", "transformer"}
    for kind, net_name in (("keydance", "KeydanceNet"), ("rmi", "RMINet"), ("transformer", "TransformerNet")):
        fam = family_of({} if kind == "keydance" else {"kind": kind})
        assert fam.kind == kind
        cfg = fam.config_from_dict({} if kind == "keydance" else {"kind": kind})
        assert type(fam.build_net(cfg, skel)).__name__ == net_name
    with pytest.raises(KeydanceError, match="not known"):
        family_of({"kind": "diffusion"})


def test_config_checks(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"kind": "transformer", "model": {"d_model": 30, "heads": 4}}))
    with pytest.raises(KeydanceError, match="multiple of model.heads"):
        build_transformer_config("cpu", str(bad))
    bad.write_text(json.dumps({"kind": "rmi"}))
    with pytest.raises(KeydanceError, match="kind must be 'transformer'"):
        build_transformer_config("cpu", str(bad))
    bad.write_text(json.dumps({"model": {"dropout": 1.5}}))
    with pytest.raises(KeydanceError, match="model.dropout"):
        build_transformer_config("cpu", str(bad))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return prepared_cache(tmp_path_factory, CLIPS)


def _train(cache, run, steps, resume=False, cfg_path=None):
    from keydance.training.loop import train

    cfg = build_transformer_config("cpu", str(cfg_path))
    return train(cfg, [str(cache)], str(run), max_steps=steps, resume=resume, progress=False)


@needs_data
def test_training_resumes_exactly(cache, tmp_path):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    _train(cache, tmp_path / "whole", 6, cfg_path=cfg)
    _train(cache, tmp_path / "parts", 4, cfg_path=cfg)
    summary = _train(cache, tmp_path / "parts", 6, resume=True, cfg_path=cfg)
    assert summary["step"] == 6
    whole = load_checkpoint(tmp_path / "whole" / "checkpoint-last.pt")
    parts = load_checkpoint(tmp_path / "parts" / "checkpoint-last.pt")
    assert whole["config"]["kind"] == "transformer" and whole["split"] == parts["split"]
    for k, v in whole["model"].items():
        assert torch.equal(v, parts["model"][k]), k


@needs_data
def test_inbetween_batches_equal_one_by_one(cache, tmp_path):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    _train(cache, tmp_path / "run", 2, cfg_path=cfg)
    ck = load_checkpoint(tmp_path / "run" / "checkpoint-last.pt")
    net, _, skel = build_from_checkpoint(ck)
    from keydance.features import motion_features
    from keydance.io import load_motion
    from keydance.synthesis.inference import generate, requests_from_motion

    motion = load_motion(MELODY / "DANCE_C_4", skeleton=skel)
    pos = motion.select(skel.joints)
    reqs = requests_from_motion(pos, motion_features(motion, skel), [10, 60, 110, 200], 40)
    together = generate(net, reqs, skel, follow=False)
    for q, t in zip(reqs, together):
        alone = generate(net, [q], skel, follow=False)[0]
        np.testing.assert_allclose(alone, t, atol=1e-4)
        np.testing.assert_array_equal(t[0], q.key1)
        np.testing.assert_array_equal(t[-1], q.key2)
    # and through the command line, the requests in one file
    req = tmp_path / "req.jsonl"
    req.write_text("".join(json.dumps({"clip": str(MELODY / "DANCE_C_4"), "start": k, "length": 40}) + "\n"
                           for k in (10, 60)))
    out = tmp_path / "out.npz"
    r = run_cli("inbetween", "--checkpoint", tmp_path / "run" / "checkpoint-last.pt", "--requests", req,
                "--out", out, "--no-follow")
    assert r.returncode == 0, r.stderr[-2000:]
    with np.load(out) as z:
        np.testing.assert_allclose(z["positions_1"], together[1], atol=1e-4)
