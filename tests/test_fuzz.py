"""Fuzzing the readers: mutated real files either load as finite motion or raise KeydanceError.

Real files are mutated (byte flips, deletions, insertions, truncations and token replacements
in a BVH; value replacements, key deletions and byte edits in a melody skeletons.json; byte
edits of a keydance .npz) and read in-process with ``keydance.io.load_motion``. Nothing but
``KeydanceError`` may escape, and whatever loads has finite positions and a positive, finite
frame rate.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import CYPRUS_23, MELODY, needs_data
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from keydance.errors import KeydanceError
from keydance.io import load_motion

pytestmark = needs_data

# 150 fixed (derandomised) examples per test; KD_FUZZ=5000 hunts longer with fresh random ones.
MAX_EXAMPLES = int(os.environ.get("KD_FUZZ", 150))
FUZZ = settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=not os.environ.get("KD_FUZZ"),
                database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def small_bvh_text(frames: int = 12) -> str:
    """The header and first ``frames`` rows of a real 23-joint Cyprus BVH."""
    lines = (CYPRUS_23 / "Sophie_Sad.bvh").read_text().splitlines()
    m = lines.index("MOTION")
    return "\n".join(lines[:m + 1] + [f"Frames: {frames}", lines[m + 2]] + lines[m + 3:m + 3 + frames]) + "\n"


def small_melody_doc(frames: int = 4) -> dict:
    doc = json.loads((MELODY / "DANCE_C_2" / "skeletons.json").read_text())
    return dict(length=frames, center=doc["center"][:frames], skeletons=doc["skeletons"][:frames])


def _check(path: Path) -> None:
    """The property: a KeydanceError, or a motion with finite positions."""
    try:
        motion = load_motion(path)
    except KeydanceError as err:
        assert str(err).strip() and "\n" not in str(err)
        return
    pos = motion.positions
    assert pos.ndim == 3 and pos.shape[0] >= 1 and pos.shape[2] == 3
    assert np.isfinite(pos).all()
    assert math.isfinite(motion.fps) and motion.fps > 0


# ----- BVH: byte-level and token-level mutations -----

_byte_op = st.one_of(
    st.tuples(st.just("flip"), st.floats(0, 1, exclude_max=True), st.integers(0, 7)),
    st.tuples(st.just("delete"), st.floats(0, 1, exclude_max=True), st.integers(1, 64)),
    st.tuples(st.just("insert"), st.floats(0, 1), st.binary(min_size=1, max_size=16)),
    st.tuples(st.just("truncate"), st.floats(0, 1)),
)


def _apply_byte_ops(data: bytes, ops) -> bytes:
    buf = bytearray(data)
    for op in ops:
        pos = int(op[1] * len(buf)) if buf else 0
        if op[0] == "flip" and buf:
            buf[pos] ^= 1 << op[2]
        elif op[0] == "delete":
            del buf[pos:pos + op[2]]
        elif op[0] == "insert":
            buf[pos:pos] = op[2]
        elif op[0] == "truncate":
            del buf[pos:]
    return bytes(buf)


# Replacement tokens: numbers at and past the float edge, keywords out of place, channel names
# real and not, odd Unicode digits, and structure characters.
_TOKENS = ["nan", "inf", "-inf", "1e309", "1e308", "-1e308", "1e-320", "0", "-0", "-1", "-30", "2", "3", "6",
           "99999999999", "1" * 5000, "x", "", "{", "}", "{ }", "ROOT", "JOINT", "End", "Site", "End Site",
           "OFFSET", "CHANNELS", "MOTION", "HIERARCHY", "Frames:", "Frame Time:", "Xrotation", "Yposition",
           "Wrotation", "Xposition Xposition", "\u0661", "\u00b2", "1_0", "0x10", "\n", "\n}\n", "\t"]
_token = st.one_of(st.sampled_from(_TOKENS), st.text(max_size=8))
_TOKEN_RE = re.compile(r"\S+")


def _replace_tokens(text: str, picks) -> str:
    spans = [m.span() for m in _TOKEN_RE.finditer(text)]
    for where, new in picks:
        a, b = spans[int(where * len(spans))]
        text = text[:a] + new + text[b:]
        spans = [m.span() for m in _TOKEN_RE.finditer(text)] or [(0, 0)]
    return text


@pytest.fixture(scope="module")
def bvh_text() -> str:
    return small_bvh_text()


@FUZZ
@given(ops=st.lists(_byte_op, min_size=1, max_size=4))
def test_bvh_byte_mutations(tmp_path, bvh_text, ops):
    path = tmp_path / "fuzz.bvh"
    path.write_bytes(_apply_byte_ops(bvh_text.encode(), ops))
    _check(path)


@FUZZ
@given(picks=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), _token), min_size=1, max_size=4))
def test_bvh_token_replacements(tmp_path, bvh_text, picks):
    path = tmp_path / "fuzz.bvh"
    path.write_text(_replace_tokens(bvh_text, picks), encoding="utf-8", errors="surrogatepass")
    _check(path)


# ----- melody skeletons.json: value replacements and key deletions -----

def _paths(node, prefix=()):
    """Every (path) to a value in a JSON document, containers included."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


