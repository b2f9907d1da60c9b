"""One-line errors for bad physical and task parameters, raised by the config dataclasses' ``validate()`` before
anything is built or compiled. Every check is NaN-safe (a NaN fails it)."""

from __future__ import annotations

import math
from collections.abc import Iterable


def _values(value) -> Iterable[float]:
    return value if isinstance(value, (tuple, list)) else (value,)


def require(field: str, value, ok: bool, allowed: str) -> None:
    """ValueError naming the field, its value and the allowed range unless ``ok``."""
    if not ok:
        raise ValueError(f"{field} = {value!r} is not allowed: must be {allowed}")


def positive(obj, *names: str, prefix: str = "") -> None:
    """Every listed field (a number or a tuple of numbers) > 0 and finite."""
    for name in names:
        v = getattr(obj, name)
        require(prefix + name, v, all(math.isfinite(x) and x > 0 for x in _values(v)), "> 0")


def non_negative(obj, *names: str, prefix: str = "") -> None:
    """Every listed field >= 0 and finite."""
    for name in names:
        v = getattr(obj, name)
        require(prefix + name, v, all(math.isfinite(x) and x >= 0 for x in _values(v)), ">= 0")


def finite(obj, *names: str, prefix: str = "") -> None:
    """Every listed field finite (a ValueError naming the first that is not)."""
    for name in names:
        v = getattr(obj, name)
        require(prefix + name, v, all(math.isfinite(x) for x in _values(v)), "finite")


def integers(obj, *names: str, minimum: int = 1, prefix: str = "") -> None:
    """Every listed field an int >= ``minimum``."""
    for name in names:
        v = getattr(obj, name)
        require(prefix + name, v, isinstance(v, int) and v >= minimum, f"an integer >= {minimum}")


def ordered_range(obj, name: str, prefix: str = "", low: float = -math.inf) -> None:
    """A (low, high) field with low <= high, both finite and >= ``low``."""
    v = getattr(obj, name)
    ok = len(v) == 2 and all(math.isfinite(x) and x >= low for x in v) and v[0] <= v[1]
    bound = f"{low} <= low <= high" if low > -math.inf else "low <= high"
    require(prefix + name, tuple(v), ok, f"(low, high) with {bound}")
