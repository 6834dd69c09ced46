"""YAML 1.2, the one reader of every YAML (and JSON) file h2df reads (pure: no rclpy).

YAML 1.2 reads numbers as JSON does and as ROS's own parameter-file parser
does: ``1e-4`` and ``3E5`` are floats (YAML 1.1 readers such as PyYAML's
``safe_load`` leave them strings). Only ``true`` and ``false`` are booleans
(``yes`` and ``on`` are strings, which ROS's parser reads as booleans: write
``true``). Every JSON text is YAML 1.2, so h2df writes the YAML files it makes
(bag metadata) as JSON.
"""

from __future__ import annotations

import pathlib

from ruamel.yaml import YAML
from ruamel.yaml.error import YAMLError


def read_yaml(text: str, where: str) -> object:
    """The data of YAML (or JSON) ``text``; ``ValueError`` naming ``where`` if it is not valid YAML."""
    try:
        return YAML(typ="safe", pure=True).load(text)   # plain data only: no tags, no objects
    except YAMLError as error:
        raise ValueError(f"{where}: not valid YAML or JSON ({' '.join(str(error).split())})") from None


def read_yaml_file(path: str | pathlib.Path) -> object:
    """The data of the YAML (or JSON) file ``path``; ``FileNotFoundError`` if it is missing, ``ValueError`` naming
    it if it is not valid YAML."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    return read_yaml(path.read_text(), str(path))