_json_value = st.one_of(
    st.sampled_from([None, True, False, 0, -1, 1, 2, 8, 23, "x", "", [], {}, [1.0, 2.0], [[1.0, 2.0, 3.0]],
                     1e308, -1e308, 1.7e308, 5e-324, 10**400, -(10**30), float("nan"), float("inf"),
                     {"length": 1}]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
    st.text(max_size=4),
    st.recursive(st.floats(-1e3, 1e3), lambda kids: st.lists(kids, max_size=4), max_leaves=12),
)


def _mutate_json(doc, picks):
    import copy

    doc = copy.deepcopy(doc)
    for where, action, value in picks:
        paths = list(_paths(doc))
        path = paths[int(where * len(paths))]
        value = copy.deepcopy(value)  # a shared list set twice would nest inside itself
        if not path:
            doc = value
            continue
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        if action == "delete":
            del parent[path[-1]]
        else:
            parent[path[-1]] = value
    return doc


@pytest.fixture(scope="module")
def melody_doc() -> dict:
    return small_melody_doc()


@FUZZ
@given(picks=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.sampled_from(["set", "set", "delete"]),
                                _json_value), min_size=1, max_size=3))
def test_melody_value_replacements(tmp_path, melody_doc, picks):
    path = tmp_path / "fuzz" / "skeletons.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(_mutate_json(melody_doc, picks)))  # NaN/Infinity written as JSON extensions
    _check(path.parent)


@FUZZ
@given(ops=st.lists(_byte_op, min_size=1, max_size=3))
def test_melody_byte_mutations(tmp_path, melody_doc, ops):
    path = tmp_path / "fuzz" / "skeletons.json"
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(_apply_byte_ops(json.dumps(melody_doc).encode(), ops))
    _check(path)


# ----- keydance .npz (what convert writes): byte mutations of the zip -----

@functools.lru_cache(maxsize=1)
def _npz_bytes() -> bytes:
    """A small keydance .npz written by save_motion (a function, not a fixture, so that a failing
    example does not print these bytes)."""
    import tempfile

    from keydance.io import save_motion

    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        (folder / "small.bvh").write_text(small_bvh_text(4))
        save_motion(load_motion(folder / "small.bvh"), folder / "small.npz")
        return (folder / "small.npz").read_bytes()


@FUZZ
@given(ops=st.lists(_byte_op, min_size=1, max_size=3))
def test_npz_byte_mutations(tmp_path, ops):
    path = tmp_path / "fuzz.npz"
    path.write_bytes(_apply_byte_ops(_npz_bytes(), ops))
    _check(path)
