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
