"""Bad input at the bench: what a user can get wrong, and that h2df refuses it in one line that says what to do.

Each case asserts the whole promise: a clear error, exit status 2 (the ``h2df`` commands and the
nodes alike), nothing half started (no run directory, bag or output file left behind) and nothing
overwritten (an existing output is byte-identical afterwards). Datagrams off the wire get the bridge's own
promise: every one lands in the counter it belongs in, and none breaks the receive path.

Covered in the modules' own tests and not repeated here:

- damaged artifacts at their loaders: plant (test_gru_core.py, CORRUPTIONS), policy (test_policy_runtime.py),
  fallback map (test_fallback_map.py), virtual engine parameter files (test_virtual_engine.py); a policy for
  another observation layout or plant at the agent core (test_agent_core.py) and in validation
  (test_validation.py);
- node parameters: test_plant_node.py, test_agent_node.py (unknown agent names), test_selector_node.py (``force``
  switched at run time, a cascade order naming an agent not configured), test_bridge_virtual_mabx.py,
  test_recorder.py (an existing bag, no topics, a run_dir that is a file), test_dds_exchange.py (the reference
  node's source);
- data and settings files: test_data_import.py, test_engine_data.py, test_dataset.py, test_matlab_import.py,
  test_plant_fit.py, test_agent_train.py (every bad training setting), test_fallback_map.py, test_engine_fit.py;
  bags with bits flipped at random and where it hurts: test_bag_roundtrip.py; ``h2df rig run``:
  test_rig_graph.py; datagram sequences (far jumps and resyncs too) and mutated reports: test_mabx_codec.py,
  test_mabx_link.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import re
import shutil
import struct
import tempfile
import zlib
from collections.abc import Callable

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from h2df_agent.agent_core import shipped_policy
from h2df_agent.fallback_map import DEFAULT_FALLBACK_MAP_DIR
from h2df_mabx_bridge.bridge_node import LAST_CYCLE, cycle_messages
from h2df_mabx_bridge.codec import (CRC, HEADER, MAGIC, MESSAGE_TYPES, VERSION, ActuationCommand, CycleReport,
                                    Heartbeat, Mode, Reason, Role, encode)
from h2df_mabx_bridge.link import LinkConfig, ReceiveLink
from h2df_common import signals
from h2df_common.artifact import SPEC_FILE, WEIGHTS_FILE
from h2df_common.bag import BagWriter
from h2df_common.msgtypes import message_class
from h2df_common.graph import ENGINE_CYCLE_TOPIC
from h2df_plant.gru import DEFAULT_PLANT_DIR
from h2df_common.topics import MESSAGE_TYPES as TOPIC_TYPES
from hypothesis import given, settings
from hypothesis import strategies as st
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.serialization import serialize_message

from h2df_training import cli
from h2df_training.data_files import TEST_502, default_data_dir
from ros_processes import ros_run, wait_until

PPO = shipped_policy("ppo")
PLANT = DEFAULT_PLANT_DIR
DATA_FILE = default_data_dir() / TEST_502
NODE_EXIT_S = 30.0
"""Longest a node may take to refuse its input and exit."""


# -- bad input, made in the test's own folder when a case runs ---------------------------------------------------

Damage = Callable[[pathlib.Path], None]
"""Changes an artifact directory in place."""


def cut(file: str) -> Damage:
    """``file`` cut to half its bytes, as an interrupted copy leaves it."""
    def damage(artifact: pathlib.Path) -> None:
        data = (artifact / file).read_bytes()
        (artifact / file).write_bytes(data[:len(data) // 2])
    return damage


def spec_edited(edit: Callable[[dict], object]) -> Damage:
    """``spec.json`` changed by ``edit``."""
    def damage(artifact: pathlib.Path) -> None:
        spec = json.loads((artifact / SPEC_FILE).read_text())
        edit(spec)
        (artifact / SPEC_FILE).write_text(json.dumps(spec, indent=2))
    return damage


def nan_weight(artifact: pathlib.Path) -> None:
    """One NaN in the first weight array, as a diverged training leaves it."""
    with np.load(artifact / WEIGHTS_FILE) as npz:
        weights = dict(npz)
    first = next(iter(weights))
    weights[first].flat[0] = np.nan
    np.savez(artifact / WEIGHTS_FILE, **weights)


def reformatted_spec(artifact: pathlib.Path) -> None:
    """The same spec written with other whitespace: the same model, but another artifact hash."""
    (artifact / SPEC_FILE).write_text(json.dumps(json.loads((artifact / SPEC_FILE).read_text())))


def renamed_observations(spec: dict) -> None:
    spec["observation"]["names"] = [f"entry_{i}" for i in range(len(spec["observation"]["names"]))]


@dataclasses.dataclass(frozen=True)
class Damaged:
    """A copy of the artifact directory ``artifact`` with ``damage`` done to it."""

    artifact: pathlib.Path
    damage: Damage

    def make(self, folder: pathlib.Path) -> str:
        copy = shutil.copytree(self.artifact, pathlib.Path(tempfile.mkdtemp(dir=folder)) / self.artifact.name)
        self.damage(copy)
        return str(copy)


@dataclasses.dataclass(frozen=True)
class File:
    """A file with ``content``, or no file at all (``None``)."""

    name: str
    content: str | None

    def make(self, folder: pathlib.Path) -> str:
        path = folder / self.name
        if self.content is not None:
            path.write_text(self.content)
        return str(path)


def engine_cycle_bag(path: pathlib.Path, cycles: int = 200) -> pathlib.Path:
    """A bag of ``cycles`` EngineCycle messages as a rig records them, actuation and outputs varying a little."""
    Header, Stamp = message_class("std_msgs/msg/Header"), message_class("builtin_interfaces/msg/Time")
    Cycle = message_class(TOPIC_TYPES[ENGINE_CYCLE_TOPIC])
    with BagWriter(path) as bag:
        bag.add_topic(ENGINE_CYCLE_TOPIC, TOPIC_TYPES[ENGINE_CYCLE_TOPIC])
        for k in range(cycles):
            bag.write(ENGINE_CYCLE_TOPIC, (k + 1) * 80_000_000, Cycle(
                header=Header(stamp=Stamp(sec=k, nanosec=0), frame_id="rig"), cycle=k, source=Cycle.SOURCE_MABX,
                imep_bar=5.0 + k % 7 * 0.5, nox_ppm=400.0 + k % 5 * 50, soot_mg_m3=0.1 + k % 3 * 0.1,
                mprr_bar_per_deg=3.0 + k % 4 * 0.5,
                **dict(zip(signals.ACTUATOR_FIELDS, (signals.BASE_CALIBRATION + k % 6 * 0.01).tolist())),
                engine_speed_rpm=1500.0, h2_energy_share_pct=math.nan, ca50_deg=math.nan, load_request_valid=False,
                load_request_imep_bar=math.nan, status_flags=0, safety_stop_flags=0))
    return path


def mcap_cut(bag: pathlib.Path) -> None:
    """The bag's MCAP file cut to half, as a copy interrupted or a disk filled up leaves it."""
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:mcap.stat().st_size // 2])


