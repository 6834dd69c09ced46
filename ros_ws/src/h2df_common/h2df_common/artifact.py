"""Artifacts as data: a directory with ``weights.npz`` and ``spec.json``, written atomically and read with checks.

The plant model (:mod:`h2df_plant.gru`) and the policies (``h2df_agent.policy``)
share this layout and its provenance block; each checks the content of its own spec.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import pathlib
import shutil
import subprocess
import tempfile
import zipfile
from collections.abc import Mapping

import numpy as np

WEIGHTS_FILE = "weights.npz"
SPEC_FILE = "spec.json"


def file_sha256(path: str | pathlib.Path) -> str:
    """SHA-256 of a file's bytes, as hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def git_revision() -> str:
    """The commit of the h2df checkout this module lies in (``-dirty`` if it has changes), else ``"unknown"``."""
    here = pathlib.Path(__file__).resolve().parent
    try:
        revision = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                  check=True, timeout=10).stdout.strip()
        changes = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                 capture_output=True, text=True, check=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{revision}-dirty" if changes else revision


def provenance(data_sha256: Mapping[str, str], config: Mapping, seed: int | None, **details) -> dict:
    """The provenance block of a spec: data hashes, config, seed, git revision, creation time (UTC), ``details``."""
    return {
        "data_sha256": dict(data_sha256),
        "config": dict(config),
        "seed": seed,
        "git_revision": git_revision(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **details,
    }


def write_artifact(path: str | pathlib.Path, weights: Mapping[str, np.ndarray], spec: dict,
                   kind: str) -> pathlib.Path:
    """Write ``weights`` (float64) and ``spec`` as the new directory ``path``: complete or not at all.

    ``FileExistsError`` if ``path`` exists (an artifact is never overwritten);
    ``kind`` ("plant", "policy") names it in that message.
    """
    path = pathlib.Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; a {kind} artifact is never overwritten: choose another path "
                              "or remove the old one")
    text = json.dumps(spec, indent=2, allow_nan=False) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        np.savez(staging / WEIGHTS_FILE, **{key: np.asarray(value, dtype=np.float64) for key, value in weights.items()})
        (staging / SPEC_FILE).write_text(text)
        staging.chmod(0o755)
        staging.rename(path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return path


def read_artifact(path: str | pathlib.Path, kind: str, remedy: str,
                  error: type[Exception]) -> tuple[dict[str, np.ndarray], dict]:
    """``(weights, spec)`` of the artifact directory ``path``, unchecked in content.

    A missing directory or file, invalid JSON or a damaged ``.npz`` raises
    ``error`` with a message naming the file and ending in ``remedy``.
    """
    path = pathlib.Path(path)
    if not path.is_dir():
        raise error(f"{path}: no {kind} artifact there (expected a directory with {WEIGHTS_FILE} "
                    f"and {SPEC_FILE}); check the path or {remedy}")
    spec_file, weights_file = path / SPEC_FILE, path / WEIGHTS_FILE
    for file in (spec_file, weights_file):
        if not file.is_file():
            raise error(f"{file}: missing; {remedy}")
    try:
        spec = json.loads(spec_file.read_text())
    except (ValueError, UnicodeDecodeError) as problem:
        raise error(f"{spec_file}: not valid JSON ({problem}); the file is damaged: {remedy}") from None
    try:
        with np.load(weights_file, allow_pickle=False) as npz:
            weights = {key: npz[key] for key in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as problem:
        raise error(f"{weights_file}: not a readable .npz file ({problem}); the file is damaged: {remedy}") from None
    return weights, spec


def check_spec_header(spec, expected_format: str, version: int | tuple[int, ...], what: str, fail) -> None:
    """Nothing if ``spec`` is a JSON object with ``format`` ``expected_format`` and a ``version`` this h2df reads
    (``version``: one, or a tuple of them); else ``fail(problem)``.

    ``what`` names the artifact kind in the hint ("an h2df policy artifact");
    ``fail`` raises the caller's error with its file and remedy.
    """
    versions = version if isinstance(version, tuple) else (version,)
    if not isinstance(spec, dict):
        fail(f"expected a JSON object, found {type(spec).__name__}")
    if spec.get("format") != expected_format:
        fail(f"'format' is {spec.get('format')!r}, expected {expected_format!r} (is this {what}?)")
    if spec.get("version") not in versions:
        fail(f"'version' is {spec.get('version')!r}; this h2df reads version {' or '.join(map(str, versions))}")


def check_weights(weights: Mapping, expected: Mapping[str, tuple[int, ...]], where: str, layout: str,
                  error: type[Exception], remedy: str) -> dict[str, np.ndarray]:
    """float64 copies of ``weights`` if they have exactly the keys and shapes of ``expected``, all finite numbers.

    Else ``error`` naming ``where`` (the file), the key and the problem; ``layout``
    says in words what fixed the expected shapes (e.g. "the layer sizes in the spec").
    """
    missing = [key for key in expected if key not in weights]
    if missing:
        raise error(f"{where}: key(s) {', '.join(missing)} missing; {remedy}")
    unexpected = [key for key in weights if key not in expected]
    if unexpected:
        raise error(f"{where}: unexpected key(s) {', '.join(unexpected)} for {layout}; "
                    f"expected exactly {', '.join(expected)}; {remedy}")
    checked = {}
    for key, shape in expected.items():
        value = np.asarray(weights[key])
        if value.dtype.kind not in "fiu":
            raise error(f"{where}: key {key!r} has dtype {value.dtype}, expected numbers; {remedy}")
        if value.shape != tuple(shape):
            raise error(f"{where}: key {key!r} has shape {value.shape}, expected {tuple(shape)} for {layout}; {remedy}")
        bad = np.count_nonzero(~np.isfinite(value))
        if bad:
            raise error(f"{where}: key {key!r} has {bad} non-finite values (NaN or inf); "
                        f"the training diverged: {remedy}")
        checked[key] = value.astype(np.float64)
    return checked
