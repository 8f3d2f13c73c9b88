"""The one exception family of mjbalance.

Every error a user can cause (bad model name, malformed push text, a table for another body...) is an
``MjBalanceError``; the command line prints its message as one line and exits with code 2.
"""

from __future__ import annotations


class MjBalanceError(ValueError):
    """Base class of every mjbalance error caused by its input."""


class TableError(MjBalanceError):
    """A push table that is missing, corrupted, or made for another model, foot or MuJoCo version."""
