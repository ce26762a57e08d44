"""Interrupted training: a run killed with SIGKILL at random moments (once while a checkpoint
is being written) resumes with ``--resume`` from an intact checkpoint and ends where an
uninterrupted run of the same seed ends, with the same weights. Also: data with no usable clip
and a non-finite loss are one-line errors, not an empty epoch or a crash.

The runs are tiny (3 melody clips of 120 frames, a narrow network, 3 batches of 4 per epoch, a
checkpoint after every step) and use one torch thread: the machine's cores are shared.
"""

from __future__ import annotations

import contextlib
import io
import json
import multiprocessing
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import MELODY, needs_data

pytestmark = needs_data

CLIP_FRAMES = 120
DANCES = ("DANCE_W_24", "DANCE_W_22", "DANCE_C_2")
TINY = {
    "train": {"batches_per_epoch": 3, "batch_size": 4, "checkpoint_every": 1, "val_max_windows": 8,
              "val_lengths": [10], "log_every": 1},
    "model": {"enc_hidden": [32, 16], "dec_hidden": [32, 16], "lstm_hidden": 16, "tf_heads": 2,
              "tf_head_dim": 8, "tf_ff": 16, "ctrl_out": 16},
}
STEPS = 15  # 5 epochs


def make_tiny_cache(folder: Path) -> tuple[Path, Path]:
    """A prepared cache of the first 120 frames of three melody dances, and the config file."""
    from keydance.data.cache import prepare

    for name in DANCES:
        doc = json.loads((MELODY / name / "skeletons.json").read_text())
        clip = folder / "clips" / name
        clip.mkdir(parents=True)
        n = CLIP_FRAMES
        (clip / "skeletons.json").write_text(json.dumps(dict(
            length=n, center=doc["center"][:n], skeletons=doc["skeletons"][:n])))
    prepare([folder / "clips"], folder / "cache", progress=False)
    (folder / "cfg.json").write_text(json.dumps(TINY))
    return folder / "cache", folder / "cfg.json"


def train_in_process(cache: Path, run: Path, cfg_file: Path, steps: int, seed: int | None = None,
                     resume: bool = False) -> dict:
    """The library's train() here, on one thread (as the subprocesses below)."""
    from keydance.model import build_config
    from keydance.training.loop import train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = build_config("cpu", str(cfg_file), None, seed)
        return train(cfg, [str(cache)], str(run), max_steps=steps, resume=resume, progress=False)
    finally:
        torch.set_num_threads(threads)


def cli_in_process(argv: list[str]) -> tuple[int, str]:
    """keydance.cli.main(argv): (exit code, stderr)."""
    from keydance.cli.app import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return code, err.getvalue()


def _keydance() -> list[str]:
    script = Path(sys.executable).parent / "keydance"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "keydance"]


class Trainer:
    """A training process to kill: either the real ``keydance train`` command, or a fork of this
    process running the same ``train()`` (torch is already imported here, so a fork starts in
    milliseconds where the command needs ~6 s of CPU to import torch)."""

    def __init__(self, cache: Path, run: Path, cfg_file: Path, resume: bool, command: bool):
        self.command = command
        if command:
            cmd = _keydance() + ["train", "--preset", "cpu", "--data", str(cache), "--out", str(run),
                                 "--max-steps", str(STEPS), "--config", str(cfg_file), "--threads", "1",
                                 "--quiet"]
            self.proc = subprocess.Popen(cmd + (["--resume"] if resume else []), stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, text=True)
        else:
            ctx = multiprocessing.get_context("fork")
            self.proc = ctx.Process(target=train_in_process, args=(cache, run, cfg_file, STEPS),
                                    kwargs=dict(resume=resume), daemon=True)
            self.proc.start()
        self.pid = self.proc.pid

    def running(self) -> bool:
        return (self.proc.poll() is None) if self.command else self.proc.is_alive()

    def signal(self, sig) -> None:
        os.kill(self.pid, sig)

    def kill(self) -> None:
        self.signal(signal.SIGKILL)
        if self.command:
            self.proc.communicate(timeout=30)
            assert self.proc.returncode == -signal.SIGKILL
        else:
            self.proc.join(timeout=30)
            assert self.proc.exitcode == -signal.SIGKILL

    def finish(self, timeout: float = 300) -> tuple[int, str, str]:
        if self.command:
            out, err = self.proc.communicate(timeout=timeout)
            return self.proc.returncode, out, err
        self.proc.join(timeout=timeout)
        return self.proc.exitcode, "", ""

    def report(self) -> str:
        if self.command and not self.running():
            return "".join(self.proc.communicate())
        return f"exit {self.proc.poll() if self.command else self.proc.exitcode}"


