"""The one error type every part of keydance raises for bad input."""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


class KeydanceError(Exception):
    """A problem with the user's input, told in one line.

    The CLI prints ``str(error)`` on stderr and exits with code 2; ``where`` names the file
    (and line) the problem is in.
    """

    def __init__(self, message: str, path: str | os.PathLike | None = None, line: int | None = None):
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = ""
        if self.path is not None:
            where = self.path if self.line is None else f"{self.path}:{self.line}"
            where += ": "
        return where + self.message


def check_output_path(out: str | os.PathLike, inputs: list[str | os.PathLike]) -> Path:
    """Refuse an output path that is one of the inputs (nothing the user had is lost)."""
    out = Path(out)
    for src in inputs:
        src = Path(src)
        if src.exists() and out.exists() and os.path.samefile(src, out):
            raise KeydanceError("output path is an input file; refusing to overwrite it", out)
        if out.resolve() == src.resolve():
            raise KeydanceError("output path is an input file; refusing to overwrite it", out)
    if out.is_dir():
        raise KeydanceError("output path is a folder, expected a file", out)
    return out


def read_input(path: Path) -> bytes:
    """The bytes of an input file; a missing, unreadable or empty file is a KeydanceError."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise KeydanceError("file not found", path) from None
    except OSError as err:
        raise KeydanceError(f"cannot read ({err.strerror})", path) from None
    if not data.strip():
        raise KeydanceError("file is empty", path)
    return data


#: the renames that ``staged_writes`` holds back: (temporary file, its destination), in order
_staged: list[tuple[str, Path]] | None = None


@contextmanager
def staged_writes() -> Iterator[None]:
    """Hold back every ``atomic_write`` in the block until the block ends: then all the files
    appear together (renamed in the order written), or, if anything in the block fails, none of
    them and the files they would replace are as they were. One command's outputs (a dance, its
    variants, previews and plots) are written this way. Nested blocks join the outer one."""
    global _staged
    if _staged is not None:
        yield
        return
    _staged = []
    try:
        yield
        pending, _staged = _staged, None
        while pending:  # a rename that fails leaves the ones still pending to be removed below
            _replace(*pending[0])
            pending.pop(0)
    except BaseException:
        pending = _staged if _staged is not None else pending
        for tmp, _ in pending:
            _unlink(tmp)
        raise
    finally:
        _staged = None


def _unlink(tmp: str) -> None:
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass


def _replace(tmp: str, path: Path) -> None:
    try:
        os.replace(tmp, path)
    except OSError as err:
        _unlink(tmp)
        raise KeydanceError(f"cannot write ({err.strerror or err})", path) from None


def finish_write(tmp: str, path: str | os.PathLike) -> None:
    """Put a finished temporary file in place: now, or at the end of ``staged_writes``."""
    if _staged is not None:
        _staged.append((tmp, Path(path)))
    else:
        _replace(tmp, Path(path))


def temporary_beside(path: str | os.PathLike, suffix: str = ".tmp") -> tuple[int, str]:
    """``mkstemp`` in ``path``'s folder (for a rename over ``path``); a folder that is missing or
    cannot be written is a KeydanceError naming it."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise KeydanceError("output folder does not exist", parent)
    if not parent.is_dir():
        raise KeydanceError("output folder is not a folder", parent)
    try:
        return tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=parent)
    except OSError as err:
        raise KeydanceError(f"output folder cannot be written ({err.strerror or err})", parent) from None


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator:
    """Open a temporary file beside ``path`` and rename it over ``path`` only on success (at
    the end of ``staged_writes`` inside one). A folder that cannot be written, or a failing
    write, is a KeydanceError naming the path."""
    path = Path(path)
    fd, tmp = temporary_beside(path)
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give outputs the usual permissions
    except BaseException as err:
        _unlink(tmp)
        if isinstance(err, OSError) and not isinstance(err, BrokenPipeError):
            raise KeydanceError(f"cannot write ({err.strerror or err})", path) from None
        raise
    finish_write(tmp, path)


def read_json_object(path: Path, kind: str, expected: str) -> dict:
    """A JSON object from an input file, every way it can be wrong one KeydanceError: ``kind``
    names the format ("melody JSON"), ``expected`` what the object holds."""
    import json

    raw = read_input(path)
    try:
        doc = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise KeydanceError(f"not UTF-8 text, expected {kind}", path) from None
    except json.JSONDecodeError as err:
        raise KeydanceError(f"not valid JSON ({err.msg})", path, err.lineno) from None
    except RecursionError:
        raise KeydanceError("not usable JSON (nested too deeply)", path) from None
    if not isinstance(doc, dict):
        raise KeydanceError(f"expected a JSON object with {expected}", path)
    return doc
