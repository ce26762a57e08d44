"""The chain protocol (keydance.evaluate.chains): windows, fills, scoring, the model's chain."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MELODY, REPO, torch_threads

from keydance.errors import KeydanceError
from keydance.evaluate.chains import (
    catmull_rom,
    chain_errors,
    chain_keys,
    chain_windows,
    format_chains,
    interpolation_fill,
    model_fill,
    score_chains,
    spline_fill,
)

CLIP = MELODY / "DANCE_W_10"  # a test clip of checkpoints/melody.pt, 1224 frames
CHECKPOINT = REPO / "checkpoints" / "melody-per-frame-controls.pt"  # it needs a path: refused at keys
needs_clip = pytest.mark.skipif(not CLIP.is_dir(), reason=f"motion data not found at {CLIP}")


@pytest.fixture(scope="module")
def clip():
    from keydance.io import load_motion

    if not CLIP.is_dir():
        pytest.skip(f"motion data not found at {CLIP}")
    return load_motion(CLIP, skeleton="melody")


@pytest.fixture(scope="module")
def model():
    if not CHECKPOINT.is_file():
        pytest.skip("no shipped checkpoint")
    from keydance.checkpoint import build_model, load_checkpoint

    net, _, skel = build_model(load_checkpoint(CHECKPOINT))
    return net, skel


def _gt(clip):
    return clip.select(clip.skeleton.joints)


def test_chain_windows_as_specified():
    assert chain_windows(240).tolist() == []
    assert chain_windows(241).tolist() == [0]
    assert chain_windows(480).tolist() == [0, 120]
    assert chain_windows(481).tolist() == [0, 120, 240]
    starts = chain_windows(1224)
    assert starts.tolist() == list(range(0, 961, 120)) and starts[-1] + 241 <= 1224 < starts[-1] + 120 + 241
    for gap in (10, 30, 60):
        keys = chain_keys(120, gap)
        assert keys[0] == 120 and keys[-1] == 360 and np.all(np.diff(keys) == gap)
        assert len(keys) == 240 // gap + 1
    with pytest.raises(KeydanceError):
        chain_keys(0, 7)


def test_catmull_rom_passes_through_keys_and_is_c1():
    rng = np.random.default_rng(0)
    t = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    p = rng.normal(size=(5, 3))
    assert np.allclose(catmull_rom(t, p, t), p, atol=1e-12)
    eps = 1e-5
    for knot in t[1:-1]:
        left = (catmull_rom(t, p, [knot])[0] - catmull_rom(t, p, [knot - eps])[0]) / eps
        right = (catmull_rom(t, p, [knot + eps])[0] - catmull_rom(t, p, [knot])[0]) / eps
        i = int(knot // 10)
        assert np.allclose(left, right, atol=1e-3)
        assert np.allclose(left, (p[i + 1] - p[i - 1]) / 20.0, atol=1e-3)  # uniform Catmull-Rom tangent
    # End tangent: the one-sided difference (the end segment's chord), not half of it.
    start = (catmull_rom(t, p, [eps])[0] - p[0]) / eps
    assert np.allclose(start, (p[1] - p[0]) / 10.0, atol=1e-3)


@needs_clip
@pytest.mark.parametrize("fill", [interpolation_fill, spline_fill], ids=["interpolation", "spline"])
def test_baseline_fills_keep_keys_exact(clip, fill):
    gt = _gt(clip)
    keys = chain_keys(240, 30)
    pos = fill(clip, keys)
    assert pos.shape == (241, gt.shape[1], 3)
    rel = np.asarray(keys) - keys[0]
    assert np.array_equal(pos[rel], gt[keys])
    assert np.isfinite(pos).all()


@needs_clip
def test_spline_is_c1_at_inner_keys_unlike_interpolation(clip):
    from keydance.features import compute_features

    keys = chain_keys(360, 30)
    jumps = {}
    for name, fill in (("interpolation", interpolation_fill), ("spline", spline_fill)):
        f = compute_features(fill(clip, keys), clip.skeleton)
        x = np.concatenate([f.local_positions.reshape(241, -1), f.root_position, np.unwrap(f.facing_angle)[:, None]], 1)
        second = np.abs(np.diff(x, 2, axis=0))  # (239, D): entry i is the velocity jump at frame i+1
        inner = np.asarray(keys[1:-1]) - keys[0]
        at_keys = second[inner - 1].max(1)  # velocity jump across each inner key
        others = np.delete(second, np.concatenate([inner - 1, inner - 2, inner]), axis=0).max()
        jumps[name] = (at_keys, others)
    interp_keys, interp_others = jumps["interpolation"]
    spline_keys, spline_others = jumps["spline"]
    # Interpolation's velocity breaks at the keys: the jump there dwarfs any between them.
    assert interp_keys.min() > 20 * interp_others
    # The spline's does not: across a key the velocity changes no more than between frames elsewhere.
    assert spline_keys.max() <= 1.5 * spline_others
    assert spline_keys.mean() < 0.2 * interp_keys.mean()


@needs_clip
def test_scoring_excludes_the_keys(clip):
    gt = _gt(clip)
    shift = np.array([3.0, 0.0, 4.0])  # 5 cm, the same for every joint: no root-relative change

    def fill(motion, keys):
        pos = gt[keys[0]:keys[-1] + 1].copy()
        pos += shift
        pos[np.asarray(keys) - keys[0]] += 100.0  # wrong keys must not count
        return pos

    res = score_chains(fill, [clip], gaps=(10, 60))
    for gap, n_keys in ((10, 25), (60, 5)):
        g = res["gaps"][gap]
        assert g["count"] == 9 and g["frames"] == 241 - n_keys
        assert g["world"] == pytest.approx(5.0) and g["root"] == pytest.approx(5.0)
        assert g["LRP"] == pytest.approx(0.0, abs=1e-9)
    exact = score_chains(lambda m, k: gt[k[0]:k[-1] + 1] + 0.0, [clip], gaps=(30,))
    assert exact["gaps"][30]["LRP"] == 0.0 and exact["gaps"][30]["world"] == 0.0
    table = format_chains({"shifted": res})
    assert "| shifted | 0.00 | 0.00 | 5.00 | 5.00 | 5.00 | 5.00 |" in table


@needs_clip
def test_chain_lrp_means_what_a_transition_lrp_means(clip):
    """On one segment the chain's errors are the transition's (frames k1+1..k2) without frame k2,
    where both are 0: so chain * (N-1) == transition * N."""
    from keydance.metrics import transition_metrics

    gt = _gt(clip)
    k1, n = 500, 30
    pred = spline_fill(clip, [k1, k1 + 15, k1 + n])
    ours = chain_errors(pred, gt[k1:k1 + n + 1], [k1, k1 + n], clip.skeleton)
    theirs = transition_metrics(pred, gt[k1:k1 + n + 1], clip.skeleton)
    assert ours["lrp"] * (n - 1) == pytest.approx(theirs["lrp"][0] * n)
    assert ours["world"] * (n - 1) == pytest.approx(theirs["mpjpe"][0] * n)
    assert ours["lrp"] > 1.0


@needs_clip
def test_model_fill_recorded_matches_generate_per_segment(clip, model):
    from keydance.features import motion_features
    from keydance.synthesis.inference import Request, generate, generate_chain
    from keydance.synthesis.levels import resolve

    net, skel = model
    gt = clip.select(skel.joints)
    feats = motion_features(clip, skel)
    chains = [[0, 20, 40], [300, 310, 340, 350]]
    with torch_threads(1):
        fill = model_fill(net, skel, "recorded")
        together = fill.many(clip, chains)
        for keys, got in zip(chains, together):
            alone = fill(clip, keys)
            assert np.array_equal(alone[np.asarray(keys) - keys[0]], gt[keys])
            assert np.allclose(alone, got, atol=1e-3)  # batched with another chain or not
            # By hand: one request per segment, the frame before each later key the generated one.
            mine, before = [gt[keys[0]]], (gt[keys[0] - 1] if keys[0] > 0 else None)
            for a, b in zip(keys[:-1], keys[1:]):
                c = resolve("recorded", feats.root_position[a], feats.root_position[b], b - a,
                            trajectory=feats.root_position[a:b + 1], factors=feats.velocity_factors[a:b + 1])
                seg = generate(net, [Request(gt[a], gt[b], c.trajectory, c.factors, before, c.path_mode,
                                             c.factor_mode)], skel, follow=False)[0]
                mine += list(seg[1:])
                before = seg[-2]
            assert np.array_equal(alone, np.stack(mine))
            # And as inference.generate_chain fills one chain.
            lo, hi = keys[0], keys[-1] + 1
            chain = generate_chain(net, skel, gt[keys], keys, "recorded", trajectory=feats.root_position[lo:hi],
                                   factors=feats.velocity_factors[lo:hi], before=gt[lo - 1] if lo > 0 else None)
            assert np.allclose(alone, chain, atol=1e-9)


@needs_clip
def test_model_fill_levels(clip, model):
    net, skel = model
    with pytest.raises(KeydanceError, match="cannot serve control level 'keys'"):
        model_fill(net, skel)  # the default level, keys: this checkpoint needs a path and factors
    with pytest.raises(KeydanceError, match="unknown control level"):
        model_fill(net, skel, "nothing")
    gt = clip.select(skel.joints)
    keys = [600, 630, 660]
    with torch_threads(1):
        for level in ("speeds", "sketch"):
            pos = model_fill(net, skel, level)(clip, keys)
            assert np.array_equal(pos[[0, 30, 60]], gt[keys]) and np.isfinite(pos).all()
        res = score_chains(model_fill(net, skel, "recorded"), [clip], gaps=(60,))
    assert res["gaps"][60]["count"] == 9 and res["gaps"][60]["root"] < 1e-3  # the recorded path (float32)