def logged_steps(run: Path) -> int:
    """Step records in RUN/metrics.jsonl (one per step with log_every 1; replays count again)."""
    try:
        lines = (run / "metrics.jsonl").read_text().splitlines()
    except FileNotFoundError:
        return 0
    return sum(1 for line in lines if line.strip() and '"validation"' not in line)


def temp_files(run: Path) -> list[Path]:
    return sorted(run.glob(".checkpoint-*.tmp"))


def wait(predicate, trainer: Trainer, timeout: float = 120.0, poll: float = 0.005) -> bool:
    """Poll until predicate() holds (True) or the trainer ends (False)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        if not trainer.running():
            return False
        time.sleep(poll)
    raise AssertionError("training made no progress in time")


def kill_during_checkpoint_write(trainer: Trainer, run: Path, timeout: float = 120.0) -> bool:
    """SIGSTOP the moment a checkpoint's temporary file appears; if it is still there once the
    process is stopped, the write is under way: SIGKILL. False if the run ended first."""
    end = time.monotonic() + timeout
    before = set(temp_files(run))
    while time.monotonic() < end:
        if not trainer.running():
            return False
        if set(temp_files(run)) - before:
            trainer.signal(signal.SIGSTOP)
            if set(temp_files(run)) - before:
                trainer.kill()
                return True
            trainer.signal(signal.SIGCONT)
        time.sleep(0.0005)
    raise AssertionError("no checkpoint write seen in time")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny")
    cache, cfg = make_tiny_cache(folder)
    return folder, cache, cfg


@pytest.fixture(scope="module")
def reference(tiny):
    """The uninterrupted run (same seed, same steps): its final checkpoint."""
    from keydance.checkpoint import load_checkpoint

    folder, cache, cfg = tiny
    summary = train_in_process(cache, folder / "reference", cfg, STEPS)
    assert summary["step"] == STEPS
    return load_checkpoint(folder / "reference" / "checkpoint-last.pt")


@pytest.mark.slow
def test_killed_runs_resume_to_the_uninterrupted_result(tiny, reference):
    """Killed four times (a random step in; during a checkpoint write, twice; at a random moment),
    resumed each time; the first start and the last resume are the real command."""
    from keydance.checkpoint import load_checkpoint

    folder, cache, cfg = tiny
    run = folder / "killed"
    rng = random.Random(int(os.environ.get("KD_KILL_SEED", "6")))  # where the kills fall; any seed must pass
    last = run / "checkpoint-last.pt"
    history = []  # (how it was killed, step of the checkpoint it left)

    # 1. `keydance train`, killed a random number of steps in
    t = Trainer(cache, run, cfg, resume=False, command=True)
    k = rng.randint(2, 4)
    assert wait(lambda: logged_steps(run) >= k, t), t.report()
    t.kill()
    history.append(("a random step in", load_checkpoint(last)["step"]))

    # 2, 3. resumed, killed while checkpoint-last.pt is being written (the second time after a
    #    random number of steps)
    for skip in (0, rng.randint(2, 3)):
        t = Trainer(cache, run, cfg, resume=True, command=False)
        done = logged_steps(run)
        assert wait(lambda: logged_steps(run) >= done + skip, t), t.report()
        assert kill_during_checkpoint_write(t, run), t.report()
        assert temp_files(run), "the kill should have left a half-written temporary file"
        history.append(("during a checkpoint write", load_checkpoint(last)["step"]))

    # 4. resumed, killed at a random moment up to 0.6 s after its first step (mid-step,
    #    mid-validation or mid-write, whichever it is)
    t = Trainer(cache, run, cfg, resume=True, command=False)
    done = logged_steps(run)
    assert wait(lambda: logged_steps(run) > done, t), t.report()
    time.sleep(rng.uniform(0.0, 0.6))
    if t.running():
        t.kill()
        history.append(("at a random moment", load_checkpoint(last)["step"]))

    # 5. `keydance train --resume` to the end
    code, out, err = Trainer(cache, run, cfg, resume=True, command=True).finish()
    assert code == 0, err
    assert out.strip().startswith(f"step {STEPS}, epoch {STEPS // 3},"), out

    steps = [s for _, s in history]
    # every resume found an intact checkpoint, never an earlier one than the last resume had
    assert steps == sorted(steps) and 0 < steps[0] < STEPS and len(history) >= 3, history
    final = load_checkpoint(last)
    assert final["step"] == STEPS and final["epoch"] == reference["epoch"]
    assert final["curriculum"] == reference["curriculum"]
    assert final["model"].keys() == reference["model"].keys()
    worst = max(float((final["model"][k].double() - reference["model"][k].double()).abs().max())
                for k in reference["model"])
    assert worst <= 1e-6, f"resumed weights differ from the uninterrupted run's by {worst} ({history})"
    # (they are in fact bit-identical: every draw of step s is a function of (seed, s))
    assert all(torch.equal(final["model"][k], reference["model"][k]) for k in reference["model"])
    for key, state in reference["optimizer"]["state"].items():
        for name, value in state.items():
            assert torch.equal(final["optimizer"]["state"][key][name], value), (key, name)


STALE = ".checkpoint-last.pt.abc123.tmp"  # the name atomic_write gives (mkstemp beside the target)


def test_resume_ignores_a_half_written_temporary_file(tiny, tmp_path):
    """A half-written .tmp beside checkpoint-last.pt (what a kill mid-write leaves) neither
    stops a resume nor is mistaken for the checkpoint."""
    from keydance.checkpoint import load_checkpoint

    folder, cache, cfg = tiny
    run = tmp_path / "run"
    train_in_process(cache, run, cfg, 2)
    (run / STALE).write_bytes(b"PK\x03\x04 half a checkpoint")
    code, err = cli_in_process(["train", "--data", str(cache), "--out", str(run), "--max-steps", "3",
                                "--resume", "--threads", "1", "--quiet"])
    assert code == 0, err
    assert load_checkpoint(run / "checkpoint-last.pt")["step"] == 3


def test_resume_removes_stale_temporary_files(tiny, tmp_path):
    folder, cache, cfg = tiny
    run = tmp_path / "run"
    train_in_process(cache, run, cfg, 1)
    (run / STALE).write_bytes(b"PK\x03\x04 half a checkpoint")
    train_in_process(cache, run, cfg, 2, resume=True)
    assert not (run / STALE).exists()


def _one_error_line(code: int, err: str) -> str:
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("keydance: error: "), err
    return lines[0]


def test_data_with_no_usable_clip_is_an_error(tmp_path):
    """No clip at all, only clips too short to cut a transition from, or a broken clip: exit 2
    and one line, before any training step or checkpoint."""
    nothing = tmp_path / "nothing"
    (nothing / "sub").mkdir(parents=True)
    (nothing / "sub" / "notes.txt").write_text("no motion here\n")
    doc = json.loads((MELODY / DANCES[0] / "skeletons.json").read_text())
    short = tmp_path / "short"
    for k in range(3):
        (short / f"d{k}").mkdir(parents=True)
        (short / f"d{k}" / "skeletons.json").write_text(json.dumps(dict(
            length=4, center=doc["center"][k:k + 4], skeletons=doc["skeletons"][k:k + 4])))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "clip.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    for data, words in ((nothing, "no motion clips"), (short, "shorter than the shortest transition"),
                        (broken, "clip.bvh")):
        run = tmp_path / f"run-{data.name}"
        code, err = cli_in_process(["train", "--data", str(data), "--out", str(run), "--max-steps", "3",
                                    "--threads", "1", "--quiet"])
        line = _one_error_line(code, err)
        assert words in line, line
        assert not (run / "checkpoint-last.pt").exists()


def _allow_exploding_lr(monkeypatch) -> None:
    """These tests need a run whose weights blow up: lr 1e30, which the config's range refuses."""
    from keydance.model import config

    monkeypatch.setitem(config.CONFIG_RANGES, "train.lr", config.Range(0, 1e31, lo_open=True))


