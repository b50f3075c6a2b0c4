"""The one check every layer makes of a count (episodes, steps, a horizon, a seed): an int, not a bool, in range.

Each caller words its own error (what was wrong, where, what to do); this only answers the question.
"""

from __future__ import annotations

from typing import Any


def is_int_at_least(value: Any, minimum: int = 1) -> bool:
    """Whether `value` is an int (True and False are not counts) of at least `minimum`."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum
