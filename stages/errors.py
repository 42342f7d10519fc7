"""Errors a stage raises for one item; the stage turns them into a record status."""

from __future__ import annotations

from schemas.status import Status


class ItemError(Exception):
    """A per-item failure with the status its records get."""

    status: Status = Status.ERROR

    def __init__(self, message: str, status: Status | None = None):
        super().__init__(message)
        if status is not None:
            self.status = status


class InputError(ItemError):
    """An input file is missing, corrupt or inconsistent; the message names the file."""

    status = Status.BAD_INPUT


class SpecError(ValueError):
    """A backend spec string or a backend option is wrong (a usage error: exit code 2)."""
