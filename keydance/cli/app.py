"""The ``keydance`` command: parse arguments, call the library, print. Nothing here is
needed to use keydance from Python, and nothing in the library imports this package.

Each command group lives in a module of its own with a ``register(subparsers)``; they are
listed here, and their heavy imports (torch) happen only when a command runs.
"""

from __future__ import annotations

import argparse
import logging
import sys

from keydance.cli import data, evaluate, models, studio, synth, train
from keydance.cli.errors import guarded

GROUPS = (data, train, synth, evaluate, models, studio)


class Parser(argparse.ArgumentParser):
    """argparse with the CLI's error contract: a bad argument is one stderr line and exit status
    2, without the usage text (which ``--help`` shows). Subcommands' parsers are of this class too."""

    def error(self, message: str):
        where = self.prog.removeprefix("keydance").strip()
        hint = f"keydance {where} --help" if where else "keydance --help"
        self.exit(2, f"keydance: error: {where + ': ' if where else ''}{message} (see {hint})\n")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="keydance", description="Dance in-betweening from keyframes "
                                "(Pan et al., Pacific Graphics 2021).")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        group.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as done:  # --help (0) or a bad argument (2, its line printed): a code, not an exception
        return done.code if isinstance(done.code, int) else 2
    logging.basicConfig(level=logging.INFO if not args.debug else logging.DEBUG,
                        format="%(levelname)s %(message)s")
    code, result = guarded(lambda: args.func(args), args.debug)
    return code or int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
