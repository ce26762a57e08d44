"""Checkpoints are read with ``weights_only=True``: a file whose pickle carries code is refused
with one clear line and the code never runs; a damaged or foreign ``.pt`` is a clear error too.

The payloads are real: loaded with ``weights_only=False`` (as a careless loader would) they do
create their marker file, which the control test checks.
"""

from __future__ import annotations

import contextlib
import io
import os
import pathlib
import warnings

import pytest
import torch
from conftest import run_cli
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from keydance.checkpoint import load_checkpoint, load_checkpoint_and_digest, save_checkpoint
from keydance.errors import KeydanceError
from keydance.features import FEATURE_VERSION


class TouchPayload:
    """Unpickling this calls ``pathlib.Path(marker).touch()``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


class SystemPayload:
    """Unpickling this runs a shell command that creates ``marker``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def plain_state() -> dict:
    """What a keydance checkpoint looks like on the outside (enough for ``keydance info``)."""
    return dict(model={"w": torch.zeros(4)}, config={"preset": "cpu", "ablation": None},
                skeleton={"name": "melody"}, feature_version=FEATURE_VERSION, step=3, epoch=1)


def evil_checkpoint(path, payload, legacy: bool = False) -> None:
    state = plain_state()
    state["config"]["hook"] = payload  # hidden among plain data
    torch.save(state, path, _use_new_zipfile_serialization=not legacy)


def info_in_process(path) -> tuple[int, str]:
    """``keydance info PATH`` through keydance.cli.main: (exit code, stderr); warnings are errors."""
    from keydance.cli.app import main

    err = io.StringIO()
    with (warnings.catch_warnings(), contextlib.redirect_stderr(err),
          contextlib.redirect_stdout(io.StringIO())):
        warnings.simplefilter("error")
        code = main(["info", str(path)])
    return code, err.getvalue()


def _one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("keydance: error: ")
    return lines[0]


PAYLOADS = {"path_touch": TouchPayload, "os_system": SystemPayload}


def test_payloads_are_live(tmp_path):
    """Control: the same files, unpickled without weights_only, do run their code."""
    for name, payload in PAYLOADS.items():
        marker = tmp_path / f"ran-{name}"
        evil_checkpoint(tmp_path / f"{name}.pt", payload(marker))
        torch.load(tmp_path / f"{name}.pt", weights_only=False)
        assert marker.exists(), name


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
@pytest.mark.parametrize("payload", list(PAYLOADS))
def test_code_carrying_checkpoint_is_refused(tmp_path, payload, legacy):
    marker = tmp_path / "code-ran"
    ck = tmp_path / "evil.pt"
    evil_checkpoint(ck, PAYLOADS[payload](marker), legacy)
    with pytest.raises(KeydanceError) as info:
        load_checkpoint(ck)
    msg = str(info.value)
    assert msg.startswith(f"{ck}: refused") and "nothing was run" in msg and "\n" not in msg, msg
    assert "weights_only=False" not in msg  # torch's advice to load it unsafely is not passed on
    code, err = info_in_process(ck)
    line = _one_line(err)
    assert code == 2 and str(ck) in line and "refused" in line
    assert not marker.exists()


def test_code_carrying_checkpoint_through_the_command(tmp_path):
    """The real ``keydance info FILE.pt`` subprocess: exit 2, one line, the shell never runs."""
    marker = tmp_path / "code-ran"
    ck = tmp_path / "model.pt"
    evil_checkpoint(ck, SystemPayload(marker))
    proc = run_cli("info", ck)
    line = _one_line(proc.stderr)
    assert proc.returncode == 2
    assert f"{ck}: refused: the checkpoint asks to import posix.system" in line, line
    assert proc.stdout == ""
    assert not marker.exists()


