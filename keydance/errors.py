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


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator:
    """Open a temporary file beside ``path`` and rename it over ``path`` only on success."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise KeydanceError("output folder does not exist", parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give outputs the usual permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