def test_non_finite_loss_stops_with_the_step_and_term(tiny, tmp_path, monkeypatch):
    """lr 1e30 blows the weights up at the first update; the next loss is not finite. Training
    stops with one line naming the step and the loss term, and checkpoint-last.pt still loads."""
    from keydance.checkpoint import load_checkpoint

    _allow_exploding_lr(monkeypatch)
    folder, cache, _ = tiny
    cfg = tmp_path / "explode.json"
    cfg.write_text(json.dumps({**TINY, "train": {**TINY["train"], "lr": 1e30, "grad_clip": 0}}))
    run = tmp_path / "run"
    code, err = cli_in_process(["train", "--data", str(cache), "--out", str(run), "--max-steps", "6",
                                "--config", str(cfg), "--threads", "1", "--quiet"])
    line = _one_error_line(code, err)
    assert "is not finite at step" in line and "loss term '" in line, line
    step = int(line.split("at step ")[1].split(";")[0])
    assert 2 <= step <= 6  # step 1 starts from sane weights
    assert str(run / "checkpoint-last.pt") in line
    ck = load_checkpoint(run / "checkpoint-last.pt")
    assert ck["step"] == step - 1  # the last step whose loss was finite


def test_non_finite_loss_names_a_component_term(tiny, tmp_path, monkeypatch):
    _allow_exploding_lr(monkeypatch)
    folder, cache, _ = tiny
    cfg = tmp_path / "explode.json"
    cfg.write_text(json.dumps({**TINY, "train": {**TINY["train"], "lr": 1e30, "grad_clip": 0}}))
    code, err = cli_in_process(["train", "--data", str(cache), "--out", str(tmp_path / "run"), "--max-steps",
                                "3", "--config", str(cfg), "--threads", "1", "--quiet"])
    line = _one_error_line(code, err)
    assert "loss term 'total'" not in line, line


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_saves_every_step_done(tiny, reference, sig):
    """SIGTERM (what torchrun, a scheduler or `kill` sends) or Ctrl-C stops the real command
    after the step in flight with every step done in checkpoint-last (here no periodic
    checkpoint would have kept any), and --resume goes on to the uninterrupted run's weights."""
    from keydance.checkpoint import load_checkpoint

    folder, cache, _ = tiny
    run = folder / f"stopped-{sig.name}"
    cfg = folder / "cfg-rare-checkpoints.json"
    cfg.write_text(json.dumps({**TINY, "train": {**TINY["train"], "checkpoint_every": 1000, "val_every": 1000}}))
    t = Trainer(cache, run, cfg, resume=False, command=True)
    assert wait(lambda: logged_steps(run) >= 3, t), t.report()
    t.signal(sig)
    code, _, err = t.finish(timeout=60)
    assert code == 0, err
    done = logged_steps(run)
    step = load_checkpoint(run / "checkpoint-last.pt")["step"]
    assert 3 <= step < STEPS and step == done, (step, done)
    assert "Traceback" not in err

    code, _, err = Trainer(cache, run, cfg, resume=True, command=True).finish()
    assert code == 0, err
    final = load_checkpoint(run / "checkpoint-last.pt")
    assert final["step"] == STEPS
    assert all(torch.equal(final["model"][k], reference["model"][k]) for k in reference["model"])
