"""Checks of configuration fields shared by every config dataclass and estimator constructor.

One wording for one rule, so that a misconfigured value reads the same wherever it is caught:
``Owner.field: expected a finite number > 0, got X``. A bool is not a number here (``True`` would
otherwise pass as 1).
"""

from __future__ import annotations

import math

__all__ = ["require_positive", "require_non_negative"]


def _number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def require_positive(owner: str, **values) -> None:
    """Raise ``ValueError`` naming ``owner.name`` for the first value that is not a finite number > 0."""
    for name, v in values.items():
        if not (_number(v) and v > 0):
            raise ValueError(f"{owner}.{name}: expected a finite number > 0, got {v!r}")


def require_non_negative(owner: str, **values) -> None:
    """Raise ``ValueError`` naming ``owner.name`` for the first value that is not a finite number >= 0."""
    for name, v in values.items():
        if not (_number(v) and v >= 0):
            raise ValueError(f"{owner}.{name}: expected a finite number >= 0, got {v!r}")
