"""Shared test setup: DDS on loopback in a domain of this test run's own, and where the engine data is."""

from __future__ import annotations

import os
import pathlib

import pytest

from h2df_common.dds import loopback_environment

# Every ROS process of the tests (this one and the nodes it starts) stays on
# loopback as env.sh puts it there, in a domain id no other test run on this machine uses at the same time.
os.environ.update(loopback_environment())
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
# A node that a test has to abort (SIGABRT) writes every thread's Python stack to its log first: where it hung.
os.environ["PYTHONFAULTHANDLER"] = "1"

from h2df_common.graph import freeze_heap  # noqa: E402
from h2df_training.data_files import FETCH_COMMAND, TEST_502, default_data_dir, missing_files  # noqa: E402


def pytest_collection_finish(session) -> None:
    """What the collection imported (torch, SB3, rclpy, the packages: 330,000 objects) stays out of the garbage
    collector's generations, as a cycle-critical node's does (``run_node``). A full collection of it took 0.2 to
    0.3 s (3 ms after this), which a test that answers the graph's cycles itself cannot afford: one cycle of
    ``tests/test_bridge_virtual_mabx.py``'s lockstep loop missed the MABX's 0.3 s deadline in a long run."""
    freeze_heap()


@pytest.fixture(scope="session")
def engine_data_dir() -> pathlib.Path:
    """The folder of the real engine data; tests that need it skip, saying why, when it is absent."""
    data_dir = default_data_dir()
    if missing := missing_files(data_dir):
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        pytest.skip(f"engine data not in {data_dir} (no {missing[0]}{more}): run `{FETCH_COMMAND}` (README, Data)")
    return data_dir


@pytest.fixture(scope="session")
def test_502(engine_data_dir):
    """Test_502 read and aligned (24,892 samples)."""
    from h2df_training.engine_data import read_test_file

    return read_test_file(engine_data_dir / TEST_502)


@pytest.fixture(scope="session")
def plant_dir():
    """The GRU plant artifact shipped with h2df_plant (fitted to Test_502), as the nodes and the env load it."""
    from h2df_plant.gru import DEFAULT_PLANT_DIR

    return DEFAULT_PLANT_DIR


@pytest.fixture
def logged_test_copy(engine_data_dir, tmp_path):
    """``make(rows, edit)``: a logged test file holding the first ``rows`` rows of every signal the import reads
    from Test_502, after ``edit(signals)`` changed them in place (name -> (rows,) array); its path."""
    import h5py

    from h2df_training import engine_data

    with h5py.File(engine_data_dir / TEST_502, "r") as source:
        group = source["Test_502_NoPress"]
        original = {name: group[name][()].ravel() for name in engine_data.SIGNALS_READ}

    def make(rows: int, edit) -> pathlib.Path:
        signals = {name: values[:rows].astype(float) for name, values in original.items()}
        edit(signals)
        path = tmp_path / "Test_997.mat"
        with h5py.File(path, "w") as file:
            copy = file.create_group("Test_997")
            for name, values in signals.items():
                copy.create_dataset(name, data=values[:, None])
        return path

    return make
