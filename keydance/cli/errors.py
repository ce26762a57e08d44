"""The CLI's error contract: a problem with an input is one stderr line and exit status 2."""

from __future__ import annotations

import sys

from keydance.errors import KeydanceError


def guarded(fn, debug: bool = False):
    """Run ``fn()``; a KeydanceError becomes one stderr line and exit code 2 (unless ``debug``).
    Returns (exit code, fn's result)."""
    try:
        return 0, fn()
    except KeydanceError as err:
        if debug:
            raise
        print(f"keydance: error: {err}", file=sys.stderr)
        return 2, None
    except KeyboardInterrupt:
        print("keydance: interrupted", file=sys.stderr)
        return 130, None
