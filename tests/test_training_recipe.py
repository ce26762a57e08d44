"""Issue 10: honest splits, the fast training step, the learning-rate recipe, one run per folder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import MELODY, needs_data, run_cli
from test_train import TINY, _random_batch

from keydance.checkpoint import load_checkpoint
from keydance.data.cache import read_index
from keydance.errors import KeydanceError
from keydance.model import KeydanceNet, build_config, use_reference_step
from keydance.model.config import ModelConfig, TrainConfig, apply_overrides
from keydance.skeleton import get_skeleton
from keydance.training import data as training_data
from keydance.training import loop as training_loop
from keydance.training.curriculum import Curriculum
from keydance.training.losses import compute_losses
from keydance.training.runs import hold_run_lock


def _small_net():
    """The melody skeleton and a small KeydanceNet, seeded: the loss tests' network."""
    skel = get_skeleton("melody")
    mc = ModelConfig(enc_hidden=(32, 16), dec_hidden=(32, 16), lstm_hidden=16, tf_heads=2, tf_head_dim=8, tf_ff=16,
                     ctrl_out=16)
    torch.manual_seed(0)
    return skel, KeydanceNet(mc, skel)


CLIPS = ("DANCE_C_4", "DANCE_W_1", "DANCE_R_2", "DANCE_W_2", "DANCE_W_3")


@pytest.fixture(scope="module")
def cache5(tmp_path_factory):
    if not MELODY.is_dir():
        pytest.skip("melody data not found")
    out = tmp_path_factory.mktemp("cache") / "melody"
    r = run_cli("prepare", *[MELODY / c for c in CLIPS], "-o", out, "--quiet", "--test-fraction", "0.2",
                "--val-fraction", "0.2")
    assert r.returncode == 0, r.stderr
    return out


@needs_data
def test_training_never_sees_the_test_clips(cache5, tmp_path, monkeypatch):
    index = read_index(cache5)
    split = {c["name"]: c["split"] for c in index["clips"]}
    assert sorted(split.values()) == ["test", "train", "train", "train", "val"]
    seen = {}
    real_sampler, real_windows = training_data.WindowSampler, training_loop.validation_windows

    def sampler(clips, *a, **k):
        seen["train"] = [c.name for c in clips]
        return real_sampler(clips, *a, **k)

    def windows(clips, *a, **k):
        seen["val"] = [c.name for c in clips]
        return real_windows(clips, *a, **k)

    monkeypatch.setattr(training_data, "WindowSampler", sampler)
    monkeypatch.setattr(training_loop, "validation_windows", windows)
    cfg = build_config("cpu")
    apply_overrides(cfg, TINY)
    training_loop.train(cfg, [str(cache5)], str(tmp_path / "run"), max_steps=2, progress=False)
    # training reads each training clip as its pieces (the stretches the split did not leave out)
    assert sorted(set(seen["train"])) == sorted(n for n, s in split.items() if s == "train")
    assert seen["val"] == [n for n, s in split.items() if s == "val"]
    ck = load_checkpoint(tmp_path / "run" / "checkpoint-best.pt")
    assert ck["split"] == split  # stored in every checkpoint, with the stretches training left out
    assert ck["excluded"] == {c["name"]: c["excluded"] for c in index["clips"] if c.get("excluded")}
    vals = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert any("validation" in v and v["wall_s"] >= 0 for v in vals)


@pytest.mark.parametrize("cfg", [dict(), dict(one_lstm=True), dict(no_vfac=True), dict(condition_fc=True)])
def test_fast_step_gives_the_plain_steps_loss_and_gradients(cfg):
    skel = get_skeleton("melody")
    mc = ModelConfig(enc_hidden=(32, 16), dec_hidden=(32, 16), lstm_hidden=16, tf_heads=2, tf_head_dim=8, tf_ff=16,
                     ctrl_out=16, interp_prior=True, **cfg)
    loss_cfg = build_config("cpu").loss
    results = []
    for reference in (True, False):
        use_reference_step(reference)
        try:
            torch.manual_seed(0)
            net = KeydanceNet(mc, skel)
            batch = _random_batch(skel, 6, 17)
            pred = net(batch, beta=0.5, generator=torch.Generator().manual_seed(3))
            loss = compute_losses(pred, batch, net, loss_cfg, batch["bones"])["total"]
            loss.backward()
            results.append((float(loss), [p.grad.clone() for p in net.parameters()]))
        finally:
            use_reference_step(False)
    (l_ref, g_ref), (l_fast, g_fast) = results
    assert l_fast == pytest.approx(l_ref, rel=1e-5)
    for a, b in zip(g_ref, g_fast):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)