def mcap_string_damaged(bag: pathlib.Path) -> None:
    """Cycle 10's frame id given a string length of 2^24, as flipped bits leave it: the bag opens, but its chunk
    fails its CRC when it is read."""
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    at = -1
    for _ in range(11):
        at = data.index(b"rig\x00", at + 1)
    struct.pack_into("<I", data, at - 4, 1 << 24)
    mcap.write_bytes(data)


DAMAGED_ON_THE_WAY = (r"is damaged: reading stopped after 0 messages \(the last one reached: none; Chunk checksum "
                      r"mismatch.*recover_bag.*record it again or import it again")
"""What reading :func:`mcap_string_damaged`'s bag says."""


@dataclasses.dataclass(frozen=True)
class Bag:
    """A bag of engine cycles with ``damage`` done to it (none: a good one)."""

    damage: Damage = lambda bag: None

    def make(self, folder: pathlib.Path) -> str:
        bag = engine_cycle_bag(pathlib.Path(tempfile.mkdtemp(dir=folder)) / "bag")
        self.damage(bag)
        return str(bag)


OUT = "OUT"
"""Where a command's output goes: replaced by a path in the test's folder that must not appear."""


def made(values, folder: pathlib.Path, out: pathlib.Path) -> list[str]:
    """The command line ``values`` with every input made in ``folder`` and ``OUT`` replaced by ``out``."""
    return [str(out) if v == OUT else v.make(folder) if hasattr(v, "make") else str(v) for v in values]


