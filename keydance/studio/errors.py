"""The studio's errors: a KeydanceError with the HTTP status it is answered with, and a job
replaced by a newer edit."""

from __future__ import annotations

from keydance.errors import KeydanceError


class StudioError(KeydanceError):
    """A KeydanceError with the HTTP status it is answered with."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


class Cancelled(Exception):
    """A newer edit of the same page replaced the job."""