def test_learning_rate_schedule():
    c = TrainConfig(lr=2e-3, steps=100, lr_schedule="cosine", warmup_steps=10, lr_final=0.05)
    cur = Curriculum(c)
    assert cur.lr(0) == pytest.approx(2e-4) and cur.lr(9) == pytest.approx(2e-3)
    assert cur.lr(10) == pytest.approx(2e-3)
    assert cur.lr(55) == pytest.approx(2e-3 * (0.05 + 0.95 * 0.5))
    assert cur.lr(100) == pytest.approx(1e-4)
    lrs = [cur.lr(s) for s in range(10, 101)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    assert Curriculum(TrainConfig()).lr(500) == 1e-4  # the paper's: constant
    # a step budget holds the curriculum at its last lengths instead of stopping
    assert cur.lengths(10_000) == cur.lengths(65) == (57, 70)
    assert not cur.done(10_000, step=99) and cur.done(10_000, step=100)
    with pytest.raises(Exception, match="lr_schedule"):
        Curriculum(TrainConfig(lr_schedule="linear"))


@pytest.mark.slow
@needs_data
def test_cosine_recipe_resumes_exactly(cache5, tmp_path):
    cfg = dict(TINY, train=dict(TINY["train"], steps=6, lr_schedule="cosine", warmup_steps=2, val_every=3,
                                lr=3e-3))
    path = tmp_path / "recipe.json"
    path.write_text(json.dumps(cfg))
    base = ("train", "--preset", "cpu", "--config", path, "--data", cache5, "--quiet", "--threads", "1")
    assert run_cli(*base, "--out", tmp_path / "straight").returncode == 0
    assert run_cli(*base, "--out", tmp_path / "split", "--max-steps", "4").returncode == 0
    r = run_cli(*base, "--out", tmp_path / "split", "--resume")
    assert r.returncode == 0, r.stderr
    a = load_checkpoint(tmp_path / "straight" / "checkpoint-last.pt")
    b = load_checkpoint(tmp_path / "split" / "checkpoint-last.pt")
    assert a["step"] == b["step"] == 6
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


@needs_data
def test_second_run_on_a_folder_stops_naming_the_holder(cache5, tmp_path, tiny_config_path):
    run = tmp_path / "run"
    run.mkdir()
    lock = hold_run_lock(run)  # this process plays the first run
    try:
        r = run_cli("train", "--preset", "cpu", "--config", tiny_config_path, "--data", cache5, "--out", run,
                    "--quiet", "--max-steps", "1")
        assert r.returncode == 2
        err = r.stderr.strip()
        assert len(err.splitlines()) == 1 and "another training run" in err
        import os

        assert f"pid {os.getpid()}" in err
    finally:
        lock.close()
    assert (run / ".lock").is_file()  # the first run is gone; its lock file stays behind, unlocked


@pytest.mark.slow
@needs_data
def test_a_folder_whose_run_is_gone_trains_and_resumes(cache5, tmp_path, tiny_config_path):
    """The lock file a finished run leaves behind (unlocked) stops neither a new run nor --resume."""
    run = tmp_path / "run"
    run.mkdir()
    hold_run_lock(run).close()
    assert (run / ".lock").is_file()
    r = run_cli("train", "--preset", "cpu", "--config", tiny_config_path, "--data", cache5, "--out", run,
                "--quiet", "--max-steps", "1")
    assert r.returncode == 0, r.stderr
    r = run_cli("train", "--preset", "cpu", "--config", tiny_config_path, "--data", cache5, "--out", run,
                "--quiet", "--max-steps", "2", "--resume")
    assert r.returncode == 0, r.stderr
    assert load_checkpoint(run / "checkpoint-last.pt")["step"] == 2


@pytest.fixture
def tiny_config_path(tmp_path):
    p = tmp_path / "tiny.json"
    p.write_text(json.dumps(TINY))
    return p


def test_cosine_can_start_late():
    c = TrainConfig(lr=1e-3, steps=200, lr_schedule="cosine", decay_start=100, lr_final=0.1)
    cur = Curriculum(c)
    assert cur.lr(0) == cur.lr(99) == cur.lr(100) == 1e-3
    assert cur.lr(150) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))
    assert cur.lr(200) == pytest.approx(1e-4)


def test_vfac_unit_weighs_the_factor_loss():
    skel, net = _small_net()
    batch = _random_batch(skel, 4, 9)
    pred = net(batch)
    cfg = build_config("cpu").loss
    ten = compute_losses(pred, batch, net, cfg, batch["bones"])["vfac"]
    cfg.vfac_unit = 1.0
    one = compute_losses(pred, batch, net, cfg, batch["bones"])["vfac"]
    assert float(one) == pytest.approx(100 * float(ten), rel=1e-5)


