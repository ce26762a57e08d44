"""The command line (``keydance ...``); see ``keydance.cli.app``."""

from keydance.cli.app import main

__all__ = ["main"]
