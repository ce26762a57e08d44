"""Registration of the synthesis commands (synthesize, demo); filled in with keydance.synthesize."""

from __future__ import annotations

from keydance import cli


def register(sub) -> None:
    pass


cli._EXTRA.append(register)
