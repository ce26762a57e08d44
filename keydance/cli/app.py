"""The ``keydance`` command: parse arguments, call the library, print. Nothing here is
needed to use keydance from Python, and nothing in the library imports this package.

Each command group lives in a module of its own with a ``register(subparsers)``; they are
listed here, and their heavy imports (torch) happen only when a command runs.
"""

from __future__ import annotations

import argparse
import logging
import sys

from keydance.cli import data, evaluate, synth, train
from keydance.cli.errors import guarded

GROUPS = (data, train, synth, evaluate)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="keydance", description="Dance in-betweening from keyframes "
                                "(Pan et al., Pacific Graphics 2021).")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        group.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if not args.debug else logging.DEBUG,
                        format="%(levelname)s %(message)s")
    code, result = guarded(lambda: args.func(args), args.debug)
    return code or int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
