"""The one validation helper of every config: ``(field, ok, allowed)`` checks, and the type tests they use.

    def validate(self):
        return checks.check(self, [
            ("horizon", checks.is_int(self.horizon) and self.horizon >= 1, "an integer >= 1"),
            ("gamma", lambda: 0 < self.gamma < 1, "a number in (0, 1)"),   # a callable: tested only when reached
        ])

The first failing check raises ``error`` (a :class:`~ddpg_jax.core.utils.FieldError`, a ``ValueError``,
carrying ``field``, ``value`` and ``allowed``) with ``message`` filled in; the messages keep each
config's wording: its flag (:data:`FLAG`) or its attribute (:data:`ATTRIBUTE`).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Iterable, NoReturn

import numpy as np

from ddpg_jax.core.utils import FieldError

FLAG = "--{flag}={value!r} is not allowed: {allowed}"
"""A command-line config's wording: the field as its flag (``--num-envs=0 is not allowed: ...``)."""
ATTRIBUTE = "{owner}.{field}={value!r} is not allowed: {allowed}"
"""A library config's wording: the field as an attribute of its class (``RealtimeConfig.spin_s=...``)."""

Check = tuple[str, "bool | Callable[[], bool]", str]
"""(field name, whether its value is allowed, what is allowed); a callable ``ok`` is called in order."""


def is_int(x: Any) -> bool:
    """An integer, not a bool (``True`` is an ``int`` to Python, never a count here)."""
    return isinstance(x, int) and not isinstance(x, bool)


def is_number(x: Any) -> bool:
    """A finite real number (int or float), not a bool."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def is_vector(v: Any, n: int) -> bool:
    """``n`` finite numbers."""
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return arr.shape == (n,) and bool(np.all(np.isfinite(arr)))


def fail(
    config: Any, field: str, allowed: str, message: str = FLAG, error: type[FieldError] = FieldError, owner: str | None = None
) -> NoReturn:
    """Raise ``error`` for ``config.<field>``: ``message`` filled with ``flag``, ``field``, ``owner``
    (default: the config's class name), ``value`` and ``allowed``."""
    value = getattr(config, field)
    text = message.format(flag=field.replace("_", "-"), field=field, owner=owner or type(config).__name__, value=value, allowed=allowed)
    raise error(text, field, value, allowed)


def check(config: Any, checks: Iterable[Check], message: str = FLAG, error: type[FieldError] = FieldError, owner: str | None = None):
    """:func:`fail` on the first of ``checks`` whose ``ok`` is false (a callable one is called when
    reached, so it may rely on the checks before it); returns ``config``."""
    for field, ok, allowed in checks:
        if not (ok() if callable(ok) else ok):
            fail(config, field, allowed, message, error, owner)
    return config


__all__ = ["ATTRIBUTE", "FLAG", "check", "fail", "is_int", "is_number", "is_vector"]