@pytest.mark.parametrize("N", [9, 14])  # both branches of L_key: N <= 2m and N > 2m
def test_key_unit_weighs_the_keyframe_loss(N):
    skel, net = _small_net()
    batch = _random_batch(skel, 4, N)
    pred = net(batch)
    cfg = build_config("cpu").loss
    ten = compute_losses(pred, batch, net, cfg, batch["bones"])
    cfg.key_unit = 100.0
    hundred = compute_losses(pred, batch, net, cfg, batch["bones"])
    assert float(hundred["key"]) == pytest.approx(float(ten["key"]) / 100, rel=1e-5)
    assert float(hundred["rec"]) == float(ten["rec"]) and float(hundred["vfac"]) == float(ten["vfac"])
    assert float(hundred["total"]) < float(ten["total"])


@pytest.mark.slow
def test_compiled_step_gives_the_eager_loss():
    from keydance.model.compiled import compile_per_frame

    skel = get_skeleton("melody")
    mc = ModelConfig(enc_hidden=(32, 16), dec_hidden=(32, 16), lstm_hidden=16, tf_heads=2, tf_head_dim=8, tf_ff=16,
                     ctrl_out=16, interp_prior=True)
    loss_cfg = build_config("cpu").loss
    out = []
    for compiled in (False, True):
        torch.manual_seed(0)
        net = KeydanceNet(mc, skel)
        keys = set(net.state_dict())
        if compiled:
            compile_per_frame(net)
            assert set(net.state_dict()) == keys  # the checkpoint format stays
        batch = _random_batch(skel, 3, 6)
        pred = net(batch, beta=0.5, generator=torch.Generator().manual_seed(3))
        loss = compute_losses(pred, batch, net, loss_cfg, batch["bones"])["total"]
        loss.backward()
        out.append((float(loss.detach()), net.state_encoder[0].weight.grad.clone()))
        if compiled:
            # Another length, and scheduled sampling off, reuse the compiled frame step: its inputs'
            # shapes and strides do not depend on N (else every curriculum length recompiles).
            from torch._dynamo.utils import counters

            graphs = counters["stats"]["unique_graphs"]
            for n, beta in ((9, 0.0), (4, 0.5)):
                net(_random_batch(skel, 3, n), beta=beta, generator=torch.Generator().manual_seed(3))
            assert counters["stats"]["unique_graphs"] == graphs
    assert out[1][0] == pytest.approx(out[0][0], rel=1e-5)
    assert torch.allclose(out[0][1], out[1][1], rtol=1e-4, atol=1e-6)


@pytest.mark.slow
@needs_data
def test_resume_refuses_data_with_another_split(cache5, tmp_path, tiny_config_path):
    base = ("train", "--preset", "cpu", "--config", tiny_config_path, "--quiet", "--threads", "1")
    assert run_cli(*base, "--data", cache5, "--out", tmp_path / "run", "--max-steps", "1").returncode == 0
    other = tmp_path / "other-cache"
    r = run_cli("prepare", *[MELODY / c for c in CLIPS], "-o", other, "--quiet", "--margin", "20")
    assert r.returncode == 0, r.stderr
    r = run_cli(*base, "--data", other, "--out", tmp_path / "run", "--resume", "--max-steps", "2")
    assert r.returncode == 2 and "split" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.slow
@needs_data
def test_max_minutes_stops_with_a_resumable_checkpoint(cache5, tmp_path, tiny_config_path):
    """--max-minutes: a budget that is over after the first step stops the run there (not at
    --max-steps), saves checkpoint-last, and --resume goes on from it; a non-positive budget is a
    one-line error."""
    run = tmp_path / "run"
    base = ("train", "--preset", "cpu", "--config", tiny_config_path, "--data", cache5, "--out", run,
            "--quiet", "--threads", "1")
    r = run_cli(*base, "--max-steps", "50", "--max-minutes", "1e-6")
    assert r.returncode == 0, r.stderr
    assert load_checkpoint(run / "checkpoint-last.pt")["step"] == 1
    assert run_cli(*base, "--max-steps", "3", "--resume").returncode == 0
    assert load_checkpoint(run / "checkpoint-last.pt")["step"] == 3
    r = run_cli(*base, "--max-steps", "4", "--resume", "--max-minutes", "0")
    assert r.returncode == 2 and "--max-minutes" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.slow
@needs_data
def test_no_compile_overrides_a_resumed_runs_config(cache5, tmp_path, tiny_config_path):
    """A run whose checkpoint asks for train.compile resumes eager with --no-compile, and its later
    checkpoints say so (the step stays the same numbers; compiling anew costs minutes)."""
    run = tmp_path / "run"
    base = ("train", "--preset", "cpu", "--config", tiny_config_path, "--data", cache5, "--out", run,
            "--quiet", "--threads", "1")
    assert run_cli(*base, "--max-steps", "1").returncode == 0
    last = run / "checkpoint-last.pt"
    ck = torch.load(last, weights_only=True)
    ck["config"]["train"]["compile"] = True
    torch.save(ck, last)
    r = run_cli(*base, "--max-steps", "2", "--resume", "--no-compile")
    assert r.returncode == 0, r.stderr
    after = load_checkpoint(last)
    assert after["step"] == 2 and after["config"]["train"]["compile"] is False


