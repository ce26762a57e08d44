"""The CLI's error contract: a problem with an input is one stderr line and exit status 2."""

from __future__ import annotations

import os
import sys

from keydance.errors import KeydanceError


def guarded(fn, debug: bool = False):
    """Run ``fn()``; a KeydanceError becomes one stderr line and exit code 2 (unless ``debug``).
    A closed output pipe (``keydance info CK | head -1``) ends the command quietly with 141, the
    shell's code for SIGPIPE. Returns (exit code, fn's result)."""
    try:
        result = fn()
        sys.stdout.flush()  # here, so a closed pipe shows up inside the try and not at exit
        return 0, result
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the exit's own flush must not fail again
        return 141, None
    except KeydanceError as err:
        if debug:
            raise
        print(f"keydance: error: {err}", file=sys.stderr)
        return 2, None
    except KeyboardInterrupt:
        print("keydance: interrupted", file=sys.stderr)
        return 130, None
