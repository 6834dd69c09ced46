"""Settings: one YAML 1.2 reader wherever a file or a value is read (``1e-4`` is a number in each), and one way from a
config dataclass to command-line options and launch arguments (h2df_common.config, h2df_common.yaml12).

The entry points that start processes (a node's parameter file, ``--set``, as the nodes report them) are in
test_rig_graph.py; the training configs' own test in test_agent_train.py."""

from __future__ import annotations

import argparse
import dataclasses

import pytest
from h2df_agent.mpc_node import read_nmpc_config
from h2df_agent.nmpc import NmpcConfig
from h2df_bringup.rig.plan import RigConfig
from h2df_common.config import (add_options, from_options, from_texts, launch_arguments, load_config, option_fields,
                               overridden)
from h2df_common.yaml12 import read_yaml
from h2df_training.agent_train import TrainConfig
from h2df_training.validation import ValidationConfig


def test_yaml_1_2_reads_exponents_as_numbers_and_yes_as_text():
    assert read_yaml("a: 1e-4\nb: 3E5\nc: yes\nd: .inf\ne: 0.5\nf: 7\n", "text") == {
        "a": 1e-4, "b": 3e5, "c": "yes", "d": float("inf"), "e": 0.5, "f": 7}
    with pytest.raises(ValueError, match="where: not valid YAML or JSON"):
        read_yaml("a: [1, 2\n", "where")


def test_the_nmpc_settings_file_reads_the_same_in_the_node_and_in_the_training_commands(tmp_path):
    path = tmp_path / "nmpc.yaml"
    path.write_text("tolerance: 1e-5\nhorizon: 4\noutput_weights: [3, 1e-3, 1e-3, 0.1]\n")
    in_node = read_nmpc_config(path)
    assert in_node == load_config(NmpcConfig(), path)   # h2df agent validate --nmpc-config
    assert in_node.tolerance == 1e-5 and in_node.horizon == 4 and in_node.output_weights == (3.0, 1e-3, 1e-3, 0.1)


@pytest.mark.parametrize("default, text, field, expected", [
    (TrainConfig(), "learning_rate: 1e-4\n", "learning_rate", 1e-4),
    (ValidationConfig(), "n_cycles: 300\n", "n_cycles", 300),
])
def test_training_configs_read_yaml_1_2(default, text, field, expected, tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text(text)
    value = getattr(load_config(default, path), field)
    assert value == expected and type(value) is type(expected)


@dataclasses.dataclass(frozen=True)
class Settings:
    rate: float = 0.5
    steps: int = 3
    verbose: bool = False


def test_overrides_take_an_int_for_a_float_and_refuse_what_does_not_fit():
    changed = overridden(Settings(), {"rate": 1, "steps": 4}, "here")
    assert changed == Settings(rate=1.0, steps=4) and isinstance(changed.rate, float)
    with pytest.raises(ValueError, match="here: unknown setting\\(s\\) rat; known: rate, steps, verbose"):
        overridden(Settings(), {"rat": 1}, "here")
    with pytest.raises(ValueError, match="here: verbose must be true or false, got 'yes'"):
        overridden(Settings(), {"verbose": "yes"}, "here")


def rig_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    add_options(parser, option_fields(RigConfig))
    return parser


def test_rig_options_come_from_the_config_fields():
    parsed = rig_parser().parse_args(["--plant", "mabx", "--agents", "ppo", "mpc", "--bag", "runs/a/bag",
                                      "--set", "selector.deadline_s=1", "--set", "agent_ppo.fault=nan",
                                      "--cycles", "20"])
    assert from_options(RigConfig, parsed) == RigConfig(
        plant="mabx", agents=("ppo", "mpc"), replay_bag="runs/a/bag", cycles=20,
        overrides=("selector.deadline_s=1", "agent_ppo.fault=nan"))
    assert from_options(RigConfig, rig_parser().parse_args([])) == RigConfig()
    assert from_options(RigConfig, rig_parser().parse_args(["--live", "--namespace", "/rig1"])) == RigConfig(
        live=True, namespace="/rig1")
    assert from_options(RigConfig, rig_parser().parse_args(["--no-live"])).live is False
    with pytest.raises(SystemExit):
        rig_parser().parse_args(["--plant", "hil"])


def test_rig_launch_arguments_come_from_the_same_fields():
    arguments = launch_arguments(RigConfig)
    assert {"plant", "clock", "cycles", "agents", "bag", "set"} <= set(arguments)
    assert from_texts(RigConfig, {}) == RigConfig()
    assert from_texts(RigConfig, {"cycles": "5000", "agents": "ppo td3 mpc", "set": "selector.deadline_s=1e-2"}) == \
        RigConfig(cycles=5000, agents=("ppo", "td3", "mpc"), overrides=("selector.deadline_s=1e-2",))
    assert all(description for _, description in arguments.values())
    assert arguments["live"][0] == "false" and from_texts(RigConfig, {"live": "true"}).live is True
    with pytest.raises(ValueError, match="live:='yes': give true or false, e.g. live:=true"):
        from_texts(RigConfig, {"live": "yes"})


@pytest.mark.parametrize("text", ["abc", "1.5", "true", ""])
def test_a_launch_argument_of_the_wrong_type_is_named(text):
    with pytest.raises(ValueError, match=f"cycles:='{text}': give a whole number, e.g. cycles:=0"):
        from_texts(RigConfig, {"cycles": text})
