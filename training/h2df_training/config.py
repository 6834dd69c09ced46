"""Run configurations: a dataclass of defaults, overridden by a YAML or JSON file or the command line."""

from __future__ import annotations

import dataclasses
import pathlib

import yaml


def overridden(config, overrides: dict, where: str):
    """``config`` (a dataclass) with the keys of ``overrides`` replaced; nested dataclasses take nested mappings.

    Raises ``ValueError`` naming ``where`` and the key for an unknown key or a bad value.
    """
    if not isinstance(overrides, dict):
        raise ValueError(f"{where}: expected a mapping of setting: value, found {type(overrides).__name__}")
    known = [f.name for f in dataclasses.fields(config)]
    unknown = sorted(set(overrides) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(known)}")
    changes = {}
    for key, value in overrides.items():
        current = getattr(config, key)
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
        overrides = yaml.safe_load(path.read_text()) or {}   # JSON is YAML too
    except yaml.YAMLError as error:
        raise ValueError(f"{path}: not valid YAML or JSON ({error})") from None
    return overridden(default, overrides, str(path))
