"""What every run directory shares: it is never overwritten, and its JSON files are written one way."""

from __future__ import annotations

import json
import pathlib


def new_run_dir(run_dir: str | pathlib.Path) -> pathlib.Path:
    """``run_dir`` as a path, if it does not exist yet (``FileExistsError`` otherwise)."""
    run_dir = pathlib.Path(run_dir)
    if run_dir.exists():
        raise FileExistsError(f"{run_dir} exists; a run directory is never overwritten: choose another --out")
    return run_dir


def write_json(path: pathlib.Path, content) -> None:
    """``content`` as indented JSON (NaN refused: absent values are ``null``)."""
    path.write_text(json.dumps(content, indent=2, allow_nan=False) + "\n")
