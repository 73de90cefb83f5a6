"""User errors of the command line's own options (kept free of heavy imports: the command line catches
them and prints one line)."""

from __future__ import annotations


class UsageError(ValueError):
    """An option that cannot be used as given; the message names the option and what was expected."""


__all__ = ["UsageError"]