@pytest.mark.slow
@needs_data
def test_init_from_starts_a_fine_tune_from_the_weights(cache5, tmp_path, tiny_config_path):
    """--init-from: the new run's step count starts at 0, its network starts from the checkpoint's
    weights (a 0-step run writes them back unchanged), its config records where it came from; a
    checkpoint of another split or another network is refused in one line."""
    base = ("train", "--preset", "cpu", "--config", tiny_config_path, "--quiet", "--threads", "1")
    assert run_cli(*base, "--data", cache5, "--out", tmp_path / "a", "--max-steps", "2", "--seed", "7").returncode == 0
    src = tmp_path / "a" / "checkpoint-last.pt"
    r = run_cli(*base, "--data", cache5, "--out", tmp_path / "b", "--max-steps", "1", "--init-from", src)
    assert r.returncode == 0, r.stderr
    a, b = load_checkpoint(src), load_checkpoint(tmp_path / "b" / "checkpoint-last.pt")
    assert b["step"] == 1 and b["config"]["train"]["init_from"] == str(src)
    fresh = tmp_path / "c"
    assert run_cli(*base, "--data", cache5, "--out", fresh, "--max-steps", "1").returncode == 0
    c = load_checkpoint(fresh / "checkpoint-last.pt")
    # one step from the checkpoint's weights (seed 7), not from fresh ones (seed 0)
    moved = lambda x: sum(float((x["model"][k].float() - a["model"][k].float()).abs().sum()) for k in a["model"])  # noqa: E731
    assert moved(b) < moved(c)
    other = tmp_path / "other-cache"
    assert run_cli("prepare", *[MELODY / c for c in CLIPS], "-o", other, "--quiet", "--margin", "20").returncode == 0
    r = run_cli(*base, "--data", other, "--out", tmp_path / "d", "--max-steps", "1", "--init-from", src)
    assert r.returncode == 2 and "split" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    wide = tmp_path / "wide.json"
    wide.write_text(json.dumps(dict(TINY, model=dict(TINY.get("model", {}), lstm_hidden=48))))
    r = run_cli("train", "--preset", "cpu", "--config", wide, "--quiet", "--threads", "1", "--data", cache5,
                "--out", tmp_path / "e", "--max-steps", "1", "--init-from", src)
    assert r.returncode == 2 and "network config" in r.stderr, r.stderr


@pytest.mark.slow
@needs_data
def test_validation_shared_by_ranks_equals_one_process(cache5, monkeypatch):
    """Under DDP every rank scores every world-th validation window and the per-transition
    metrics are pooled: the same numbers as one process scoring them all."""
    import torch.distributed as dist

    from keydance.data.cache import load_clips
    from keydance.training.validation import validate, validation_windows

    skel = get_skeleton("melody")
    torch.manual_seed(0)
    net = KeydanceNet(build_config("cpu", None).model, skel)
    clips = load_clips(cache5, split="train")[:2]
    windows = validation_windows(clips, (10, 20), stride=40, cap=256)
    assert all(len(p) >= 3 for p in windows.values())
    features = [c.features for c in clips]
    whole = validate(net, skel, features, windows, "cpu")
    # What each of two ranks would contribute, then the gather that pools them, faked in-process.
    shares = {}
    for rank in (0, 1):
        def keep(out, obj, rank=rank):
            shares.setdefault(rank, []).append(obj)
            out[:] = [obj, obj]

        monkeypatch.setattr(dist, "all_gather_object", keep)
        validate(net, skel, features, windows, "cpu", rank=rank, world=2)
    calls = iter(range(len(windows)))

    def pool(out, obj):
        k = next(calls)
        out[0], out[1] = shares[0][k], shares[1][k]

    monkeypatch.setattr(dist, "all_gather_object", pool)
    shared = validate(net, skel, features, windows, "cpu", rank=0, world=2)
    assert shared.keys() == whole.keys()
    for N in windows:
        for k in ("LRP", "AVF", "ART"):
            assert shared[N][k] == pytest.approx(whole[N][k], rel=1e-6)


def _val(step, lrp50):
    return {"step": step, "validation": {"50": {"LRP": lrp50, "AVF": 0.5, "ART": 1.0}, "mean_LRP": lrp50}}


