"""Run configurations: a dataclass of defaults, overridden by a YAML 1.2 or JSON file or the command line
(:mod:`h2df_common.config`, which the nodes use too), and the tests of its values."""

from __future__ import annotations

import math
from collections.abc import Callable

from h2df_common.config import load_config, overridden  # noqa: F401  (the training commands' entry points)


def whole_number(low: int) -> Callable[[object], bool]:
    """A test for :func:`require`: an integer (not a bool) of at least ``low``."""
    return lambda value: isinstance(value, int) and not isinstance(value, bool) and value >= low


def finite_number(value: object) -> bool:
    """A test for :func:`require`: a finite int or float (not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def positive_number(value: object) -> bool:
    """A test for :func:`require`: a finite number above 0."""
    return finite_number(value) and value > 0


def require(config, names: tuple[str, ...], rule: str, test: Callable[[object], bool]) -> None:
    """``ValueError`` "NAME must be RULE, got VALUE" for the first field of ``config`` in ``names`` failing ``test``."""
    for name in names:
        value = getattr(config, name)
        if not test(value):
            raise ValueError(f"{name} must be {rule}, got {value!r}")
