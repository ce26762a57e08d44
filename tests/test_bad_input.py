"""Malformed input through the command line: exit code 2 and one stderr line naming the file
(and the line, for text formats) and the problem; never a traceback.

Every bad file is made in a temporary folder from a good one: the first 30 frames of a real
23-joint Cyprus BVH, and 8 frames of a melody ``skeletons.json``. Each goes through
``keydance convert``, ``keydance features`` and ``keydance info``: all three in-process through
``keydance.cli.main`` (warnings count as failures), and one of the three, in turn, as a real
``keydance`` subprocess.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import CYPRUS_23, MELODY, needs_data, run_cli

pytestmark = needs_data

GOOD_FRAMES = 30


def good_bvh_text() -> str:
    lines = (CYPRUS_23 / "Sophie_Sad.bvh").read_text().splitlines()
    m = lines.index("MOTION")
    rows = lines[m + 3:m + 3 + GOOD_FRAMES]
    return "\n".join(lines[:m + 1] + [f"Frames: {GOOD_FRAMES}", lines[m + 2]] + rows) + "\n"


def good_melody_doc() -> dict:
    doc = json.loads((MELODY / "DANCE_C_2" / "skeletons.json").read_text())
    return dict(length=8, center=doc["center"][:8], skeletons=doc["skeletons"][:8])


class Bvh:
    """Line-level edits of the good BVH; every line number below is 1-based, as in messages."""

    def __init__(self, text: str):
        self.lines = text.splitlines()
        m = self.lines.index("MOTION")
        self.frames_line, self.time_line, self.first_row = m + 2, m + 3, m + 4
        self.channels = 1 + next(i for i, s in enumerate(self.lines) if "CHANNELS 3" in s)
        self.joint = 1 + next(i for i, s in enumerate(self.lines) if s.strip().startswith("JOINT"))
        self.offset = 1 + next(i for i, s in enumerate(self.lines) if "OFFSET" in s and i + 1 > self.channels)
        self.last_close = 1 + max(i for i in range(m) if self.lines[i].strip() == "}")

    def text(self, lines=None) -> bytes:
        return ("\n".join(self.lines if lines is None else lines) + "\n").encode()

    def set(self, lineno: int, new: str) -> bytes:
        lines = list(self.lines)
        lines[lineno - 1] = new
        return self.text(lines)

    def drop(self, lineno: int) -> bytes:
        return self.text(self.lines[:lineno - 1] + self.lines[lineno:])

    def row_token(self, frame: int, col: int, new: str) -> tuple[bytes, int]:
        """Replace value ``col`` of frame ``frame`` (0-based); returns the file and its line."""
        lineno = self.first_row + frame
        toks = self.lines[lineno - 1].split()
        toks[col] = new
        return self.set(lineno, " ".join(toks)), lineno

    def row_edit(self, frame: int, edit) -> tuple[bytes, int]:
        lineno = self.first_row + frame
        return self.set(lineno, " ".join(edit(self.lines[lineno - 1].split()))), lineno


def bvh_cases(b: Bvh) -> dict:
    """name -> (file bytes, words the message must hold, line the message must name or None)."""
    L = b.lines
    c = {}
    c["empty"] = (b"", "empty", None)
    c["binary_junk"] = (bytes(range(256)) * 8, "binary", None)
    latin1 = b.set(b.joint, L[b.joint - 1] + "\xe9").replace("\xe9".encode(), b"\xe9")  # a Latin-1 byte
    c["not_utf8"] = (latin1, "UTF-8", b.joint)
    c["truncated_header"] = ("\n".join(L[:b.channels + 2]).encode(), "truncated", None)
    cut = b.first_row + 10  # 10 whole rows, then half of one
    c["truncated_motion"] = (("\n".join(L[:cut - 1]) + "\n" + " ".join(L[cut - 1].split()[:7])).encode(),
                             f"says {GOOD_FRAMES} frames", None)
    c["frame_count_too_big"] = (b.set(b.frames_line, "Frames: 40"), "says 40 frames", None)
    c["frame_count_too_small"] = (b.set(b.frames_line, "Frames: 20"), "says 20 frames", None)
    data, line = b.row_edit(5, lambda t: t[:-1])
    c["short_row"] = (data, "values per frame, found 74", line)
    data, line = b.row_edit(7, lambda t: t + ["1.0"])
    c["long_row"] = (data, "values per frame, found 76", line)
    data, line = b.row_token(3, 4, "nan")
    c["nan_value"] = (data, "NaN", line)
    data, line = b.row_token(9, 10, "-inf")
    c["inf_value"] = (data, "infinite", line)
    data, line = b.row_token(4, 2, "hello")
    c["word_among_numbers"] = (data, "'hello'", line)
    c["unknown_channel"] = (b.set(b.channels, L[b.channels - 1].replace("Xrotation", "Wrotation")),
                            "unknown channel 'Wrotation'", b.channels)
    c["channel_count_mismatch"] = (b.set(b.channels, L[b.channels - 1].replace("CHANNELS 3", "CHANNELS 4")),
                                   "CHANNELS says 4 but lists 3", b.channels)
    c["channel_count_missing"] = (b.set(b.channels, L[b.channels - 1].replace("CHANNELS 3", "CHANNELS")),
                                  "needs a count", b.channels)
    # found by fuzzing: str.isdigit() accepts a superscript two, which int() refuses
    sup = b.set(b.channels, L[b.channels - 1].replace("CHANNELS 3", "CHANNELS \u00b2"))
    c["channel_count_superscript"] = (sup, "needs a count", b.channels)
    c["extra_closing_brace"] = (b.set(b.last_close, "}\n}"), "unbalanced '}'", b.last_close + 1)
    c["missing_closing_brace"] = (b.drop(b.last_close), "unbalanced braces", None)
    c["no_root"] = (b"HIERARCHY\nMOTION\nFrames: 1\nFrame Time: 0.0333\n0\n", "no ROOT", None)
    c["no_hierarchy_keyword"] = (b.text(L[1:]), "HIERARCHY", 1)
    c["zero_frame_time"] = (b.set(b.time_line, "Frame Time: 0"), "frame time must be positive", b.time_line)
    c["negative_frame_time"] = (b.set(b.time_line, "Frame Time: -0.0333333"), "frame time must be positive",
                                b.time_line)
    c["tiny_frame_time"] = (b.set(b.time_line, "Frame Time: 1e-320"), "too small", b.time_line)  # fps = inf
    c["missing_frame_time"] = (b.drop(b.time_line), "expected 'Frame Time:'", b.time_line)
    c["negative_frame_count"] = (b.set(b.frames_line, "Frames: -30"), "frame count must be positive",
                                 b.frames_line)
    c["word_frame_count"] = (b.set(b.frames_line, "Frames: thirty"), "not a whole number", b.frames_line)
    c["offset_two_numbers"] = (b.set(b.offset, "    OFFSET 1 2"), "OFFSET needs three numbers", b.offset)
    c["offset_word"] = (b.set(b.offset, "    OFFSET 1 x 2"), "number for OFFSET, found 'x'", b.offset)
    # found by fuzzing: finite values whose sum along the chain overflows to inf
    # (frame 0 unrotated, so the root's x and the offset's x add up exactly)
    big = Bvh(b.set(b.offset, "    OFFSET 1.7e308 0 0").decode())
    data, line = big.row_edit(0, lambda t: ["1.7e308", "90", "0"] + ["0"] * (len(t) - 3))
    c["overflowing_positions"] = (data, "overflow", line)
    c["duplicate_joint_name"] = (b.set(b.joint, L[b.joint - 1].replace(L[b.joint - 1].split()[1], "Hips")),
                                 "'Hips' appears twice", b.joint)
    return c


def melody_cases(doc: dict) -> dict:
    import copy

    def edit(fn) -> bytes:
        d = copy.deepcopy(doc)
        fn(d)
        return json.dumps(d).encode()

    def set_item(container: str, *index_value):
        def fn(d):
            *index, value = index_value
            node = d[container]
            for k in index[:-1]:
                node = node[k]
            node[index[-1]] = value
        return fn

    c = {}
    c["missing_key_skeletons"] = (edit(lambda d: d.pop("skeletons")), "missing key 'skeletons'", None)
    c["missing_key_center"] = (edit(lambda d: d.pop("center")), "missing key 'center'", None)
    c["ragged_skeletons"] = (edit(lambda d: d["skeletons"].__setitem__(3, d["skeletons"][3][:10])), "ragged",
                             None)
    c["ragged_center"] = (edit(set_item("center", 2, [1.0, 2.0])), "ragged", None)
    c["length_disagrees"] = (edit(lambda d: d.__setitem__("length", 99)), "'length' says 99", None)
    c["nan_point"] = (edit(set_item("skeletons", 1, 4, 0, float("nan"))), "NaN", None)
    c["string_value"] = (edit(set_item("center", 1, 0, "x")), "non-numeric", None)
    c["too_few_points"] = (edit(lambda d: d.__setitem__("skeletons", [f[:5] for f in d["skeletons"]])),
                           "points per frame", None)
    c["not_an_object"] = (b"[1, 2, 3]", "JSON object", None)
    raw = json.dumps(doc, indent=1).encode()
    c["truncated_json"] = (raw[: len(raw) // 2], "not valid JSON", raw[: len(raw) // 2].count(b"\n") + 1)
    c["empty_json"] = (b"", "empty", None)
    c["not_utf8_json"] = (b'{"length": 1, "\xff": 2}', "UTF-8", None)
    # found by fuzzing: an integer literal beyond float range, sums that overflow, deep nesting
    c["huge_integer"] = (edit(set_item("center", 0, 0, 10**400)), "too large", None)
    c["overflowing_sum"] = (edit(lambda d: (set_item("center", 0, 0, 1.7e308)(d),
                                            set_item("skeletons", 0, 0, 0, 1.7e308)(d))), "overflow", None)
    deep = b'{"center": ' + b"[" * 100000 + b"]" * 100000 + b"}"
    c["nested_too_deeply"] = (deep, "nested too deeply", None)
    return c


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> dict[str, tuple[Path, str, int | None]]:
    """name -> (path to give the CLI, message words, line number or None), all written here."""
    folder = tmp_path_factory.mktemp("bad")
    out = {}
    for name, (data, words, line) in bvh_cases(Bvh(good_bvh_text())).items():
        path = folder / f"{name}.bvh"
        path.write_bytes(data)
        out[name] = (path, words, line)
    for k, (name, (data, words, line)) in enumerate(melody_cases(good_melody_doc()).items()):
        path = folder / name / "skeletons.json"
        path.parent.mkdir()
        path.write_bytes(data)
        # half are given as the skeletons.json, half as its folder; both must name the file
        out["melody_" + name] = (path if k % 2 else path.parent, words, line)
    out["missing_file"] = (folder / "no-such-clip.bvh", "not found", None)
    out["missing_melody_folder"] = (folder / "no-such-dance", "not found", None)
    (folder / "a-folder.bvh").mkdir()
    out["folder_given_as_file"] = (folder / "a-folder.bvh", "folder", None)
    (folder / "empty-dance").mkdir()
    out["folder_without_skeletons_json"] = (folder / "empty-dance", "no skeletons.json", None)
    (folder / "clip.txt").write_text("HIERARCHY\n")
    out["unknown_extension"] = (folder / "clip.txt", "unknown motion format", None)
    (folder / "junk.npz").write_bytes(os.urandom(256))
    out["npz_junk"] = (folder / "junk.npz", "not a readable .npz", None)
    (folder / "empty.npz").write_bytes(b"")
    out["npz_empty"] = (folder / "empty.npz", "not a readable .npz", None)
    return out


CASE_NAMES = [
    "empty", "binary_junk", "not_utf8", "truncated_header", "truncated_motion", "frame_count_too_big",
    "frame_count_too_small", "short_row", "long_row", "nan_value", "inf_value", "word_among_numbers",
    "unknown_channel", "channel_count_mismatch", "channel_count_missing", "channel_count_superscript",
    "extra_closing_brace", "missing_closing_brace", "no_root", "no_hierarchy_keyword", "zero_frame_time",
    "negative_frame_time", "tiny_frame_time", "missing_frame_time", "negative_frame_count",
    "word_frame_count",
    "offset_two_numbers", "offset_word", "overflowing_positions", "duplicate_joint_name",
    "melody_missing_key_skeletons", "melody_missing_key_center", "melody_ragged_skeletons",
    "melody_ragged_center",
    "melody_length_disagrees", "melody_nan_point", "melody_string_value", "melody_too_few_points",
    "melody_not_an_object", "melody_truncated_json", "melody_empty_json", "melody_not_utf8_json",
    "melody_huge_integer", "melody_overflowing_sum", "melody_nested_too_deeply",
    "missing_file", "missing_melody_folder", "folder_given_as_file", "folder_without_skeletons_json",
    "unknown_extension", "npz_junk", "npz_empty",
]


def test_case_list_is_the_corpus(corpus):
    assert sorted(corpus) == sorted(CASE_NAMES)
    assert len(corpus) >= 20


def _commands(path: Path, out_dir: Path) -> dict[str, list[str]]:
    return {"convert": ["convert", str(path), "-o", str(out_dir / "out.npz")],
            "features": ["features", str(path), "-o", str(out_dir / "features.npz")],
            "info": ["info", str(path)]}


def run_in_process(argv: list[str]) -> tuple[int, str]:
    """``keydance.cli.main(argv)`` here: (exit code, stderr). Any warning is an error, so a stray
    RuntimeWarning line (which a subprocess would print once) fails the test too."""
    import contextlib
    import io
    import warnings

    from keydance.cli.app import main

    err = io.StringIO()
    with (warnings.catch_warnings(), contextlib.redirect_stderr(err),
          contextlib.redirect_stdout(io.StringIO())):
        warnings.simplefilter("error")
        code = main(argv)
    return code, err.getvalue()


def _named_file(path: Path) -> str:
    """The file a message must name: a melody folder's skeletons.json when the folder has one."""
    return str(path / "skeletons.json") if (path / "skeletons.json").exists() else str(path)