def test_convergence_rule_on_the_best_validation_so_far():
    from keydance.render.training import convergence

    # Still falling: 60 by step 300 (the last quarter starts at 300 of 400), 50 at the end.
    falling = [_val(s, v) for s, v in ((100, 70.0), (200, 65.0), (300, 60.0), (400, 50.0))]
    c = convergence(falling)
    assert c["cut_step"] == 300 and c["best_at_cut"] == 60.0 and c["best_at_end"] == 50.0
    assert not c["converged"] and c["improvement"] == pytest.approx(1 / 6)
    # Flat within noise: a noisy rise after the cut does not count as an improvement.
    flat = [_val(s, v) for s, v in ((100, 70.0), (200, 50.0), (300, 49.9), (350, 51.0), (400, 49.8))]
    c = convergence(flat)
    assert c["converged"] and c["improvement"] == pytest.approx(0.1 / 49.9)
    assert convergence([_val(400, 50.0)]) is None  # nothing before the cut
    # Diverging: the best barely moved over the last quarter, but the run has turned away from it.
    diverging = [_val(s, v) for s, v in ((100, 70.0), (200, 63.1), (300, 62.6), (350, 66.0), (400, 71.0))]
    c = convergence(diverging)
    assert c["improvement"] < 0.01 and c["unstable"] and not c["converged"]
    from keydance.render.training import convergence_line

    assert "not converged by the 1% rule); unstable: the last validation, 71.00 cm, is 13% above" in \
        convergence_line(c)


def test_chained_fine_tune_counts_its_steps_on(tmp_path):
    from keydance.render.training import chain, convergence, read_metrics

    first = tmp_path / "a.jsonl"
    first.write_text("\n".join(json.dumps(r) for r in (
        {"step": 10, "total": 1.0}, _val(10, 60.0), {"step": 20, "total": 0.9}, _val(20, 55.0))))
    second = tmp_path / "b"
    second.mkdir()
    (second / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in (
        {"step": 10, "total": 0.8}, _val(10, 54.9), {"step": 20, "total": 0.7}, _val(20, 54.8))))
    steps, vals = chain(read_metrics(first), read_metrics(second))
    assert [r["step"] for r in steps] == [10, 20, 30, 40] and [r["step"] for r in vals] == [10, 20, 30, 40]
    c = convergence(vals)  # the last quarter of 40 steps starts at 30: 54.9 -> 54.8
    assert c["converged"] and c["best_at_cut"] == 54.9
    r = run_cli("plot-training", second, "--before", first, "-o", tmp_path / "p.png")
    assert r.returncode == 0, r.stderr
    assert "0.18% over the last quarter (converged by the 1% rule)" in r.stdout
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    r = run_cli("plot-training", first)  # a log file, no -o: the PNG goes beside it
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "training.png").read_bytes()[:4] == b"\x89PNG"


def test_control_augmentation_scales_the_factors_of_the_chosen_windows():
    import numpy as np

    from keydance.data.augment import scale_factor_controls
    from keydance.errors import KeydanceError

    rng = np.random.default_rng(3)
    vfac = rng.random((64, 11, 5)).astype(np.float32) + 0.5
    batch = {"vfac": vfac, "local": np.zeros((64, 11, 2, 3), np.float32)}
    out = scale_factor_controls(batch, np.random.default_rng(1), 0.25, (1.2, 1.6))
    chosen = out["gt_weight"] == 0
    assert 5 < chosen.sum() < 30 and set(np.unique(out["gt_weight"])) <= {0.0, 1.0}
    ratio = out["vfac"][:, 1:] / vfac[:, 1:]
    assert np.allclose(ratio, ratio[:, :1, :1])  # one scale per window, every frame and part
    assert np.all((ratio[chosen] >= 1.2 - 1e-6) & (ratio[chosen] <= 1.6 + 1e-6))
    assert np.array_equal(out["vfac"][~chosen], vfac[~chosen])
    assert np.array_equal(out["vfac"][:, 0], vfac[:, 0])  # the keyframe's own factor stays
    assert out["local"] is batch["local"] and np.array_equal(batch["vfac"], vfac)  # input untouched
    with pytest.raises(KeydanceError, match="vfac_aug"):
        scale_factor_controls(batch, rng, 0.0, (1.0, 1.5))
    assert "arrival_weight" not in out
    arrive = scale_factor_controls(batch, np.random.default_rng(1), 0.25, (1.2, 1.6), arrival=5.0)
    assert np.array_equal(arrive["arrival_weight"], np.where(chosen, 5.0, 0.0))
    with pytest.raises(KeydanceError, match="vfac_aug_arrival"):
        scale_factor_controls(batch, rng, 0.25, (1.2, 1.6), arrival=-1.0)


