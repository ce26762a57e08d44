"""Shared test helpers: where the real data lives, skip markers, and a CLI runner.

The real motion data sits read-only at ``../shared/data`` beside the checkout; it is never
copied into the repo. Tests that need it are marked ``needs_data`` and skip when it is absent.
"""

from __future__ import annotations

import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"

CYPRUS_CLIPS = ("Andria_Afraid_v1", "Sophie_Sad", "Theodora_Pleased")
CYPRUS_RAW = DATA / "cyprus" / "raw"
CYPRUS_23 = DATA / "cyprus" / "authors-23joint"
BANDAI_DANCE = DATA / "bandai1" / "dataset-1_dance-short_normal_001.bvh"
MELODY = DATA / "melody"
FINGERS = "Hand(Thumb|Index|Middle|Ring|Pinky)"

needs_data = pytest.mark.skipif(not (DATA / "README.md").is_file(), reason=f"motion data not found at {DATA}")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.skip(f"motion data not found at {DATA}")
    return DATA


@pytest.fixture(scope="session")
def tiny_cyprus(tmp_path_factory):
    """A one-step checkpoint on the three Cyprus clips (quality is irrelevant to the export and
    error tests that use it), made once per test run."""
    import json

    if not CYPRUS_23.is_dir():
        pytest.skip(f"motion data not found at {CYPRUS_23}")
    base = tmp_path_factory.getbasetemp() / "tiny-cyprus"
    ck = base / "checkpoint-last.pt"
    if not ck.is_file():
        from keydance.model import build_config
        from keydance.training.loop import train

        base.mkdir(exist_ok=True)
        cfg_file = base / "cfg.json"
        cfg_file.write_text(json.dumps({"train": {"batches_per_epoch": 1, "batch_size": 4, "val_lengths": [5],
                                                  "val_max_windows": 4}}))
        train(build_config("cpu", str(cfg_file)), [str(CYPRUS_23)], str(base), max_steps=1, progress=False)
    return ck


def prepared_cache(tmp_path_factory, clips) -> Path:
    """``keydance prepare`` of these melody clips into a fresh folder (skips without the data)."""
    if not MELODY.is_dir():
        pytest.skip("melody data not found")
    out = tmp_path_factory.mktemp("cache") / "melody"
    r = run_cli("prepare", *[MELODY / c for c in clips], "-o", out, "--quiet")
    assert r.returncode == 0, r.stderr
    return out


def _keydance_command() -> list[str]:
    script = Path(sys.executable).parent / "keydance"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "keydance"]


def run_cli(*args, env: dict | None = None, cwd: str | os.PathLike | None = None) -> subprocess.CompletedProcess:
    """Run ``keydance ARGS...`` as a subprocess; returns the completed process (text mode)."""
    full_env = dict(os.environ)
    full_env.pop("KEYDANCE_SKELETONS", None)
    if env:
        full_env.update(env)
    return subprocess.run(_keydance_command() + [str(a) for a in args], capture_output=True, text=True,
                          env=full_env, cwd=cwd, timeout=120)


def chain_bvh_text(mid_channels: str = "Yrotation Xrotation Zrotation") -> str:
    """Root (XYZ, 6 channels) -> Mid (order given) -> Tip (6 channels, ZYX) -> Tip2 (ZXY); Root -> Side."""
    lines = [
        "HIERARCHY",
        "ROOT Root",
        "{",
        "\tOFFSET 0 0 0",
        "\tCHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation",
        "\tJOINT Mid",
        "\t{",
        "\t\tOFFSET 0 10 0",
        f"\t\tCHANNELS 3 {mid_channels}",
        "\t\tJOINT Tip",
        "\t\t{",
        "\t\t\tOFFSET 0 5 0",
        "\t\t\tCHANNELS\t6 Xposition Yposition Zposition Zrotation Yrotation Xrotation",
        "\t\t\tJOINT Tip2",
        "\t\t\t{",
        "\t\t\t\tOFFSET 0 0 1",
        "\t\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation",
        "\t\t\t\tEnd Site",
        "\t\t\t\t{",
        "\t\t\t\t\tOFFSET 0 0 2",
        "\t\t\t\t}",
        "\t\t\t}",
        "\t\t}",
        "\t}",
        "\tJOINT Side",
        "\t{",
        "\t\tOFFSET 3 0 0",
        "\t\tCHANNELS 3 Zrotation Xrotation Yrotation",
        "\t\tEnd Site",
        "\t\t{",
        "\t\t\tOFFSET 1 0 0",
        "\t\t}",
        "\t}",
        "}",
        "MOTION",
        "Frames: 2",
        "Frame Time: 0.04",
        # Root pos, Root X Y Z rot | Mid (90, 90, 0) | Tip pos, Tip Z Y X rot | Tip2 | Side
        "0 0 0 0 0 0\t0 0 0\t0 5 0 0 0 0\t0 0 0\t0 0 0",
        "1 2 3 0 0 90\t90 90 0\t0 0 4 0 0 90\t0 0 0\t0 0 0",
    ]
    return "\r\n".join(lines) + "\r\n"


@contextmanager
def torch_threads(n: int):
    """torch on ``n`` CPU threads inside the block (small recurrent batches run fastest on one
    thread, and the test machine is shared)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def world_positions_bvhio(path, names):
    """(T, J, 3) world positions of a BVH file read by bvhio (a reader independent of keydance's),
    in ``names`` order."""
    import bvhio
    import numpy as np

    root = bvhio.readAsHierarchy(str(path))
    layout = root.layout()
    index = {j.Name: k for k, (j, _, _) in enumerate(layout)}
    frames = len(root.Keyframes)
    out = np.empty((frames, len(layout), 3))
    for f in range(frames):
        root.loadPose(f)
        out[f] = [list(j.PositionWorld) for j, _, _ in layout]
    return out[:, [index[n] for n in names]]