def _damaged_files(folder: pathlib.Path) -> dict[str, tuple[pathlib.Path, str]]:
    good = folder / "good.pt"
    save_checkpoint(plain_state(), good)
    data = good.read_bytes()
    cases = {}

    def write(name: str, content: bytes, words: str):
        path = folder / f"{name}.pt"
        path.write_bytes(content)
        cases[name] = (path, words)

    write("empty", b"", "not a readable checkpoint")
    write("random_bytes", os.urandom(512), "not a readable checkpoint")
    write("text", b"this is not a checkpoint\n", "not a readable checkpoint")
    write("truncated", data[: len(data) // 2], "not a readable checkpoint")
    write("zeroed_tail", data[: len(data) - 200] + bytes(200), "not a readable checkpoint")
    buf = io.BytesIO()
    torch.save(torch.zeros(3), buf)
    write("plain_tensor", buf.getvalue(), "not a keydance checkpoint")
    buf = io.BytesIO()
    torch.save(dict(plain_state(), model=[1, 2]), buf)
    write("model_not_weights", buf.getvalue(), "not a keydance checkpoint")
    buf = io.BytesIO()
    torch.save(dict(plain_state(), feature_version=FEATURE_VERSION + 99), buf)
    write("other_feature_version", buf.getvalue(), "feature version")
    (folder / "folder.pt").mkdir()
    cases["folder"] = (folder / "folder.pt", "is a folder")
    cases["missing"] = (folder / "missing.pt", "not found")
    return cases


def test_damaged_or_foreign_checkpoints_are_clear_errors(tmp_path):
    cases = _damaged_files(tmp_path)
    code, err = info_in_process(tmp_path / "good.pt")  # the source of the damage is itself fine
    assert code == 0 and err == "", err
    for name, (path, words) in cases.items():
        with pytest.raises(KeydanceError) as info:
            load_checkpoint(path)
        assert words in str(info.value) and str(path) in str(info.value), (name, str(info.value))
        code, err = info_in_process(path)
        line = _one_line(err)
        assert code == 2 and f"{path}:" in line and words in line, (name, line)
    # one of them through the real command
    proc = run_cli("info", cases["truncated"][0])
    line = _one_line(proc.stderr)
    assert proc.returncode == 2 and "not a readable checkpoint" in line, line


def test_the_digest_reader_refuses_what_load_checkpoint_refuses(tmp_path):
    """``load_checkpoint_and_digest`` (the teacher's reader) loads from the bytes it hashes: the
    same refusals, each naming the file, and on a good file the same contents and its SHA-256."""
    import hashlib

    marker = tmp_path / "code-ran"
    evil = tmp_path / "evil.pt"
    evil_checkpoint(evil, PAYLOADS["path_touch"](marker))
    cases = {"evil": (evil, "refused"), **_damaged_files(tmp_path)}
    for name, (path, words) in cases.items():
        with pytest.raises(KeydanceError) as info:
            load_checkpoint_and_digest(path)
        assert words in str(info.value) and str(path) in str(info.value), (name, str(info.value))
    assert not marker.exists()
    good = tmp_path / "good.pt"
    ck, digest = load_checkpoint_and_digest(good)
    assert digest == hashlib.sha256(good.read_bytes()).hexdigest()
    assert ck.keys() == load_checkpoint(good).keys()


@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("ck") / "good.pt"
    save_checkpoint(plain_state(), path)
    return path.read_bytes()


@settings(max_examples=int(os.environ.get("KD_FUZZ", 60)), deadline=None,
          derandomize=not os.environ.get("KD_FUZZ"), database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255),
                                st.sampled_from(["set", "delete", "truncate"])), min_size=1, max_size=3))
def test_mutated_checkpoint_loads_or_is_a_keydance_error(tmp_path, checkpoint_bytes, edits):
    buf = bytearray(checkpoint_bytes)
    for where, value, action in edits:
        pos = int(where * len(buf)) if buf else 0
        if action == "set" and buf:
            buf[pos] = value
        elif action == "delete":
            del buf[pos:pos + 1 + value]
        else:
            del buf[pos:]
    path = tmp_path / "mutated.pt"
    path.write_bytes(bytes(buf))
    try:
        ck = load_checkpoint(path)
    except KeydanceError as err:
        assert "\n" not in str(err)
        return
    assert isinstance(ck, dict) and isinstance(ck["model"], dict)
