"""Registration of the heavier commands; their modules (and torch) load only when run."""

from __future__ import annotations

from keydance import cli
