"""tests/blender run in a Python that has Blender as a module (`make test-blender`: bpy==5.0.1).
Without bpy every test here is marked skipped, so the main suite, which collects tests/ with the
project venv, reports skips and nothing else."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    if importlib.util.find_spec("bpy") is not None:
        return
    skip = pytest.mark.skip(reason="needs Blender as a Python module (bpy; make test-blender)")
    for item in items:
        if HERE in Path(item.fspath).resolve().parents:
            item.add_marker(skip)


REPO = HERE.parents[1]
PLAIN = REPO / "checkpoints" / "melody-per-frame-controls.pt"
# The plain melody Transformer widened to take every control optionally (as tests/test_controls.py's
# controls_ck), so that it serves keydance's `keys` level: it predicts the root's path. Its new
# weights are small seeded values (quality is not what the tests measure). Run by the project's
# Python, which has torch; Blender's has not.
WIDEN = """
import sys, torch
from keydance.checkpoint import load_checkpoint, save_checkpoint
from keydance.model.transformer import build_transformer_config, widen_plain_weights
ck = load_checkpoint(sys.argv[1])
cfg = build_transformer_config("cpu", sys.argv[2])
state = widen_plain_weights(ck, cfg)
g = torch.Generator().manual_seed(0)
w = state["frame_in.weight"]
w[:, -6:] = torch.randn(w.shape[0], 6, generator=g) * 0.05
state["head.weight"][-3:] = torch.randn(3, state["head.weight"].shape[1], generator=g) * 0.05
save_checkpoint({**ck, "model": state, "config": cfg.to_dict()}, sys.argv[3])
"""


@pytest.fixture(scope="session")
def controls_ck(tmp_path_factory) -> Path:
    """A melody checkpoint that predicts the root's path (serves the `keys` level)."""
    import subprocess

    python = REPO / ".venv" / "bin" / "python"
    if not (python.is_file() and PLAIN.is_file()):
        pytest.skip("needs the project venv (make install) and checkpoints/melody-per-frame-controls.pt")
    out = tmp_path_factory.mktemp("controls") / "controls.pt"
    done = subprocess.run([str(python), "-c", WIDEN, str(PLAIN), str(REPO / "configs" / "controls" / "c1.json"),
                           str(out)], check=False, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return out
