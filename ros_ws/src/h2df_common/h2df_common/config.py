"""Settings as frozen dataclasses: the defaults in the class, overridden by a YAML 1.2 or JSON file, by command-line
options or by launch arguments (pure: no rclpy).

One way from a dataclass to its options: each field that a user sets
carries its description in ``metadata[HELP]``, and optionally ``OPTION`` (the
option's name, when it is not the field's) and ``CLI`` (more ``argparse``
keywords: ``choices``, ``metavar``, ``action``). :func:`add_options` makes the
``--options`` of those fields (:func:`option_fields`), :func:`from_options`
the dataclass of their values; :func:`launch_arguments` and :func:`from_texts` do the same for launch
arguments (``name:=text``); a node declares its ROS parameters from the same
fields (:func:`option_fields`, each with ``metadata[HELP]`` as its
description). Files are read with the one YAML 1.2 reader
(:mod:`h2df_common.yaml12`): ``1e-4`` is a number wherever it is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
from collections.abc import Iterable

from h2df_common.yaml12 import read_yaml, read_yaml_file

HELP = "help"
"""Key of a field's metadata: what it is (``--help``, launch's ``--show-args``, ROS parameter descriptions)."""
OPTION = "option"
"""Key of a field's metadata: the option's and the launch argument's name, when it is not the field's."""
CLI = "cli"
"""Key of a field's metadata: more ``argparse.add_argument`` keywords for its command-line option."""


def overridden(config, overrides: dict, where: str):
    """``config`` (a dataclass) with the keys of ``overrides`` replaced; nested dataclasses take nested mappings.

    An int is taken for a float field (``deadline_s: 1``). Raises
    ``ValueError`` naming ``where`` and the key for an unknown key or a bad
    value, a value other than true or false for a ``bool`` field included.
    """
    if not isinstance(overrides, dict):
        raise ValueError(f"{where}: expected a mapping of setting: value, found {type(overrides).__name__}")
    known = [f.name for f in dataclasses.fields(config)]
    unknown = sorted(set(overrides) - set(known), key=str)
    if unknown:
        raise ValueError(f"{where}: unknown setting(s) {', '.join(map(str, unknown))}; known: {', '.join(known)}")
    changes = {}
    for key, value in overrides.items():
        current = getattr(config, key)
        if isinstance(current, bool) and not isinstance(value, bool):
            raise ValueError(f"{where}: {key} must be true or false, got {value!r}")
        if dataclasses.is_dataclass(current):
            value = overridden(current, value, f"{where}: {key}")
        elif isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        changes[key] = value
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
    if not pathlib.Path(path).is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    return overridden(default, read_yaml_file(path) or {}, str(path))


def option_fields(config_class) -> list[dataclasses.Field]:
    """The fields of ``config_class`` that are options: those with a description, ``metadata[HELP]``."""
    return [f for f in dataclasses.fields(config_class) if HELP in f.metadata]


def option_name(option: dataclasses.Field) -> str:
    """The option's name (``--name``, ``name:=``): ``metadata[OPTION]`` or the field's name."""
    return option.metadata.get(OPTION, option.name)


def add_options(parser: argparse.ArgumentParser, fields: Iterable[dataclasses.Field]) -> None:
    """Add ``--name`` for each of ``fields`` (:func:`option_fields`), its default the field's (named in its help
    unless empty); a tuple field takes one or more values, a bool field is ``--name`` / ``--no-name``."""
    for option in fields:
        default, name = option.default, option_name(option)
        if isinstance(default, tuple):
            keywords = {"nargs": "+", "default": list(default)}
        elif isinstance(default, bool):
            keywords = {"action": argparse.BooleanOptionalAction, "default": default}
        else:
            keywords = {"type": type(default), "default": default}
        plain = "choices" not in option.metadata.get(CLI, {}) and not isinstance(default, bool)
        keywords.update({"metavar": name.upper()} if plain else {}, **option.metadata.get(CLI, {}))
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else str(default)
        help_text = option.metadata[HELP] + (f" (default: {shown})" if shown else "")
        parser.add_argument("--" + name.replace("_", "-"), dest=option.name, help=help_text.replace("%", "%%"),
                            **keywords)


def from_options(config_class, args: argparse.Namespace):
    """The ``config_class`` of the options :func:`add_options` added for its :func:`option_fields` (lists as
    tuples)."""
    values = {f.name: getattr(args, f.name) for f in option_fields(config_class)}
    return config_class(**{name: tuple(value) if isinstance(value, list) else value for name, value in values.items()})


def launch_arguments(config_class) -> dict[str, tuple[str, str]]:
    """Launch argument name -> (default as text, description) of each of :func:`option_fields` (a tuple: its items
    separated by spaces; a bool: true or false)."""
    def text(default) -> str:
        if isinstance(default, tuple):
            return " ".join(default)
        return str(default).lower() if isinstance(default, bool) else str(default)
    return {option_name(f): (text(f.default), f.metadata[HELP]) for f in option_fields(config_class)}


def from_texts(config_class, texts: dict[str, str]):
    """The ``config_class`` of launch arguments (name -> text, the names of :func:`launch_arguments`).

    A number or a bool is read as YAML 1.2 (``5000``, ``1e-4``, ``true``), a
    tuple as items separated by spaces, text as it is; ``ValueError`` names
    the argument whose text is not of its type.
    """
    values, defaults = {}, launch_arguments(config_class)
    for option in option_fields(config_class):
        name, default = option_name(option), option.default
        text = texts.get(name, defaults[name][0])
        if isinstance(default, tuple):
            values[option.name] = tuple(text.split())
        elif isinstance(default, bool):
            value = read_yaml(text, f"{name}:={text}") if text.strip() else None
            if not isinstance(value, bool):
                raise ValueError(f"{name}:={text!r}: give true or false, e.g. {name}:={str(not default).lower()}")
            values[option.name] = value
        elif isinstance(default, (int, float)):
            value = read_yaml(text, f"{name}:={text}") if text.strip() else None
            if isinstance(value, bool) or not isinstance(value, int if isinstance(default, int) else (int, float)):
                kind = "a whole number" if isinstance(default, int) else "a number"
                raise ValueError(f"{name}:={text!r}: give {kind}, e.g. {name}:={default}")
            values[option.name] = type(default)(value)
        else:
            values[option.name] = text
    return config_class(**values)