def test_arrival_weight_needs_control_augmentation(tmp_path):
    from keydance.errors import KeydanceError

    p = tmp_path / "c.json"
    p.write_text(json.dumps({"train": {"vfac_aug_arrival": 5.0}}))
    with pytest.raises(KeydanceError, match="vfac_aug_arrival .*needs train.vfac_aug"):
        build_config("cpu", str(p))
    p.write_text(json.dumps({"train": {"vfac_aug_arrival": 5.0, "vfac_aug": 0.25}}))
    assert build_config("cpu", str(p)).train.vfac_aug_arrival == 5.0


@pytest.mark.parametrize("train, match", [
    ({"vfac_aug": 1.5}, r"vfac_aug must be a number in \[0, 1\]"),
    ({"vfac_aug": 0.25, "vfac_aug_scale": [1.6, 1.2]}, "vfac_aug_scale a range"),
    ({"vfac_aug": 0.25, "vfac_aug_scale": [0.0, 1.2]}, r"vfac_aug_scale\[0\] must be a number in"),
    ({"vfac_aug": 0.25, "vfac_aug_arrival": -1.0}, "vfac_aug_arrival must be a number in"),
    ({"vfac_teacher": "t.pt"}, "vfac_teacher qualifies .*needs train.vfac_aug"),
])
def test_bad_control_augmentation_is_refused_at_start_up(tmp_path, train, match):
    """Refused by build_config, naming the config file, not at the first training step."""
    from keydance.errors import KeydanceError

    p = tmp_path / "c.json"
    p.write_text(json.dumps({"train": train}))
    with pytest.raises(KeydanceError, match=match) as err:
        build_config("cpu", str(p))
    assert str(p) in str(err.value)


@pytest.mark.parametrize("overrides, match", [
    ({"train": {"vfac_aug": "0.25"}}, r"train.vfac_aug must be a number, not '0.25'"),
    ({"train": {"vfac_aug_arrival": "25"}}, r"train.vfac_aug_arrival must be a number"),
    ({"train": {"steps": 1.5}}, r"train.steps must be a whole number, not 1.5"),
    ({"train": {"compile": 1}}, r"train.compile must be true or false, not 1"),
    ({"train": {"lr": True}}, r"train.lr must be a number, not True"),
    ({"train": {"lr_schedule": 2}}, r"train.lr_schedule must be a string"),
    ({"train": {"vfac_aug_scale": [1.2]}}, r"train.vfac_aug_scale must be a list of 2 values"),
    ({"train": {"vfac_aug_scale": 1.2}}, r"train.vfac_aug_scale must be a list, not 1.2"),
    ({"train": {"val_lengths": [10, "x"]}}, r"train.val_lengths\[1\] must be a whole number, not 'x'"),
    ({"model": {"enc_hidden": [256, 128.5]}}, r"model.enc_hidden\[1\] must be a whole number"),
    ({"train": {"nope": 1}}, r"unknown config key train.nope"),
    ({"source": "other.json"}, r"unknown config key source"),  # where a config came from is not a setting
    ({"loss": 3}, r"config loss must be a table"),
])
def test_config_values_of_the_wrong_type_are_refused_naming_the_file(tmp_path, overrides, match):
    from keydance.errors import KeydanceError

    p = tmp_path / "c.json"
    p.write_text(json.dumps(overrides))
    with pytest.raises(KeydanceError, match=match) as err:
        build_config("cpu", str(p))
    assert str(err.value).startswith(f"{p}: ")


def test_config_values_are_taken_as_their_fields_types(tmp_path):
    """A whole number where a float is expected is that float, a list where a tuple is that tuple;
    a config read back from a checkpoint (``to_dict``) is the same config."""
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"train": {"lr": 1, "vfac_aug": 0.25, "vfac_aug_scale": [1, 2], "val_lengths": [10, 20]},
                             "model": {"enc_hidden": [64, 32]}}))
    cfg = build_config("cpu", str(p))
    assert cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float)
    assert cfg.train.vfac_aug_scale == (1.0, 2.0) and all(isinstance(x, float) for x in cfg.train.vfac_aug_scale)
    assert cfg.train.val_lengths == (10, 20) and cfg.model.enc_hidden == (64, 32)
    assert type(cfg).from_dict(cfg.to_dict()) == cfg
    assert cfg.source == str(p) and "source" not in cfg.to_dict()  # kept for errors, not saved with the run


