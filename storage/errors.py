"""Errors shared by every floor. A usage error exits 2; an item error becomes a record's status."""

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


class RunError(ValueError):
    """A run folder is missing, unusable or holds an unreadable file; the message names it (exit code 2)."""


class ConfigError(ValueError):
    """A config key or value is wrong; the message names `[section] key` (exit code 2)."""
