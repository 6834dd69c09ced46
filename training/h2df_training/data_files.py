"""The public engine data h2df uses: which files, where they come from, and where they lie on this machine.

The files are those of the University of Alberta / RWTH Aachen H2DF project by A. Winkler, V. Sharma,
D. Gordon and A. Norouzi, Apache License 2.0 (kept beside them as ``LICENSE.apache-2.0``):
``Test_502_NoPress.mat`` from ``alexwin9478/H2dfDnnTrainExpData`` (Zenodo DOI 10.5281/zenodo.16902579) and
the published MATLAB GRU models with their normalisation from ``alexwin9478/H2dfDeepMpc`` (Zenodo DOI
10.5281/zenodo.16902939). ``h2df data fetch`` downloads them (:mod:`h2df_training.data_fetch`).

The data folder is, first match wins (:func:`default_data_dir`):

1. ``$H2DF_DATA_DIR`` if it is set (whether or not it holds the data);
2. the user folder ``$XDG_DATA_HOME/h2df/data`` (``~/.local/share/h2df/data``), where ``h2df data fetch``
   writes, if it holds the data;
3. ``../shared/data/h2df_engine`` beside the repository, if it holds the data;
4. else the user folder again, so that a message about missing data names the folder the fetch fills.

This module imports nothing heavy, so the tests, ``env.sh`` and the demo can ask it cheaply:
``python -m h2df_training.data_files`` prints the data folder and exits 1 if it does not hold the data.
"""

from __future__ import annotations

import os
import pathlib
import sys
from dataclasses import dataclass

DATA_DIR_VARIABLE = "H2DF_DATA_DIR"
"""Environment variable naming the data folder; it overrides every default."""

FETCH_COMMAND = "h2df data fetch"
"""The command that downloads the data into the user folder."""

TEST_502 = "Test_502_NoPress.mat"
"""The logged test the plant, the virtual engine and the fallback map are fitted to."""

MATLAB_MODELS = "matlab_reference_model"
"""Subfolder of the published MATLAB models and their normalisation."""

PUBLIC_BASE_URL = "https://raw.githubusercontent.com"
"""Where the public files are served from: ``BASE/owner/name/commit/path`` of their repository."""


@dataclass(frozen=True)
class DataFile:
    """One public file: where it lies in the data folder, its content, and where it is published."""

    path: str
    """Path inside the data folder."""
    sha256: str
    """SHA-256 of its content, hex."""
    size: int
    """Its size in bytes."""
    repository: str
    """The GitHub repository (owner/name) that publishes it."""
    commit: str
    """The repository's commit it is taken from."""
    source_path: str
    """Its path in that repository."""
    doi: str
    """The Zenodo DOI of the repository's archived release (to cite)."""

    def public_url(self, base_url: str = PUBLIC_BASE_URL) -> str:
        """The URL of the file in its public repository."""
        return f"{base_url.rstrip('/')}/{self.repository}/{self.commit}/{self.source_path}"


_TRAIN_DATA = ("alexwin9478/H2dfDnnTrainExpData", "f10b2988273bdb1adab3301135dda68156dddd44",
               "10.5281/zenodo.16902579")
_DEEP_MPC = ("alexwin9478/H2dfDeepMpc", "7efd2249321899b7c9657477fbd60e5a75bfda03", "10.5281/zenodo.16902939")


def _published(path: str, sha256: str, size: int, source: tuple[str, str, str], source_path: str) -> DataFile:
    repository, commit, doi = source
    return DataFile(path, sha256, size, repository, commit, source_path, doi)


DATA_FILES = (
    _published(TEST_502, "4560dfd48efd18b359f4d72ac2e2e8d0200ce1d7132134613f36e80b0a27ca2f", 3_449_258,
               _TRAIN_DATA, "data/Test_502_NoPress.mat"),
    _published(f"{MATLAB_MODELS}/Par_2024_0008_0008_0271.mat",
               "325c64935bd00243b91cf35e19636adbfee666ad6eb5b76e83529e44c2d1eb71", 38_994,
               _DEEP_MPC, "acados_implementation/data/Par_2024_0008_0008_0271.mat"),
    _published(f"{MATLAB_MODELS}/Par_2024_0008_0008_0282.mat",
               "50ce9b33e5d49362c0536594492637c1d8cae9b601c145b8aa2edbdb72ba8cd1", 34_357,
               _DEEP_MPC, "acados_implementation/data/Par_2024_0008_0008_0282.mat"),
    _published(f"{MATLAB_MODELS}/2024_480_to_507_GRU_normalized_post.mat",
               "394e7d239899873de97b882e498271be5f99104a812826e8bf86f0970de8adce", 4_180_957,
               _DEEP_MPC, "acados_implementation/data/2024_480_to_507_GRU_normalized_post.mat"),
    _published("LICENSE.apache-2.0", "c71d239df91726fc519c6eb72d318ec65820627232b2f796219e87dcf35d0ab4", 11_357,
               _TRAIN_DATA, "LICENSE"),
)
"""Every file of the data folder that h2df uses or must keep beside them (the licence)."""


def user_data_dir() -> pathlib.Path:
    """The user's data folder, ``$XDG_DATA_HOME/h2df/data`` (default ``~/.local/share/h2df/data``)."""
    base = os.environ.get("XDG_DATA_HOME") or pathlib.Path.home() / ".local" / "share"
    return pathlib.Path(base) / "h2df" / "data"


def shared_data_dir() -> pathlib.Path:
    """``shared/data/h2df_engine`` beside the repository (as on the project's CI machines)."""
    return pathlib.Path(__file__).resolve().parents[3] / "shared" / "data" / "h2df_engine"


def missing_files(folder: pathlib.Path) -> list[str]:
    """The paths of :data:`DATA_FILES` that are not files in ``folder`` (presence only, not checksums)."""
    return [file.path for file in DATA_FILES if not (folder / file.path).is_file()]


def holds_data(folder: pathlib.Path) -> bool:
    """Whether every file of :data:`DATA_FILES` is in ``folder``."""
    return not missing_files(folder)


def default_data_dir() -> pathlib.Path:
    """The data folder h2df uses: ``$H2DF_DATA_DIR``, else the first of the user folder and the shared one
    beside the repository that holds the data, else the user folder (see the module's docstring)."""
    if os.environ.get(DATA_DIR_VARIABLE):
        return pathlib.Path(os.environ[DATA_DIR_VARIABLE])
    for folder in (user_data_dir(), shared_data_dir()):
        if holds_data(folder):
            return folder
    return user_data_dir()


if __name__ == "__main__":   # `python -m h2df_training.data_files`, for env.sh and scripts/demo.sh
    folder = default_data_dir()
    print(folder)
    sys.exit(0 if holds_data(folder) else 1)