@needs_data
def test_cli_refuses_a_config_value_of_the_wrong_type(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train": {"vfac_aug": "0.25"}}))
    r = run_cli("train", "--preset", "cpu", "--config", bad, "--data", MELODY, "--out", tmp_path / "run")
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == f"keydance: error: {bad}: config train.vfac_aug must be a number, not '0.25'"
    assert not (tmp_path / "run").exists()


def test_control_augmented_windows_are_not_pulled_to_the_recorded_poses():
    """A window with gt_weight 0 has no recorded in-between poses: changing them does not change
    any loss term; the same change in a weighted window does. Weights of all 1 give the plain loss."""
    skel, net = _small_net()
    N = 9
    batch = _random_batch(skel, 4, N)
    pred = net(batch)
    cfg = build_config("cpu").loss
    plain = compute_losses(pred, batch, net, cfg, batch["bones"])
    ones = compute_losses(pred, dict(batch, gt_weight=torch.ones(4)), net, cfg, batch["bones"])
    assert all(float(ones[k]) == pytest.approx(float(plain[k]), rel=1e-6) for k in plain)
    w = torch.tensor([1.0, 0.0, 1.0, 1.0])
    moved = {k: v.clone() for k, v in batch.items()}
    for k in ("local", "contacts", "vel"):  # in-between frames only: keyframes 0 and N stay
        moved[k][1, 1:N] += 50.0
    a = compute_losses(pred, dict(batch, gt_weight=w), net, cfg, batch["bones"])
    b = compute_losses(pred, dict(moved, gt_weight=w), net, cfg, batch["bones"])
    assert all(float(a[k]) == pytest.approx(float(b[k]), rel=1e-6) for k in a)
    c = compute_losses(pred, moved, net, cfg, batch["bones"])
    assert float(c["rec"]) > float(plain["rec"]) * 1.05
    # An arrival weight keeps the augmented window's keyframe k2 (frame N): the in-between frames
    # still do not count, its last pose does, as that many recorded frames.
    arrive = dict(gt_weight=w, arrival_weight=torch.tensor([0.0, 5.0, 0.0, 0.0]))
    d = compute_losses(pred, dict(batch, **arrive), net, cfg, batch["bones"])
    e = compute_losses(pred, dict(moved, **arrive), net, cfg, batch["bones"])
    assert float(d["rec"]) == pytest.approx(float(e["rec"]), rel=1e-6)
    assert float(d["rec"]) > float(a["rec"])
    far = {k: v.clone() for k, v in batch.items()}
    far["local"][1, N] += 50.0
    f = compute_losses(pred, dict(far, **arrive), net, cfg, batch["bones"])
    f0 = compute_losses(pred, dict(far, gt_weight=w), net, cfg, batch["bones"])
    assert float(f["rec"]) > float(d["rec"]) * 1.05
    assert float(f0["rec"]) == pytest.approx(float(a["rec"]), rel=1e-6)


def trained_and_resumed_exactly(config, data, tmp_path) -> dict:
    """Train ``config`` 4 steps in one run (tmp_path/a) and 2 + 2 with --resume (tmp_path/b);
    assert both end on the same weights; return the first run's last checkpoint."""
    base = ("train", "--preset", "cpu", "--config", config, "--quiet", "--threads", "1", "--data", data)
    assert run_cli(*base, "--out", tmp_path / "a", "--max-steps", "4").returncode == 0
    assert run_cli(*base, "--out", tmp_path / "b", "--max-steps", "2").returncode == 0
    r = run_cli(*base, "--out", tmp_path / "b", "--max-steps", "4", "--resume")
    assert r.returncode == 0, r.stderr
    a, b = (load_checkpoint(tmp_path / x / "checkpoint-last.pt") for x in "ab")
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    return a


@pytest.mark.slow
@needs_data
def test_control_augmented_training_runs_and_resumes_exactly(cache5, tmp_path, tiny_config_path):
    cfg = dict(TINY, train=dict(TINY["train"], vfac_aug=0.5, vfac_aug_scale=[1.1, 1.5]))
    p = tmp_path / "aug.json"
    p.write_text(json.dumps(cfg))
    a = trained_and_resumed_exactly(p, cache5, tmp_path)
    assert a["config"]["train"]["vfac_aug"] == 0.5
    plain = tmp_path / "plain"
    assert run_cli("train", "--preset", "cpu", "--config", tiny_config_path, "--quiet", "--threads", "1",
                   "--data", cache5, "--out", plain, "--max-steps", "4").returncode == 0
    c = load_checkpoint(plain / "checkpoint-last.pt")
    assert any(not torch.equal(a["model"][k], c["model"][k]) for k in a["model"])  # the augmentation did something


@needs_data
@pytest.mark.parametrize("parts", ["limbs", "trunk"])
def test_fast_windows_are_the_recordings_whose_parts_outrun_their_path(cache5, parts):
    """sample_fast draws real windows, all at or above the top share's cut of part_ratios (read
    again here from the windows themselves), well above what the uniform draw gives."""
    from keydance.data.cache import load_clips
    from keydance.data.windows import STANDING_SPEED, WindowSampler, part_ratios

    sampler = WindowSampler(load_clips(cache5, read_index(cache5), split="train"), get_skeleton("melody"),
                            mirror=True)
    rng = np.random.default_rng(0)
    cols = {"limbs": slice(1, 5), "trunk": slice(0, 1)}[parts]  # skeleton.PART_NAMES order, written out

    def ratio(w):  # the same reading, from canonical windows (the rotation keeps speeds)
        part = w["vfac"][:, 1:, cols].mean((1, 2))
        root = np.linalg.norm(np.diff(w["root"], axis=1), axis=-1).mean(1)
        return part / np.maximum(root, STANDING_SPEED)

    cut = np.quantile(np.concatenate([part_ratios(f, 60, parts) for f in sampler.features]), 0.75)
    fast, uniform = sampler.sample_fast(rng, 64, 60, 0.25, parts), sampler.sample(rng, 64, 60)
    assert ratio(fast).min() >= cut * (1 - 1e-4)
    assert np.median(ratio(fast)) > (1.2 if parts == "limbs" else 1.05) * np.median(ratio(uniform))
    assert fast["local"].shape == uniform["local"].shape and np.isfinite(fast["local"]).all()
    other = sampler.sample_fast(np.random.default_rng(0), 64, 60, 0.25, "trunk" if parts == "limbs" else "limbs")
    assert not np.array_equal(other["local"], fast["local"])  # the two pools are told apart


@pytest.mark.slow
@needs_data
def test_fast_limb_training_runs_resumes_exactly_and_differs(cache5, tmp_path, tiny_config_path):
    p = tmp_path / "fast.json"
    p.write_text(json.dumps(dict(TINY, train=dict(TINY["train"], fast_share=0.5, fast_top=0.25))))
    a = trained_and_resumed_exactly(p, cache5, tmp_path)
    plain = tmp_path / "plain"
    assert run_cli("train", "--preset", "cpu", "--config", tiny_config_path, "--quiet", "--threads", "1",
                   "--data", cache5, "--out", plain, "--max-steps", "4").returncode == 0
    c = load_checkpoint(plain / "checkpoint-last.pt")
    assert any(not torch.equal(a["model"][k], c["model"][k]) for k in a["model"])


@pytest.mark.parametrize("train", [dict(fast_share=1.5), dict(fast_share=0.5, fast_top=0.0)])
def test_bad_fast_limb_settings_are_refused_naming_the_file(tmp_path, train):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"train": train}))
    with pytest.raises(KeydanceError, match="fast_share|fast_parts|fast_top") as err:
        build_config("cpu", str(p))
    assert str(p) in str(err.value)


