"""Every control optional: the control levels (keys, speeds, a sketch, the full curves) through
the network, the inference API, `keydance inbetween`, `keydance evaluate` and `synthesize`, and
the one-line refusals of the surfaces they rework."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import MELODY, REPO, needs_data, run_cli

PLAIN = REPO / "checkpoints" / "melody-per-frame-controls.pt"
CLIP = MELODY / "DANCE_C_8"


@pytest.fixture(scope="module")
def controls_ck(tmp_path_factory):
    """The plain Transformer widened to take every control optionally (``widen_plain_weights``),
    its new input and output weights set to small seeded values so that the flags and the root
    offset change the output (quality is not what these tests measure)."""
    from keydance.checkpoint import load_checkpoint, save_checkpoint
    from keydance.model.transformer import build_transformer_config, widen_plain_weights

    if not PLAIN.is_file():
        pytest.skip("no plain checkpoint")
    ck = load_checkpoint(PLAIN)
    cfg = build_transformer_config("cpu", str(REPO / "configs" / "controls" / "c1.json"))
    state = widen_plain_weights(ck, cfg)
    g = torch.Generator().manual_seed(0)
    w = state["frame_in.weight"]
    w[:, -6:] = torch.randn(w.shape[0], 6, generator=g) * 0.05
    state["head.weight"][-3:] = torch.randn(3, state["head.weight"].shape[1], generator=g) * 0.05
    path = tmp_path_factory.mktemp("controls") / "controls.pt"
    save_checkpoint({**ck, "model": state, "config": cfg.to_dict()}, path)
    return path


def _net(path):
    from keydance.checkpoint import build_model, load_checkpoint

    return build_model(load_checkpoint(path))


def _clip():
    from keydance.features import motion_features
    from keydance.io import load_motion

    motion = load_motion(CLIP, skeleton="melody")
    skel = motion.skeleton
    return motion, skel, motion.select(skel.joints), motion_features(motion, skel)


@needs_data
@pytest.mark.parametrize("level", ["recorded", "speeds", "sketch", "keys"])
def test_every_level_keeps_keys_and_its_path(controls_ck, level):
    from keydance.synthesis.inference import generate, requests_from_motion
    from keydance.synthesis.levels import straight_line

    net, _, skel = _net(controls_ck)
    _, _, pos, feats = _clip()
    k1, N = 200, 40
    [req] = requests_from_motion(pos, feats, [k1], N, level)
    [out] = generate(net, [req], skel, follow=False)
    r = skel.root_index
    np.testing.assert_allclose(out[[0, -1]], pos[[k1, k1 + N]], atol=1e-5)
    root = out[:, r]
    if level in ("recorded", "speeds"):  # the clip's path, followed exactly
        np.testing.assert_allclose(root, feats.root_position[k1:k1 + N + 1], atol=1e-3)
    elif level == "sketch":  # the straight line, followed on the floor; the height is the model's
        line = straight_line(pos[k1, r], pos[k1 + N, r], N)
        np.testing.assert_allclose(root[:, [0, 2]], line[:, [0, 2]], atol=1e-3)
    else:  # predicted: the keys' roots exact, the rest the model's own
        line = straight_line(pos[k1, r], pos[k1 + N, r], N)
        assert np.abs(root[1:-1] - line[1:-1]).max() > 1e-3
    np.testing.assert_allclose(root[[0, -1]], pos[[k1, k1 + N], r], atol=1e-5)


@needs_data
def test_each_level_reads_only_what_it_is_given(controls_ck):
    """At keys the in-between frames are never read; at sketch only the five mean speeds; at
    speeds only those and the root path."""
    import dataclasses

    from keydance.features import motion_features
    from keydance.synthesis.inference import model_predict_fn

    net, _, skel = _net(controls_ck)
    motion, _, pos, _ = _clip()
    k1, N = 300, 50
    rng = np.random.default_rng(1)

    def with_inside(new):
        p = motion.positions.copy()
        p[k1 + 1:k1 + N] = new
        return dataclasses.replace(motion, _positions=p)

    def run(level, m):
        return model_predict_fn(net, skel, follow=False, level=level)(m, [(k1, N)])[0]

    noise = with_inside(rng.normal(0, 50, motion.positions[k1 + 1:k1 + N].shape))
    np.testing.assert_array_equal(run("keys", motion), run("keys", noise))
    assert np.abs(run("recorded", motion) - run("recorded", noise)).max() > 1.0  # the test can fail

    # Sketch: another motion with the same mean speeds per part gives the same output. Reversing the
    # in-between frames keeps every part's mean speed over frames k1+1..k2 nearly (not the steps
    # onto the keys), so compare the levels' reads through the factors the level resolves.
    from keydance.synthesis.levels import resolve

    f = motion_features(motion, skel)
    s = resolve("sketch", f.root_position[k1], f.root_position[k1 + N], N, factors=f.velocity_factors[k1:k1 + N + 1])
    assert np.ptp(s.factors[1:], axis=0).max() == 0  # one speed per part
    np.testing.assert_allclose(s.factors[1], f.velocity_factors[k1 + 1:k1 + N + 1].mean(0))
    shuffled = f.velocity_factors[k1:k1 + N + 1].copy()
    shuffled[1:] = rng.permutation(shuffled[1:])
    s2 = resolve("sketch", f.root_position[k1], f.root_position[k1 + N], N, factors=shuffled,
                 trajectory=f.root_position[k1:k1 + N + 1] + 30.0)
    np.testing.assert_allclose(s2.factors, s.factors)
    np.testing.assert_array_equal(s2.trajectory, s.trajectory)  # the path is not read at sketch
    sp = resolve("speeds", f.root_position[k1], f.root_position[k1 + N], N, factors=shuffled,
                 trajectory=f.root_position[k1:k1 + N + 1])
    np.testing.assert_allclose(sp.factors, s.factors)
    np.testing.assert_array_equal(sp.trajectory, f.root_position[k1:k1 + N + 1])


@needs_data
def test_plain_model_refuses_keys_level():
    from keydance.errors import KeydanceError
    from keydance.synthesis.inference import model_predict_fn

    net, _, skel = _net(PLAIN)
    with pytest.raises(KeydanceError, match="cannot serve control level 'keys'"):
        model_predict_fn(net, skel, level="keys")


@needs_data
def test_chain_request_gives_every_key_and_the_api_result(controls_ck, tmp_path):
    from keydance.synthesis.inference import generate_chain

    net, _, skel = _net(controls_ck)
    _, _, pos, feats = _clip()
    keys = [100, 130, 170, 180]
    req = tmp_path / "req.jsonl"
    req.write_text(json.dumps({"clip": str(CLIP), "keys": keys, "controls": "keys"}) + "\n"
                   + json.dumps({"clip": str(CLIP), "start": 400, "length": 20, "controls": "sketch"}) + "\n")
    r = run_cli("inbetween", "--checkpoint", controls_ck, "--requests", req, "--out", tmp_path / "o.npz", "--no-follow")
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "o.npz") as z:
        chain, root, pair = z["positions_0"], z["root_0"], z["positions_1"]
    assert chain.shape == (81, 21, 3) and pair.shape == (21, 21, 3)
    np.testing.assert_allclose(chain[np.array(keys) - 100], pos[keys], atol=1e-5)
    np.testing.assert_allclose(root, chain[:, skel.root_index])
    api = generate_chain(net, skel, pos[keys], keys, "keys", before=pos[99])
    np.testing.assert_allclose(chain, api, atol=1e-6)


@needs_data
def test_evaluate_rows_per_level(controls_ck, tmp_path):
    r = run_cli("evaluate", "--checkpoint", controls_ck, "--methods", "interpolation", "model", "--controls",
                "sketch", "keys", "--follow", "off", "--split", "all", "--lengths", "10", "--stride", "400",
                "--data", CLIP, "--out", tmp_path / "ev")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "ev" / "results.json").read_text())["results"]
    assert {"Interpolation @ sketch", "Interpolation @ keys", "controls (network only) @ sketch",
            "controls (network only) @ keys"} <= set(res)
    # Interpolation's pose does not depend on the path: the same LRP at both levels.
    assert res["Interpolation @ sketch"]["lengths"]["10"]["LRP"] == pytest.approx(
        res["Interpolation @ keys"]["lengths"]["10"]["LRP"])


@needs_data
def test_synthesize_uses_the_levels(controls_ck):
    import keydance

    keys = [f"{MELODY / 'DANCE_W_4'}@100", f"{CLIP}@160", f"{MELODY / 'DANCE_W_4'}@220"]
    r = keydance.synthesize(str(controls_ck), keys, [40, 40], variants=2, follow=False)
    assert (r.path_mode, r.factor_mode) == ("none", "none")
    assert r.variant_spread > 1.0  # the candidates differ
    r = keydance.synthesize(str(controls_ck), keys, [40, 40], trajectory="spline", velocity_scale=1.2)
    assert (r.path_mode, r.factor_mode) == ("rough", "segment")
    same = [f"{CLIP}@100", f"{CLIP}@140"]
    r = keydance.synthesize(str(controls_ck), same, [40])
    assert (r.path_mode, r.factor_mode) == ("exact", "curve")
    r = keydance.synthesize(str(PLAIN), keys, [40, 40])  # a plain model gets every control
    assert (r.path_mode, r.factor_mode) == ("exact", "curve")


@needs_data
@pytest.mark.parametrize("args, message", [
    (["--stride", "0"], "--stride must be at least 1"),
    (["--lengths", "100000"], "a transition is 5 to 400 frames"),
    (["--lengths", "390", "--split", "all", "--data", str(MELODY / "DANCE_C_8")], None),
    (["--controls", "everything"], "invalid choice"),
])
def test_evaluate_refuses_in_one_line(args, message):
    base = ["evaluate", "--methods", "interpolation"]
    if "--data" not in args:
        args = args + ["--data", str(CLIP)]
    r = run_cli(*base, *args)
    if message is None:  # DANCE_C_8 is long enough for 390: a length that fits is scored
        assert r.returncode == 0, r.stderr
        return
    assert r.returncode == 2
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@needs_data
def test_evaluate_refuses_a_length_no_clip_fits_and_a_file_as_out(tmp_path):
    import shutil

    import dataclasses

    from keydance.io import load_motion, save_motion

    motion = load_motion(CLIP, skeleton="melody")
    short = tmp_path / "short.npz"
    save_motion(dataclasses.replace(motion, _positions=motion.positions[:120]), short)
    r = run_cli("evaluate", "--methods", "interpolation", "--lengths", "150", "--split", "all", "--data", short)
    assert r.returncode == 2 and "no transition of" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    f = tmp_path / "out.txt"
    f.write_text("mine")
    r = run_cli("evaluate", "--methods", "interpolation", "--lengths", "10", "--data", CLIP, "--out", f)
    assert r.returncode == 2 and "names a file" in r.stderr
    assert f.read_text() == "mine"
    shutil.rmtree(tmp_path, ignore_errors=True)


@needs_data
@pytest.mark.parametrize("request_line, message", [
    ({"clip": str(CLIP), "start": 0, "length": 2}, "a transition is 5 to 400"),
    ({"clip": str(CLIP), "start": 0, "length": 1000}, "a transition is 5 to 400"),
    ({"clip": str(CLIP), "start": 0, "lenght": 10}, "unknown request field 'lenght'"),
    ({"clip": str(CLIP), "start": 0, "length": 10, "controls": "everything"}, "unknown controls level"),
    ({"clip": str(CLIP), "keys": [10, 30, 20]}, "increasing order"),
    ({"clip": str(CLIP), "keys": [10]}, "at least two"),
    ({"clip": str(CLIP), "keys": [10, 30], "start": 10}, "not both"),
])
def test_inbetween_refuses_in_one_line(tmp_path, request_line, message):
    req = tmp_path / "req.jsonl"
    req.write_text(json.dumps(request_line) + "\n")
    r = run_cli("inbetween", "--method", "interpolation", "--requests", req, "--out", tmp_path / "o.npz")
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and ":1:" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "o.npz").exists()


@needs_data
def test_inbetween_refuses_a_level_the_checkpoint_cannot_serve(tmp_path):
    req = tmp_path / "req.jsonl"
    req.write_text(json.dumps({"clip": str(CLIP), "start": 0, "length": 10, "controls": "keys"}) + "\n")
    r = run_cli("inbetween", "--checkpoint", PLAIN, "--requests", req, "--out", tmp_path / "o.npz")
    assert r.returncode == 2 and "cannot serve control level 'keys'" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@needs_data
def test_slim_refuses_a_version_over_lines(tmp_path):
    r = run_cli("slim", PLAIN, "-o", tmp_path / "s.pt", "--version", "melody\nv2")
    assert r.returncode == 2 and "--version" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "s.pt").exists()