def _check_one_error_line(command: str, code: int, err: str, path: Path, words: str,
                          line: int | None) -> None:
    assert "Traceback" not in err, f"{command}: {err}"
    assert code == 2, f"{command} exit {code}: {err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"{command} printed {len(lines)} stderr lines: {err}"
    msg = lines[0]
    assert msg.startswith("keydance: error: "), msg
    where = _named_file(path) + (f":{line}:" if line is not None else ":")
    assert where in msg, f"{command}: {msg!r} should name {where!r}"
    assert words.lower() in msg.lower(), f"{command}: {msg!r} should say {words!r}"


@pytest.mark.parametrize("name", CASE_NAMES)
def test_bad_file_is_one_clear_error(corpus, tmp_path, name):
    """All three commands in-process (keydance.cli.main), and one of them, in turn, as a real
    ``keydance`` subprocess (a subprocess costs ~0.3 s of CPU; 3 per case would be ~50 s)."""
    path, words, line = corpus[name]
    before = path.read_bytes() if path.is_file() else None
    commands = _commands(path, tmp_path)
    for command, argv in commands.items():
        code, err = run_in_process(argv)
        _check_one_error_line(command, code, err, path, words, line)
    command = list(commands)[CASE_NAMES.index(name) % len(commands)]
    proc = run_cli(*commands[command])
    _check_one_error_line(command + " (subprocess)", proc.returncode, proc.stderr, path, words, line)
    assert list(tmp_path.iterdir()) == []  # no output, and no temporary file left behind
    if before is not None:
        assert path.read_bytes() == before