@needs_data
def test_the_shipped_recipes_switches_train_a_step(cache5, tmp_path):
    """The quick smoke test of the shipped melody recipe's settings (its stage 4: control
    augmentation with the keyframe k2 kept, fast-limb windows, no key loss, the interpolation
    prior, a cosine schedule) for one step; the slow tests check that such runs resume exactly."""
    cfg = build_config("cpu", ablation="no_key_loss")
    apply_overrides(cfg, TINY)
    apply_overrides(cfg, {"train": {"vfac_aug": 0.5, "vfac_aug_scale": [1.2, 1.8], "vfac_aug_arrival": 25.0,
                                    "fast_share": 0.5, "fast_top": 0.25, "steps": 2, "lr_schedule": "cosine",
                                    "warmup_steps": 1}, "model": {"interp_prior": True}, "loss": {"vfac_unit": 1.0}})
    summary = training_loop.train(cfg, [str(cache5)], str(tmp_path / "run"), progress=False)
    ck = load_checkpoint(tmp_path / "run" / "checkpoint-last.pt")
    assert summary["step"] == ck["step"] == 2 and ck["config"]["train"]["vfac_aug"] == 0.5
    assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())


def test_a_saved_config_with_retired_settings_loads_but_does_not_resume(tmp_path):
    """Checkpoints saved before a setting was retired (``config.RETIRED``) still load; a run that
    had one on is not resumed (it would not continue exactly)."""
    from keydance.checkpoint import save_checkpoint
    from keydance.features import FEATURE_VERSION
    from keydance.model.config import RunConfig, retired_settings
    from keydance.training.distributed import Distributed
    from keydance.training.runs import open_run

    d = build_config("cpu").to_dict()
    d["train"].update(tempo=[], trainable=[], vfac_aug_limbs=False, vfac_aug_weight=1.0, fast_parts="limbs")
    assert RunConfig.from_dict(d) == build_config("cpu") and retired_settings(d) == []
    d["train"]["tempo"] = [1.25]
    assert retired_settings(d) == ["train.tempo"] and RunConfig.from_dict(d) == build_config("cpu")
    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint({"model": {}, "config": d, "skeleton": {}, "feature_version": FEATURE_VERSION},
                    run / "checkpoint-last.pt")
    with pytest.raises(KeydanceError, match="trained with train.tempo"):
        open_run(str(run), True, Distributed(1, 0, torch.device("cpu")))
