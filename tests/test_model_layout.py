"""The shared model pieces: named output layouts, statistics buffers, the scheduled-sampling
blend, and the registry of model families (each kind's module imported when it is first needed)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import REPO

from keydance.errors import KeydanceError
from keydance.features import FEATURE_VERSION
from keydance.model import KeydanceNet, build_config
from keydance.model.layers import POSE_STATS, scheduled_sampling, stat_shapes
from keydance.model.layout import ROOT_OUT, Layout, rmi_out, state_out
from keydance.model.network import STAT_KEYS, next_frame
from keydance.model.registry import DEFAULT_KIND, family_of, kind_of
from keydance.skeleton import PART_NAMES, get_skeleton

TINY_RMI = {"enc_hidden": (16, 8), "lstm_hidden": 16, "dec_hidden": (16, 8)}


def test_layout_slices_and_shapes():
    lay = Layout(a=(2, 3), b=(), c=(4,))
    assert lay.width == 11 and lay.slices["b"] == slice(6, 7)
    y = np.arange(2 * 11.0).reshape(2, 11)
    parts = lay.split(y)
    assert parts["a"].shape == (2, 2, 3) and parts["b"].shape == (2,) and parts["c"].shape == (2, 4)
    np.testing.assert_array_equal(parts["b"], y[:, 6])
    t = lay.split(torch.as_tensor(y))  # the same on tensors
    assert torch.equal(t["c"], torch.as_tensor(y[:, 7:]))


@pytest.mark.parametrize("ablation", [None, "one_decoder"])
def test_layouts_match_the_decoders(ablation):
    sk = get_skeleton("melody")
    net = KeydanceNet(build_config("cpu", None, ablation).model, sk)
    J = sk.num_joints
    assert ROOT_OUT.width == 7 and state_out(sk).width == (J - 1) * 3 + J * 3 + 4
    widths = [net.state_decoder[-1].out_features]
    if net.root_decoder is not None:
        widths.insert(0, net.root_decoder[-1].out_features)
    assert sum(widths) == ROOT_OUT.width + state_out(sk).width
    from keydance.baselines.rmi import RMIModelConfig, RMINet

    rmi = RMINet(RMIModelConfig(**TINY_RMI), sk)
    assert rmi.decoder[-1].out_features == rmi_out(sk).width == (J - 1) * 3 + 3 + 1 + 4


def test_statistics_shapes_are_shared():
    sk = get_skeleton("melody")
    net = KeydanceNet(build_config("cpu").model, sk)
    shapes = stat_shapes(sk.num_joints)
    assert set(STAT_KEYS) == set(shapes) and set(POSE_STATS) < set(STAT_KEYS)
    for k in STAT_KEYS:
        assert tuple(getattr(net, k).shape) == shapes[k], k
    assert shapes["vfac_mean"] == (len(PART_NAMES),) == (net.part_weights.shape[0],)


def test_next_frame_is_the_same_on_arrays_and_tensors():
    sk = get_skeleton("melody")
    J, B = sk.num_joints, 3
    rng = np.random.default_rng(0)
    lay = state_out(sk)
    ry, sy = rng.normal(size=(B, ROOT_OUT.width)), rng.normal(size=(B, lay.width))
    base = {"local": rng.normal(size=(B, J - 1, 3)), "root": rng.normal(size=(B, 3)), "facing": rng.normal(size=B)}
    stats = {k: rng.random(s) + 0.5 for k, s in stat_shapes(J).items()}
    a = next_frame(ry, sy, base, stats, lay)
    t = next_frame(torch.as_tensor(ry), torch.as_tensor(sy), {k: torch.as_tensor(v) for k, v in base.items()},
                   {k: torch.as_tensor(v) for k, v in stats.items()}, lay)
    for k, v in a.items():
        np.testing.assert_allclose(t[k].numpy(), v, rtol=1e-12)
    np.testing.assert_allclose(a["facing"], base["facing"] + ry[:, 3] * stats["dfacing_std"][0])
    np.testing.assert_allclose(a["vel"], sy[:, (J - 1) * 3:(2 * J - 1) * 3].reshape(B, J, 3) * stats["vel_std"])


def test_scheduled_sampling_takes_whole_frames_per_sequence():
    B = 64
    pred = {"x": torch.zeros(B, 2, 3), "y": torch.zeros(B)}
    truth = {"x": torch.ones(B, 2, 3), "y": torch.ones(B)}
    out = scheduled_sampling(pred, truth, 0.5, torch.Generator().manual_seed(0))
    took = out["y"] == 1
    assert 0 < int(took.sum()) < B
    assert torch.equal(out["x"], took[:, None, None].float().expand(B, 2, 3))
    assert torch.equal(scheduled_sampling(pred, truth, 0.0)["x"], pred["x"])


def test_registry_kinds():
    assert kind_of({}) == DEFAULT_KIND and kind_of({"kind": "rmi"}) == "rmi"
    with pytest.raises(KeydanceError, match="not known"):
        family_of({"kind": "no-such-model"})


def test_an_rmi_checkpoint_loads_through_the_registry_alone(tmp_path):
    """The registry's table imports the RMI family when an RMI checkpoint is loaded: a fresh
    process needs no ``import keydance.baselines`` first."""
    from keydance.baselines.rmi import RMIConfig, RMIModelConfig, RMINet
    from keydance.checkpoint import build_model, load_checkpoint, save_checkpoint

    sk = get_skeleton("melody")
    cfg = RMIConfig(model=RMIModelConfig(**TINY_RMI))
    net = RMINet(cfg.model, sk)
    path = tmp_path / "rmi.pt"
    save_checkpoint({"model": net.state_dict(), "config": cfg.to_dict(), "skeleton": sk.to_dict(),
                     "feature_version": FEATURE_VERSION}, path)
    built, _, _ = build_model(load_checkpoint(path))
    assert type(built).__name__ == "RMINet" and not built.training
    code = ("import sys; from keydance.checkpoint import build_model, load_checkpoint\n"
            "assert 'keydance.baselines' not in sys.modules\n"
            "print(type(build_model(load_checkpoint(sys.argv[1]))[0]).__name__)")
    r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, cwd=REPO,
                       timeout=120, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "RMINet"


@pytest.mark.parametrize("name, net_class, family", [("melody.pt", "TransformerNet", "keydance.model.transformer"),
                                                     ("melody-paper-network.pt", "KeydanceNet", "keydance.model.family")])
def test_loading_a_shipped_model_imports_no_training_code(name, net_class, family):
    """``import keydance.checkpoint``, then load a shipped checkpoint and build its network for
    inference: its own family's module, no ``keydance.training`` module and no losses module."""
    code = ("import sys\nimport keydance.checkpoint\n"
            "ck = keydance.checkpoint.load_checkpoint(sys.argv[1])\n"
            "net, cfg, skeleton = keydance.checkpoint.build_model(ck)\n"
            f"assert type(net).__name__ == {net_class!r} and not net.training\n"
            "print('\\n'.join(sorted(m for m in sys.modules if m.startswith('keydance'))))")
    r = subprocess.run([sys.executable, "-c", code, str(REPO / "checkpoints" / name)], capture_output=True,
                       text=True, cwd=REPO, timeout=120, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    loaded = r.stdout.split()
    assert family in loaded and "keydance.checkpoint" in loaded
    assert [m for m in loaded if m.startswith("keydance.training") or "losses" in m.rsplit(".", 1)[-1]] == []
