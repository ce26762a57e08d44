"""Numeric settings and their documented ranges: one check for the command line, the config
files and the library.

A ``Range`` says what a setting may hold (finite always; whole numbers where ``integer``;
closed or open bounds). ``Range.check(name, value)`` returns the value or raises a
``KeydanceError`` in one line that names the setting and its range::

    --velocity-scale must be a number in [0, 100], got 1e+30

``Range.arg`` is the same check as an argparse ``type=``, so a bad flag is refused while the
arguments are read, before anything runs (``keydance.cli.app`` prints it in one line).
``check_device`` and ``check_threads`` are the two machine settings.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass

from keydance.errors import KeydanceError


def _num(v: float) -> str:
    """A bound as people write it: 100, 0.5, 1e+06, 4294967295."""
    if isinstance(v, int) or float(v).is_integer() and abs(v) < 1e15:
        return str(int(v))
    return f"{v:g}"


@dataclass(frozen=True)
class Range:
    """lo..hi (None: unbounded on that side), each bound closed unless ``lo_open``/``hi_open``;
    ``integer``: whole numbers only."""

    lo: float | None = None
    hi: float | None = None
    integer: bool = False
    lo_open: bool = False
    hi_open: bool = False

    @property
    def text(self) -> str:
        """The range in words, for messages and --help: "in [0, 100]", "at least 1", "above 0"."""
        if self.lo is not None and self.hi is not None:
            return (f"in {'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}"
                    f"{')' if self.hi_open else ']'}")
        if self.lo is not None:
            return f"{'above' if self.lo_open else 'at least'} {_num(self.lo)}"
        if self.hi is not None:
            return f"{'below' if self.hi_open else 'at most'} {_num(self.hi)}"
        return "finite"

    @property
    def kind(self) -> str:
        return "a whole number" if self.integer else "a number"

    def contains(self, value) -> bool:
        if isinstance(value, bool):
            return False
        try:
            v = float(value)
        except (TypeError, ValueError, OverflowError):
            return False
        if not math.isfinite(v):
            return False
        if self.integer and not (isinstance(value, int) or v.is_integer()):
            return False
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return False
        return True

    def message(self, name: str, value) -> str:
        return f"{name} must be {self.kind} {self.text}, got {_shown(value)}"

    def check(self, name: str, value, path: str | os.PathLike | None = None, line: int | None = None):
        """``value`` (an int for an integer range) or KeydanceError naming ``name`` and the range."""
        if not self.contains(value):
            raise KeydanceError(self.message(name, value), path, line)
        return int(value) if self.integer else value

    def arg(self, text: str):
        """argparse ``type=``: the flag's text as an int or float in this range."""
        try:
            value = int(text) if self.integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {self.kind} {self.text}, got {text!r}") from None
        if not self.contains(value):
            raise argparse.ArgumentTypeError(f"must be {self.kind} {self.text}, got {_shown(value)}")
        return value

    def help(self, text: str = "") -> str:
        """--help text with the range after it."""
        return f"{text} ({self.text})" if text else self.text


def _shown(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return repr(value) if isinstance(value, str) else str(value)


def check_range(name: str, value, lo: float | None = None, hi: float | None = None, *, integer: bool = False,
                lo_open: bool = False, hi_open: bool = False, path: str | os.PathLike | None = None,
                line: int | None = None):
    """``value`` if finite (a whole number with ``integer``) and within lo..hi, else
    KeydanceError "NAME must be a number in [lo, hi], got X" (naming ``path``/``line`` if given)."""
    return Range(lo, hi, integer, lo_open, hi_open).check(name, value, path, line)


def check_finite(name: str, value, path: str | os.PathLike | None = None) -> float:
    return Range().check(name, value, path)


# ----------------------------------------------------------------------------- the shared ranges

#: torch CPU threads (0 = torch's default)
THREADS = Range(0, 512, integer=True)
#: a random seed (numpy's and torch's generators both take it)
SEED = Range(0, 2**32 - 1, integer=True)
#: a positive whole count of steps, epochs, ...
COUNT = Range(1, 10**9, integer=True)
#: a fraction or a share
FRACTION = Range(0, 1)

DEVICES = ("cpu", "cuda")


def check_threads(n, name: str = "--threads") -> int:
    """Set torch's CPU threads (0 = leave torch's default); ``n`` is checked against THREADS."""
    n = THREADS.check(name, n)
    if n:
        import torch

        torch.set_num_threads(n)
    return n


def check_device(device: str, name: str = "--device") -> str:
    """'cpu', or 'cuda' where this machine has a CUDA device torch can use."""
    if device not in DEVICES:
        raise KeydanceError(f"{name} must be one of {', '.join(DEVICES)}, got {device!r}")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise KeydanceError(f"{name} cuda: this machine has no CUDA device that torch can use; "
                                f"use {name} cpu")
    return device