def run_h2df(arguments: list[str], capsys) -> tuple[int, str]:
    """``h2df ARGUMENTS`` in this process: its exit status and what it wrote to stderr."""
    status = cli.main(arguments)
    return status, capsys.readouterr().err


def snapshot(path: pathlib.Path) -> dict[str, bytes]:
    """Every file under ``path`` (or ``path`` itself) by relative name, with its bytes."""
    if path.is_file():
        return {"": path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# -- the h2df commands ----------------------------------------------------------------------------------------

VALIDATE = ["agent", "validate", "--plant", PLANT, "--out", OUT]


@pytest.mark.parametrize(("command", "message"), [
    pytest.param(VALIDATE + ["--policy", Damaged(PPO, cut(WEIGHTS_FILE))],
                 r"weights\.npz: not a readable \.npz file .*h2df agent train", id="policy: weights cut short"),
    pytest.param(VALIDATE + ["--policy", Damaged(PPO, cut(SPEC_FILE))],
                 r"spec\.json: not valid JSON .*h2df agent train", id="policy: spec cut short"),
    pytest.param(VALIDATE + ["--policy", Damaged(PPO, nan_weight)],
                 r"non-finite values \(NaN or inf\); the training diverged", id="policy: NaN weights"),
    pytest.param(VALIDATE + ["--policy", Damaged(PPO, spec_edited(lambda s: s.pop("observation")))],
                 r"'observation' must be an object", id="policy: spec without observation"),
    pytest.param(VALIDATE + ["--policy", Damaged(PPO, spec_edited(renamed_observations))],
                 r"is none of the layouts paper, rate_aware .*h2df agent train", id="policy: another observation layout"),
    pytest.param(VALIDATE + ["--policy", PPO, "--observer", Damaged(PLANT, reformatted_spec)],
                 r"not the plant the policy was trained on .*give the trained-on artifact",
                 id="policy: observer of another plant"),
    pytest.param(["agent", "validate", "--policy", PPO, "--plant", Damaged(PLANT, cut(SPEC_FILE)), "--out", OUT],
                 r"spec\.json: not valid JSON .*h2df plant fit", id="plant: spec cut short"),
    pytest.param(["agent", "validate", "--policy", PPO, "--out", OUT,
                  "--plant", Damaged(PLANT, spec_edited(lambda s: s.pop("architecture")))],
                 r"'architecture' must have exactly the keys", id="plant: spec without architecture"),
    pytest.param(["plant", "eval", "--model", Damaged(PLANT, nan_weight), "--data", Bag()],
                 r"non-finite values .*h2df plant fit", id="plant: NaN weights"),
    pytest.param(["plant", "eval", "--model", Damaged(PLANT, spec_edited(lambda s: s["architecture"].update(
        encoder_sizes=[16, 32, 64]))), "--data", Bag()], r"has shape \(32, 5\), expected \(16, 5\)",
                 id="plant: weights of another shape"),
    pytest.param(["engine", "eval", "--data", Bag(), "--params", File("params.json", None), "--json", OUT],
                 r"no virtual engine parameter file there; give the file `h2df engine fit` wrote",
                 id="engine parameters: missing"),
    pytest.param(["engine", "eval", "--data", Bag(), "--params", File("params.json", '{"format": "h2df-virtual'),
                  "--json", OUT], r"not a JSON file .*h2df engine fit", id="engine parameters: cut short"),
    pytest.param(["plant", "fit", "--data", File("no_bag", None), "--out", OUT],
                 r"no_bag is not a rosbag2 bag .*h2df data import", id="data: missing bag (plant fit)"),
    pytest.param(["plant", "eval", "--model", PLANT, "--data", File("no_bag", None)],
                 r"no_bag is not a rosbag2 bag", id="data: missing bag (plant eval)"),
    pytest.param(["engine", "eval", "--data-file", File("Test_1.mat", None), "--json", OUT],
                 r"Test_1\.mat does not exist", id="data: missing test file (engine eval)"),
    pytest.param(["engine", "fit", "--data-file", File("Test_1.mat", None), "--out", OUT],
                 r"Test_1\.mat does not exist", id="data: missing test file (engine fit)"),
    pytest.param(["data", "import", Bag(), "--out", OUT],
                 r"is a directory, not a logged test file", id="data: a folder for a test file"),
    pytest.param(["plant", "eval", "--model", PLANT, "--data", Bag(mcap_cut)],
                 r"cannot be read .*h2df data import", id="data: bag cut short (plant eval)"),
    pytest.param(["plant", "fit", "--data", Bag(lambda b: next(b.glob("*.mcap")).unlink()), "--out", OUT],
                 r"cannot be read \(Some database files are missing", id="data: bag without its MCAP (plant fit)"),
    pytest.param(["engine", "eval", "--data", Bag(lambda b: (b / "metadata.yaml").write_text("{{: no")),
                  "--json", OUT], r"cannot be read \(Could not load YAML", id="data: bag metadata damaged"),
    pytest.param(["agent", "fit-fallback", "--data", Bag(mcap_cut), "--out", OUT],
                 r"cannot be read", id="data: bag cut short (fit-fallback)"),
    pytest.param(["data", "info", Bag(mcap_cut)], r"cannot be read", id="data: bag cut short (data info)"),
    *(pytest.param(command, DAMAGED_ON_THE_WAY, id=f"data: bag damaged inside ({command[0]} {command[1]})")
      for command in (["plant", "fit", "--data", Bag(mcap_string_damaged), "--out", OUT],
                      ["plant", "eval", "--model", PLANT, "--data", Bag(mcap_string_damaged)],
                      ["engine", "eval", "--data", Bag(mcap_string_damaged), "--json", OUT],
                      ["agent", "fit-fallback", "--data", Bag(mcap_string_damaged), "--out", OUT],
                      ["data", "info", Bag(mcap_string_damaged)])),
])
def test_a_command_refuses_bad_input_in_one_line_and_leaves_nothing(command, message, tmp_path, capsys):
    out = tmp_path / "out"
    status, error = run_h2df(made(command, tmp_path, out), capsys)
    assert status == 2 and error.startswith("h2df ") and "Traceback" not in error
    assert re.search(message, error), error
    assert not out.exists()


CSV = "load_cycle.csv"


@pytest.mark.parametrize(("content", "message"), [
    pytest.param("imep_ref_bar\n6.0\nabc\n", r"load_cycle\.csv:3: imep_ref_bar='abc' is not a number", id="text"),
    pytest.param("imep_ref_bar\n6.0\nnan\n", r"load_cycle\.csv:3: imep_ref_bar='nan' must be a finite IMEP above 0",
                 id="NaN"),
    pytest.param("imep_ref_bar\ninf\n", r":2: imep_ref_bar='inf' must be a finite IMEP", id="infinity"),
    pytest.param("imep_ref_bar\n6.0\n-1.5\n", r":3: imep_ref_bar='-1.5' must be a finite IMEP above 0 bar",
                 id="negative"),
    pytest.param("imep_ref_bar\n0\n", r":2: imep_ref_bar='0' must be a finite IMEP above 0 bar", id="zero"),
    pytest.param("time_s,imep_ref_bar\n0.0\n", r":2: imep_ref_bar='' is not a number", id="short row"),
    pytest.param("", r"no column 'imep_ref_bar' \(found None\); a load cycle has one row per engine cycle",
                 id="empty file"),
    pytest.param("imep_ref_bar\n", r"no rows under 'imep_ref_bar'", id="no rows"),
    pytest.param("imep\n6.0\n", r"no column 'imep_ref_bar' \(found \['imep'\]\)", id="missing column"),
    pytest.param("imep_ref_bar|time_s\n6.0|0.0\n", r"no column 'imep_ref_bar' \(found \['imep_ref_bar\|time_s'\]\)",
                 id="pipes"),
    pytest.param("time_s;imep_ref_bar\n0,0;6,0\n0,08;sechs\n", r":3: imep_ref_bar='sechs' is not a number",
                 id="semicolons, text"),
    pytest.param("time_s,imep_ref_bar\n0.0,6.0\n1.0,6.5\n1.0,7.0\n",
                 r":4: time_s='1.0' must be a finite time after the row before's", id="time repeated"),
    pytest.param("time_s,imep_ref_bar\n0.0,6.0\nsoon,6.5\n", r":3: time_s='soon' is not a number", id="time text"),
    pytest.param(None, r"load cycle .*load_cycle\.csv does not exist", id="missing file"),
])
def test_a_load_cycle_with_bad_rows_is_refused_naming_the_row(content, message, tmp_path, capsys):
    out = tmp_path / "out"
    status, error = run_h2df(made(["agent", "validate", "--policy", PPO, "--plant", PLANT,
                                   "--reference", File(CSV, content), "--out", OUT], tmp_path, out), capsys)
    assert status == 2 and re.search(message, error), error
    assert not out.exists()


@pytest.mark.parametrize("command", [
    pytest.param(["data", "import", DATA_FILE, "--out", OUT], id="data import"),
    pytest.param(["plant", "fit", "--data", Bag(), "--out", OUT], id="plant fit"),
    pytest.param(["agent", "train", "--algo", "ppo", "--plant", PLANT, "--timesteps", "64", "--out", OUT],
                 id="agent train"),
    pytest.param(["agent", "validate", "--policy", PPO, "--plant", PLANT, "--out", OUT], id="agent validate"),
    pytest.param(["agent", "fit-fallback", "--data", Bag(), "--out", OUT], id="agent fit-fallback"),
    pytest.param(["engine", "fit", "--data-file", DATA_FILE, "--out", OUT], id="engine fit"),
])
def test_an_existing_output_is_never_overwritten(command, tmp_path, capsys):
    out = tmp_path / "out"
    if command[0] == "engine":   # its output is one parameter file
        out.write_text('{"format": "h2df-virtual-engine-params/1", "params": "from an earlier fit"}')
    else:                        # a run directory (a bag for data import) from an earlier run
        (out / "bag").mkdir(parents=True)
        (out / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        (out / "metrics.json").write_text('{"imep_rmse_bar": 0.1}\n')
    before = snapshot(out)
    status, error = run_h2df(made(command, tmp_path, out), capsys)
    assert status == 2 and re.search(r"exists.*(never overwritten|nothing is overwritten)", error), error
    assert snapshot(out) == before


ENGINE_EVAL = ["engine", "eval", "--data", Bag(), "--json", OUT]


@pytest.mark.parametrize(("command", "existing"), [
    pytest.param(ENGINE_EVAL, "metrics.json", id="engine eval"),
    pytest.param(ENGINE_EVAL, "metrics.png", id="engine eval: the plot it writes beside"),
    pytest.param(["plant", "eval", "--model", PLANT, "--data", Bag(), "--json", OUT], "metrics.json", id="plant eval"),
    pytest.param(["agent", "validate", "--policy", PPO, "--plant", PLANT, "--json", OUT, "--out", File("run", None)],
                 "metrics.json", id="agent validate"),
])
def test_an_existing_json_output_is_refused_before_anything_runs(command, existing, tmp_path, capsys):
    (tmp_path / existing).write_text("from an earlier run\n")
    arguments = made(command, tmp_path, tmp_path / "metrics.json")
    before = set(tmp_path.iterdir())
    status, error = run_h2df(arguments, capsys)
    assert status == 2 and re.search(rf"{existing} exists; choose another --json or remove it", error), error
    assert (tmp_path / existing).read_text() == "from an earlier run\n"
    assert set(tmp_path.iterdir()) == before   # no run directory, no plot


# -- the nodes --------------------------------------------------------------------------------------------------

@pytest.mark.graph
@pytest.mark.parametrize(("package", "executable", "parameters", "message"), [
    pytest.param("h2df_plant", "plant_node", {"deadline_s": "fast"},
                 r"'deadline_s' to 'fast' of type 'STRING', expecting type 'DOUBLE'.*give deadline_s as a float, "
                 r"with a decimal point: deadline_s:=1.0", id="plant_node: a string for a float"),
    pytest.param("h2df_plant", "plant_node", {"n_cycles": -3}, r"n_cycles=-3 must be >= 0 \(.*0: run until stopped\)",
                 id="plant_node: negative cycle count"),
    pytest.param("h2df_plant", "plant_node", {"min_subscribers": -1}, r"min_subscribers=-1 must be >= 0",
                 id="plant_node: negative subscriber count"),
    pytest.param("h2df_plant", "plant_node", {"plant": Damaged(PLANT, nan_weight)},
                 r"non-finite values .*h2df plant fit", id="plant_node: NaN weights"),
    pytest.param("h2df_agent", "agent_node", {"observer": Damaged(PLANT, reformatted_spec)},
                 r"not the plant the policy was trained on", id="agent_node: observer of another plant"),
    pytest.param("h2df_agent", "agent_node", {"policy": Damaged(PPO, nan_weight)},
                 r"non-finite values .*re-export the policy with `h2df agent train`", id="agent_node: NaN weights"),
    pytest.param("h2df_agent", "selector_node", {"fallback_map": Damaged(DEFAULT_FALLBACK_MAP_DIR, cut(WEIGHTS_FILE))},
                 r"weights\.npz: not a readable \.npz file .*h2df agent fit-fallback",
                 id="selector_node: fallback map cut short"),
    pytest.param("h2df_mabx_bridge", "bridge_node", {"deadline_s": -0.04, "local_port": 0},
                 r"deadline_s=-0.04 must be finite and >= 0.001", id="bridge_node: negative deadline"),
    pytest.param("h2df_mabx_bridge", "bridge_node", {"local_port": 70000},
                 r"local_port=70000 must be in \[0, 65535\]", id="bridge_node: no port"),
    pytest.param("h2df_mabx_bridge", "bridge_node", {"local_address": "192.0.2.1"},
                 r"cannot receive on 192\.0\.2\.1:50101 .*set local_address/local_port", id="bridge_node: not ours"),
    pytest.param("h2df_mabx_bridge", "virtual_mabx", {"port": 0, "engine_params": File("params.json", None)},
                 r"no virtual engine parameter file there", id="virtual_mabx: missing engine parameters"),
    pytest.param("h2df_mabx_bridge", "virtual_mabx", {"port": 70000},
                 r"port=70000: must be a UDP port, 1\.\.65535", id="virtual_mabx: no port"),
    pytest.param("h2df_mabx_bridge", "virtual_mabx", {"port": 0, "seed": -1}, r"seed=-1: must be at least 0",
                 id="virtual_mabx: negative seed"),
    pytest.param("h2df_plant", "plant_node", {"mode": "replay", "bag": Bag(mcap_string_damaged)}, DAMAGED_ON_THE_WAY,
                 id="plant_node: replay of a bag damaged inside"),
    pytest.param("h2df_bringup", "reference_node", {"source": "bag", "bag": Bag(mcap_string_damaged)},
                 DAMAGED_ON_THE_WAY, id="reference_node: a bag damaged inside"),
    pytest.param("h2df_bringup", "reference_node", {"source": "csv", "csv_path": File(CSV, "imep_ref_bar\n6\nnan\n")},
                 r"load_cycle\.csv:3: imep_ref_bar='nan' must be a finite IMEP above 0 bar",
                 id="reference_node: a load cycle with a bad row"),
])
def test_a_node_refuses_bad_input_and_exits_2_before_it_starts(package, executable, parameters, message, tmp_path):
    parameters = {name: value.make(tmp_path) if hasattr(value, "make") else value for name, value in parameters.items()}
    with ros_run(package, executable, parameters, tmp_path) as process:
        assert wait_until(lambda: process.poll() is not None, NODE_EXIT_S)
    log = (tmp_path / f"{executable}.log").read_text()
    assert process.returncode == 2 and "Traceback" not in log, log
    assert re.search(message, log), log


class ParameterClient:
    """What `ros2 param set` and `ros2 param get` do, for one node."""

    def __init__(self, node_name: str) -> None:
        rclpy.init()
        self.node = rclpy.create_node("test_bad_input_parameters")
        self.setter = self.node.create_client(SetParameters, f"/{node_name}/set_parameters")
        self.getter = self.node.create_client(GetParameters, f"/{node_name}/get_parameters")

    def _call(self, client, request):
        assert client.wait_for_service(timeout_sec=NODE_EXIT_S)
        future = client.call_async(request)
        assert wait_until(future.done, 10.0, lambda: rclpy.spin_once(self.node, timeout_sec=0.02))
        return future.result()

    def set(self, name: str, value):
        """The result of setting ``name`` to ``value``: ``successful`` and the ``reason``."""
        message = Parameter(name, value=value).to_parameter_msg()
        return self._call(self.setter, SetParameters.Request(parameters=[message])).results[0]

    def get(self, name: str):
        """The value of ``name`` now."""
        return parameter_value_to_python(self._call(self.getter, GetParameters.Request(names=[name])).values[0])

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown()


@pytest.mark.graph
@pytest.mark.parametrize(("name", "value", "reason"), [
    pytest.param("force", "sac", r"force='sac' is neither a configured agent", id="force: an unknown agent"),
    pytest.param("force", 5, r"[Ww]rong parameter type", id="force: a number"),
    pytest.param("deadline_s", 0.5, r"read-only", id="deadline_s: fixed at start"),
])
def test_the_selector_refuses_a_bad_setting_at_run_time_and_keeps_running(name, value, reason, tmp_path):
    client = ParameterClient("selector")
    try:
        with ros_run("h2df_agent", "selector_node", {"agents": ["ppo"]}, tmp_path) as selector:
            result = client.set(name, value)
            assert not result.successful and re.search(reason, result.reason), result.reason
            assert selector.poll() is None
            assert client.get("force") == ""                       # nothing changed
            assert client.set("force", "fallback").successful      # and it still takes a good setting
    finally:
        client.close()
    assert "Traceback" not in (tmp_path / "selector_node.log").read_text()


# -- datagrams off the wire: the bridge's receive path ------------------------------------------------------------

def unchecked(message, **header) -> bytes:
    """The datagram of ``message`` as the codec lays it out, CRC valid, without ``encode``'s value checks.

    ``header`` overrides ``version``, ``code`` (the message type) or ``length``.
    """
    kind = next(t for t in MESSAGE_TYPES if t.cls is type(message))
    fields = {"version": VERSION, "code": kind.code, "length": kind.size, **header}
    body = (HEADER.pack(MAGIC, fields["version"], fields["code"], fields["length"], message.cycle,
                        message.timestamp_us) + kind.payload.pack(*(getattr(message, f.name) for f in kind.fields)))
    return body + CRC.pack(zlib.crc32(body))


finite = st.floats(allow_nan=False, allow_infinity=False)
REPORT_VALUES = st.builds(
    dict, **{name: finite for name in (*signals.OUTPUT_FIELDS, *signals.ACTUATOR_FIELDS, "engine_speed_rpm")},
    h2_energy_share_pct=finite | st.just(math.nan), ca50_deg=finite | st.just(math.nan),
    status_flags=st.integers(0, 31), safety_stop_flags=st.integers(0, 3),
).flatmap(lambda values: st.one_of(
    st.just({**values, "load_request_valid": 0, "load_request_imep_bar": math.nan}),
    finite.map(lambda request: {**values, "load_request_valid": 1, "load_request_imep_bar": request})))
"""The fields of any valid cycle report, extremes included (hypothesis draws the largest doubles, zeros, ...)."""

NOT_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
INVALID_VALUES = st.one_of(   # (field, value) that makes a report invalid
    st.tuples(st.sampled_from([*signals.OUTPUT_FIELDS, *signals.ACTUATOR_FIELDS, "engine_speed_rpm"]), NOT_FINITE),
    st.tuples(st.sampled_from(["h2_energy_share_pct", "ca50_deg"]), st.sampled_from([math.inf, -math.inf])),
    st.tuples(st.just("status_flags"), st.integers(5, 31).map(lambda bit: 1 << bit)),
    st.tuples(st.just("safety_stop_flags"), st.integers(2, 31).map(lambda bit: 1 << bit)),
    st.tuples(st.just("load_request_valid"), st.integers(2, 255)),
)
REPORT_SIZE = next(t.size for t in MESSAGE_TYPES if t.cls is CycleReport)
COMMAND = ActuationCommand(cycle=2, timestamp_us=0, answers_cycle=1, mode=Mode.RL_ACTIVE,
                           **dict(zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION.tolist())))


@st.composite
def wire_input(draw) -> tuple[str, Callable[[int], bytes]]:
    """What may arrive: where it must land, and its datagram for the next new cycle number."""
    values = draw(REPORT_VALUES)

    def report(cycle: int) -> CycleReport:
        return CycleReport(cycle=cycle, timestamp_us=0, **values)

    kind = draw(st.sampled_from(["report", "invalid value", "header", "length", "role", "other side"]))
    if kind == "report":
        return "accepted", lambda cycle: encode(report(cycle))
    if kind == "invalid value":
        field, value = draw(INVALID_VALUES)
        return Reason.BAD_VALUE.value, lambda cycle: unchecked(dataclasses.replace(report(cycle), **{field: value}))
    if kind == "header":
        reason, header = draw(st.sampled_from([
            (Reason.BAD_VERSION, {"version": VERSION + 1}), (Reason.UNKNOWN_TYPE, {"code": 0}),
            (Reason.UNKNOWN_TYPE, {"code": 4}), (Reason.BAD_LENGTH, {"length": 0})]))
        return reason.value, lambda cycle: unchecked(report(cycle), **header)
    if kind == "length":
        cut_to = draw(st.integers(0, REPORT_SIZE - 1))
        return Reason.BAD_LENGTH.value, lambda cycle: encode(report(cycle))[:cut_to]
    if kind == "role":
        role = draw(st.integers(0, 255).filter(lambda r: r not in (Role.MABX, Role.HOST)))
        return Reason.BAD_VALUE.value, lambda cycle: unchecked(Heartbeat(cycle=cycle, timestamp_us=0, role=role))
    if draw(st.booleans()):   # the host's own heartbeat, echoed
        return "unexpected", lambda cycle: encode(Heartbeat(cycle=cycle, timestamp_us=0, role=Role.HOST))
    return "unexpected", lambda cycle: encode(COMMAND)   # a command: the other direction


@settings(max_examples=500, deadline=None)   # some 3,000 datagrams
@given(st.lists(wire_input(), min_size=1, max_size=25), REPORT_VALUES)
def test_every_datagram_lands_in_its_counter_and_none_breaks_the_receive_path(inputs, last_values):
    """Decode, link and the messages the bridge publishes, as bench/bench_fuzz.py runs them a million times.

    A valid report comes first (the numbering the link follows). Last come reports up to the last cycle number,
    which has no next cycle for the bench's request: a numbering far from the first, so the link takes it up at
    its ``resync_after``-th report (implausible jumps before).
    """
    config = LinkConfig(deadline_s=math.inf)

    def numbered(number: int | None = None) -> Callable[[int], bytes]:
        """A report of ``number`` (None: the next new cycle)."""
        return lambda cycle: encode(CycleReport(cycle=cycle if number is None else number, timestamp_us=0,
                                                **last_values))

    inputs.insert(0, ("accepted", numbered()))
    inputs += [("implausible_jumps", numbered(LAST_CYCLE - config.resync_after + 1 + i))
               for i in range(config.resync_after - 1)]
    inputs.append(("accepted", numbered(LAST_CYCLE)))
    link = ReceiveLink(CycleReport, Role.MABX, config, now_s=0.0)
    cycle = 0   # the next new cycle number
    for expected, datagram in inputs:
        before = link.counters.as_dict()[expected]
        message = link.receive(datagram(cycle), 0.0)
        assert link.counters.as_dict()[expected] == before + 1
        if isinstance(message, CycleReport):
            cycle += 1
            for published in cycle_messages(message, Time()):
                if published is not None:
                    serialize_message(published)   # what publishing does
    counters = link.counters.as_dict()
    assert counters["received"] == len(inputs) == (counters["accepted"] + counters["rejected"]
                                                   + counters["implausible_jumps"])
    assert (counters["resyncs"], link.newest_cycle) == (1, LAST_CYCLE)