def test_good_files_pass_the_same_commands(tmp_path):
    """The corpus' sources are themselves good, so each failure above is the edit's doing."""
    (tmp_path / "good.bvh").write_text(good_bvh_text())
    (tmp_path / "dance").mkdir()
    (tmp_path / "dance" / "skeletons.json").write_text(json.dumps(good_melody_doc()))
    for src in (tmp_path / "good.bvh", tmp_path / "dance"):
        for argv in _commands(src, tmp_path).values():
            proc = run_cli(*argv)
            assert proc.returncode == 0, proc.stderr
            assert proc.stderr.strip() == "", proc.stderr
        assert (tmp_path / "out.npz").is_file() and (tmp_path / "features.npz").is_file()
        (tmp_path / "out.npz").unlink()
        (tmp_path / "features.npz").unlink()


@pytest.mark.parametrize("command", ["convert", "features"])
@pytest.mark.parametrize("spelling", ["same", "dotdot", "symlink", "hardlink"])
def test_output_equal_to_input_is_refused(tmp_path, command, spelling):
    """``convert X -o X`` (and features) under any spelling of X: exit 2, X unchanged."""
    src = tmp_path / ("clip.npz" if command == "features" else "clip.bvh")
    if command == "features":
        from keydance.io import load_motion, save_motion

        (tmp_path / "seed.bvh").write_text(good_bvh_text())
        save_motion(load_motion(tmp_path / "seed.bvh"), src)
    else:
        src.write_text(good_bvh_text())
    (tmp_path / "sub").mkdir()
    out = {"same": src, "dotdot": tmp_path / "sub" / ".." / src.name}.get(spelling)
    if spelling == "symlink":
        out = tmp_path / "sub" / ("link" + src.suffix)
        out.symlink_to(src)
    elif spelling == "hardlink":
        out = tmp_path / "sub" / ("hard" + src.suffix)
        os.link(src, out)
    before, mtime = src.read_bytes(), src.stat().st_mtime_ns
    if spelling == "same":
        proc = run_cli(command, src, "-o", out)
        code, err = proc.returncode, proc.stderr
    else:  # in-process, to keep the test short
        code, err = run_in_process([command, str(src), "-o", str(out)])
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "refusing to overwrite" in lines[0] and "Traceback" not in err, err
    assert src.read_bytes() == before and src.stat().st_mtime_ns == mtime
    leftovers = [p.name for p in tmp_path.rglob("*.tmp")]
    assert leftovers == []


def test_missing_output_folder_is_one_clear_error(tmp_path):
    (tmp_path / "good.bvh").write_text(good_bvh_text())
    proc = run_cli("convert", tmp_path / "good.bvh", "-o", tmp_path / "no-such-folder" / "out.npz")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "output folder does not exist" in lines[0] and "no-such-folder" in lines[0]
