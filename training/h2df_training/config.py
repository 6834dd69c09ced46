"""Run configurations: a dataclass of defaults, overridden by a YAML or JSON file or the command line."""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re
from collections.abc import Callable

import yaml


class ConfigLoader(yaml.SafeLoader):
    """PyYAML's safe loader that also reads ``1e-4`` and ``3E5`` as floats (YAML 1.2 and JSON do; YAML 1.1 wants a
    dot, ``1.0e-4``, and would leave a learning rate written ``1e-4`` a string)."""


ConfigLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*\.[0-9_]*|\.[0-9_]+|[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)?$|^[-+]?\.(?:inf|Inf|INF)$"
               r"|^\.(?:nan|NaN|NAN)$"),
    list("-+0123456789."))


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


def overridden(config, overrides: dict, where: str):
    """``config`` (a dataclass) with the keys of ``overrides`` replaced; nested dataclasses take nested mappings.

    Raises ``ValueError`` naming ``where`` and the key for an unknown key or a
    bad value, a value other than true or false for a ``bool`` field included.
    """
    if not isinstance(overrides, dict):
        raise ValueError(f"{where}: expected a mapping of setting: value, found {type(overrides).__name__}")
    types = {f.name: f.type for f in dataclasses.fields(config)}
    unknown = sorted(set(overrides) - set(types))
    if unknown:
        raise ValueError(f"{where}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(types)}")
    changes = {}
    for key, value in overrides.items():
        current = getattr(config, key)
        if types[key] in (bool, "bool") and not isinstance(value, bool):
            raise ValueError(f"{where}: {key} must be true or false, got {value!r}")
        changes[key] = (overridden(current, value, f"{where}: {key}") if dataclasses.is_dataclass(current)
                        else value)
    try:
        return dataclasses.replace(config, **changes)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{where}: {error}") from None


def load_config(default, path: str | pathlib.Path | None):
    """``default`` overridden by the YAML or JSON file ``path`` (if given).

    ``FileNotFoundError`` for a missing file, ``ValueError`` naming the file
    and the key for anything wrong in it.
    """
    if path is None:
        return default
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        overrides = yaml.load(path.read_text(), Loader=ConfigLoader) or {}   # JSON is YAML too
    except yaml.YAMLError as error:
        raise ValueError(f"{path}: not valid YAML or JSON ({error})") from None
    return overridden(default, overrides, str(path))
