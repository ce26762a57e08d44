"""Every output of one command, checked before the first is written.

``check_outputs`` takes all the files a command will write (main output, variants, previews,
plots) and refuses, in one line naming the file, any that

- is one of the inputs, or a folder, or named twice;
- lies in a folder that does not exist or cannot be written (tried with a temporary file);
- already exists and is not a file keydance wrote of that kind (``written_by_keydance``),
  unless ``force`` (the commands' ``--force``).

A file keydance wrote earlier (the last run's dance, GIF, plots) is replaced without asking:
running a command again is the usual case. Anything else (a mocap file, a trained checkpoint,
a picture) is the user's, and stays. The writes themselves then go through
``keydance.errors.staged_writes``, so a failure halfway leaves every file as it was.
"""

from __future__ import annotations

import os
import re
import zipfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from keydance.errors import KeydanceError, check_output_path, temporary_beside

#: the members of keydance's .npz motion layout (``keydance.io.npz``)
_NPZ_MEMBERS = {"positions.npy", "joints.npy", "parents.npy", "fps.npy"}
#: keydance's own JSON of positions starts with its fps (``keydance.io.save_motion``, synthesize)
KEYDANCE_JSON = re.compile(rb'\A\s*\{\s*"fps"\s*:')
#: keydance's BVH writer (``keydance.io.bvh.save``): two-space indents, 6 decimals, LF line ends
_BVH_HEAD = re.compile(rb"\AHIERARCHY\nROOT [^\n]+\n\{\n  OFFSET -?\d+\.\d{6} -?\d+\.\d{6} -?\d+\.\d{6}\n")
#: the mark keydance leaves in its GIF comment, MP4 metadata, HTML head and PNG text
MARK = b"keydance"


def _head(path: Path, n: int = 4096) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(n)
    except OSError:
        return b""


def written_by_keydance(path: str | os.PathLike) -> bool:
    """Whether the existing file at ``path`` is one keydance writes for its suffix: its .npz
    motion layout, its JSON of positions, a BVH in its writer's layout, a GIF / MP4 / HTML / PNG
    carrying its mark, or a PyTorch file (.pt; ``check_outputs`` callers narrow that down)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".npz", ".pt"):
        try:
            with zipfile.ZipFile(path) as z:
                names = set(z.namelist())
        except (OSError, zipfile.BadZipFile, ValueError):
            return False
        if suffix == ".npz":
            return _NPZ_MEMBERS <= names
        return any(n.endswith("/data.pkl") for n in names)
    if suffix == ".json":
        return bool(KEYDANCE_JSON.match(_head(path, 64)))
    if suffix == ".bvh":
        return bool(_BVH_HEAD.match(_head(path, 1024)))
    if suffix == ".gif":
        head = _head(path, 4096)
        return head.startswith(b"GIF8") and MARK in head
    if suffix == ".png":
        head = _head(path, 4096)
        return head.startswith(b"\x89PNG") and MARK in head
    if suffix == ".html":
        return MARK in _head(path, 1024) and b"<html" in _head(path, 1024).lower()
    if suffix == ".mp4":
        try:
            return MARK in path.read_bytes()
        except OSError:
            return False
    return False


def check_folder(folder: str | os.PathLike) -> Path:
    """An existing folder that a file can be made in (tried: a temporary file, removed again)."""
    folder = Path(folder) if str(folder) else Path(".")
    fd, tmp = temporary_beside(folder / "probe", suffix=".probe")
    os.close(fd)
    os.unlink(tmp)
    return folder


def check_new_folder(folder: str | os.PathLike) -> Path:
    """A folder that is there, or can be made: its nearest existing ancestor must be a folder
    that can be written. Makes nothing."""
    folder = Path(folder)
    if folder.exists():
        if not folder.is_dir():
            raise KeydanceError("exists and is not a folder", folder)
        return check_folder(folder)
    up = folder.parent
    while not up.exists() and up != up.parent:
        up = up.parent
    if not up.is_dir():
        raise KeydanceError("cannot make this folder: a file is in the way", up)
    check_folder(up)
    return folder


def check_outputs(paths: Iterable[str | os.PathLike], inputs: Sequence = (), force: bool = False,
                  recognise: Callable[[Path], bool] | None = None, flag: str = "--force",
                  kind: str = "a file keydance wrote (of this output's kind)") -> list[Path]:
    """The output files of one command, every one checked (see the module) before any is
    written. ``recognise(path)`` tells an existing file that may be replaced (default:
    ``written_by_keydance``), ``kind`` says what that is; ``flag`` is the option the message names."""
    recognise = recognise or written_by_keydance
    seen: dict[str, Path] = {}
    out = []
    for p in paths:
        p = check_output_path(p, list(inputs))
        key = os.path.normcase(os.path.abspath(p))
        if key in seen:
            raise KeydanceError("named twice as an output of this command", p)
        seen[key] = p
        check_folder(p.parent)
        if (p.exists() or p.is_symlink()) and not force and not (p.is_file() and recognise(p)):
            raise KeydanceError(f"exists and is not {kind}; pass {flag} to replace it, or choose another name", p)
        out.append(p)
    return out
