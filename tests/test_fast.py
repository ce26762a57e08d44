"""The numpy recurrent loop (keydance.model.rollout) against KeydanceNet.forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import MELODY, REPO, needs_data

from keydance.model import KeydanceNet, build_config
from keydance.model.rollout import NumpyRollout, rollout_for, supported
from keydance.skeleton import get_skeleton


def _batch(J: int, B: int, N: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return dict(local=r(B, N + 1, J - 1, 3) * 20, root=r(B, N + 1, 3) * 5, facing=r(B, N + 1) * 0.3,
                contacts=(r(B, N + 1, 4) > 0).float(), vel=r(B, N + 1, J, 3), vfac=r(B, N + 1, 5).abs() * 2)


@pytest.mark.parametrize("ablation,prior", [(None, True), (None, False), ("one_lstm", True), ("one_decoder", True),
                                            ("no_vfac", False), ("no_key_loss", True)])
def test_numpy_loop_matches_the_torch_forward(ablation, prior):
    sk = get_skeleton("melody")
    cfg = build_config("cpu", None, ablation)
    cfg.model.interp_prior = prior
    torch.manual_seed(1)
    net = KeydanceNet(cfg.model, sk).eval()
    with torch.no_grad():  # non-trivial PReLU slopes and statistics
        for m in net.modules():
            if isinstance(m, torch.nn.PReLU):
                m.weight.fill_(0.1)
        net.local_std.fill_(15.0)
        net.vfac_mean.fill_(2.0)
    batch = _batch(sk.num_joints, 3, 12)
    with torch.inference_mode():
        ref = net(batch)["positions"].numpy()
    out = NumpyRollout(net)(batch)
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-4 * max(1.0, float(np.abs(ref).max())))


def test_condition_fc_is_left_to_torch_and_the_cache_follows_the_weights():
    sk = get_skeleton("melody")
    assert not supported(KeydanceNet(build_config("cpu", None, "condition_fc").model, sk))
    net = KeydanceNet(build_config("cpu", None, None).model, sk).eval()
    first = rollout_for(net)
    assert rollout_for(net) is first
    with torch.no_grad():
        net.state_encoder[0].bias.add_(1.0)
    assert rollout_for(net) is not first


@needs_data
def test_generate_takes_the_numpy_loop_at_small_batches_with_the_same_result(monkeypatch):
    from keydance.checkpoint import build_model, load_checkpoint
    from keydance.features import motion_features
    from keydance.synthesis.inference import generate, requests_from_motion
    from keydance.io import load_motion
    from keydance.model import rollout as fast

    net, _, sk = build_model(load_checkpoint(REPO / "checkpoints" / "melody-paper-network.pt"))
    m = load_motion(MELODY / "DANCE_W_11", skeleton=sk)
    reqs = requests_from_motion(m.select(sk.joints), motion_features(m, sk), [0, 40], 30)
    calls = []
    real = fast.NumpyRollout.__call__
    monkeypatch.setattr(fast.NumpyRollout, "__call__", lambda self, b: calls.append(1) or real(self, b))
    quick = np.stack(generate(net, reqs, sk, follow=False))
    assert calls, "the numpy loop was not used at batch 2"
    monkeypatch.setattr(fast, "MAX_BATCH", 0)
    slow = np.stack(generate(net, reqs, sk, follow=False))
    assert len(calls) == 1
    np.testing.assert_allclose(quick, slow, rtol=0, atol=1e-3)


def test_rmi_is_left_to_torch():
    from keydance.baselines.rmi import RMINet, rmi_preset

    assert not supported(RMINet(rmi_preset("cpu").model, get_skeleton("melody")))
