"""``h2df agent train`` and ``h2df agent curves``: a short real PPO run learns (beats random actions and its own
untrained start on fixed episodes), every run directory is complete, the stops work, and curves group runs."""

from __future__ import annotations

import csv
import importlib.util
import json
import re
import tempfile

import numpy as np
import pytest
from h2df_agent.policy import load_policy, plant_sha256, policy_layout
from h2df_agent.reference import ReferenceConfig
from h2df_common import signals
from h2df_common.bag import read_messages

from h2df_training import cli
from h2df_training.agent_train import LEARNING_CURVE_TOPIC, PpoConfig, TrainConfig, Td3Config, train_agent
from h2df_training.env import EnvConfig, H2dfBatch
from h2df_training.plant_cores import make_plant_core
from h2df_training.rollout import run_closed_loop

SMALL = {"n_envs": 16, "eval_episodes": 2}
"""The smallest setting that learns reliably: 16 engines, 2 evaluation episodes."""


@pytest.fixture(scope="module")
def ppo_run(plant_dir, tmp_path_factory):
    """8,192 steps of PPO (8 updates of 1,024 transitions), evaluated at 0, 4,096 and 8,192 steps."""
    run_dir = tmp_path_factory.mktemp("runs") / "ppo"
    config = TrainConfig(algo="ppo", seed=0, timesteps=8192, eval_every=4096, ppo=PpoConfig(n_steps=64),
                         training_plants=(str(plant_dir),), **SMALL)
    return run_dir, train_agent(plant_dir, config, run_dir)


@pytest.mark.slow
def test_short_ppo_run_beats_random_actions_and_its_untrained_start(ppo_run):
    run_dir, metrics = ppo_run
    curve = json.loads((run_dir / "learning_curve.json").read_text())
    returns = [p["mean_return"] for p in curve["points"]]
    assert [p["env_steps"] for p in curve["points"]] == [0, 4096, 8192]
    assert returns[-1] > curve["random_policy"]["mean_return"]
    assert returns[-1] > returns[0]
    assert metrics["final_evaluation"]["mean_return"] == returns[-1]
    assert metrics["selected_evaluation"]["mean_return"] == max(returns)


@pytest.mark.slow
def test_run_directory_has_policy_curve_bag_and_config(ppo_run, plant_dir):
    run_dir, metrics = ppo_run
    for name in ("learning_curve.png", "sb3_model.zip", "best_model.zip", "metrics.json"):
        assert (run_dir / name).is_file()
    with (run_dir / "sb3_progress.csv").open() as progress:   # SB3's statistics, a row per rollout of PPO
        rows = list(csv.DictReader(progress))
    assert [int(row["time/iterations"]) for row in rows] == list(range(1, 9))
    # A row has the losses of the update before it (SB3 writes a row before it trains on the rollout).
    assert all(np.isfinite(float(row["train/value_loss"])) for row in rows[1:])
    config = json.loads((run_dir / "config.json").read_text())
    assert config["algo"] == "ppo" and config["learning_rate"] == 1e-4 and config["plant"] == str(plant_dir)

    policy = load_policy(run_dir / "policy")
    assert policy.algorithm == "ppo" and len(policy.observation_names) == 21
    assert policy.action_mode == "increment" and policy_layout(policy) == "rate_aware"
    assert config["training_plant_sha256"] == [plant_sha256(plant_dir)] * 2
    assert policy.spec["provenance"]["seed"] == 0 and policy.spec["provenance"]["config"]["timesteps"] == 8192
    # The exported NumPy policy scores on the evaluation episodes what SB3's predict scored with that model.
    assert metrics["numpy_policy_evaluation"]["mean_return"] == pytest.approx(
        metrics["selected_evaluation"]["mean_return"], abs=1e-3)

    curve_messages = [m for _, _, m in read_messages(run_dir / "bag", [LEARNING_CURVE_TOPIC])]
    assert len(curve_messages) == 3
    values = {kv.key: kv.value for kv in curve_messages[-1].status[0].values}
    assert int(values["env_steps"]) == 8192
    assert float(values["mean_return"]) == pytest.approx(metrics["final_evaluation"]["mean_return"])
    cycles = [m.cycle for _, _, m in read_messages(run_dir / "bag", ["/h2df/engine_cycle"])]
    assert cycles == list(range(2 * 626))   # two evaluation episodes of 625 cycles after their settled start


@pytest.mark.slow
def test_a_short_run_holds_a_constant_request_with_less_actuator_travel_than_random_actions(ppo_run, plant_dir):
    run_dir, _ = ppo_run
    policy = load_policy(run_dir / "policy")
    config = EnvConfig(episode_cycles=300, reference=ReferenceConfig(imep_min_bar=6.0, imep_max_bar=6.0))
    core, observer = make_plant_core(plant_dir, 1, augment=True)
    batch = H2dfBatch(core, config, observer)
    rng = np.random.default_rng(0)
    random = run_closed_loop(lambda o: rng.uniform(-1.0, 1.0, (len(o), 4)), batch, [np.random.default_rng(1)])
    trained = run_closed_loop(policy.act, batch, [np.random.default_rng(1)])

    def travel(rollout):   # mean change per cycle of every actuator, in units of its rate limit
        applied = np.concatenate([rollout.start_applied[:, None], rollout.applied], axis=1)[0]
        return float((np.abs(np.diff(applied, axis=0)) / signals.ACTUATOR_MAX_STEP).mean())

    assert np.all(trained.reference == 6.0)
    assert travel(trained) < 0.5 * travel(random)


@pytest.mark.slow
def test_td3_run_stops_at_the_mean_return_threshold_and_leaves_nothing_outside_its_run_directory(
        plant_dir, tmp_path, monkeypatch):
    system_temp = tmp_path / "system_temp"
    system_temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(system_temp))   # what tempfile.gettempdir() answers
    config = TrainConfig(algo="td3", timesteps=100_000, eval_every=1024, stop_mean_return=-1e9,
                         td3=Td3Config(learning_starts=512, gradient_steps=1), **SMALL)
    metrics = train_agent(plant_dir, config, tmp_path / "td3")
    assert metrics["env_steps"] < 2048 and metrics["stopped_because"].startswith("mean return")
    assert list(system_temp.iterdir()) == []
    assert load_policy(tmp_path / "td3" / "policy").spec["network"]["activations"] == ["relu", "relu", "tanh"]


@pytest.mark.slow
def test_curves_groups_runs_by_algorithm_and_augmentation(ppo_run, tmp_path):
    run_dir, _ = ppo_run
    figure = tmp_path / "curves.png"
    assert cli.main(["agent", "curves", str(run_dir), str(run_dir), "--out", str(figure)]) == 0
    summary = json.loads(figure.with_suffix(".json").read_text())
    label = "PPO rate_aware observation, increment actions, with augmentation"
    assert list(summary) == [label]
    group = summary[label]
    assert group["seeds"] == [0, 0] and group["env_steps"] == [0, 4096, 8192]
    np.testing.assert_allclose(group["mean_return"], group["min_return"])
    assert figure.stat().st_size > 0


@pytest.mark.parametrize(("arguments", "message"), [
    (["--config", "nowhere.yaml"], "config file nowhere.yaml does not exist"),
    (["--timesteps", "0"], "timesteps must be at least 1"),
])
def test_bad_settings_are_refused_before_training(plant_dir, tmp_path, capsys, arguments, message):
    status = cli.main(["agent", "train", "--algo", "ppo", "--plant", str(plant_dir), "--out",
                       str(tmp_path / "run"), *arguments])
    assert status == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(("text", "message"), [
    ("ppo: {n_steps: -1}\n", r"ppo: n_steps must be at least 1 \(a whole number\), got -1"),
    ("ppo: {batch_size: 1}\n", r"ppo: batch_size must be at least 2"),
    ("ppo: {n_epochs: 2.5}\n", r"ppo: n_epochs must be at least 1 \(a whole number\), got 2\.5"),
    ("td3: {tau: 0.0}\n", r"td3: tau must be a number in \(0, 1\], got 0\.0"),   # checked whichever algorithm runs
    ("learning_rate: .nan\n", r"learning_rate must be a finite number above 0, got nan"),
    ("learning_rate: nan\n", r"learning_rate must be a finite number above 0, got 'nan'"),   # YAML: a string
    ("gamma: 1.5\n", r"gamma must be a number in \(0, 1\], got 1\.5"),
    ("seed: -1\n", r"seed must be at least 0 \(a whole number\), got -1"),
    ("net_arch: [64, 0]\n", r"net_arch must be a list of layer sizes, each at least 1, got \[64, 0\]"),
    ("env: {augment: maybe}\n", r"env: augment must be true or false, got 'maybe'"),
    ("env: {augment: 1}\n", r"env: augment must be true or false, got 1"),
])
def test_a_bad_config_value_is_named_and_leaves_no_run_dir(text, message, plant_dir, tmp_path, capsys):
    config = tmp_path / "config.yaml"
    config.write_text(text)
    status = cli.main(["agent", "train", "--algo", "ppo", "--plant", str(plant_dir), "--config", str(config),
                       "--timesteps", "64", "--out", str(tmp_path / "run")])
    error = capsys.readouterr().err
    assert status == 2 and re.search(f"config.yaml: {message}", error), error
    assert not (tmp_path / "run").exists()


def test_seed_on_the_command_line_is_checked_too(plant_dir, tmp_path, capsys):
    status = cli.main(["agent", "train", "--algo", "ppo", "--plant", str(plant_dir), "--seed", "-1",
                       "--out", str(tmp_path / "run")])
    assert status == 2 and "command line: seed must be at least 0" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_unknown_config_key_is_named(plant_dir, tmp_path, capsys):
    config = tmp_path / "config.yaml"
    config.write_text("ppo:\n  n_epoch: 3\n")
    status = cli.main(["agent", "train", "--algo", "ppo", "--plant", str(plant_dir), "--config", str(config),
                       "--out", str(tmp_path / "run")])
    assert status == 2 and "unknown setting(s) n_epoch" in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is not None, reason="tensorboard is installed")
def test_tensorboard_without_the_package_says_what_to_do(plant_dir, tmp_path, capsys):
    status = cli.main(["agent", "train", "--algo", "ppo", "--plant", str(plant_dir), "--tensorboard",
                       "--out", str(tmp_path / "run")])
    assert status == 2 and "pip install tensorboard" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_config_numbers_read_as_yaml_1_2_and_json_write_them(tmp_path):
    """A learning rate written 1e-4 is a number (PyYAML alone would read a string), ints stay ints."""
    from h2df_training.agent_train import TrainConfig
    from h2df_training.config import load_config

    config = tmp_path / "config.yaml"
    config.write_text("learning_rate: 3e-4\nppo: {n_steps: 256}\n")
    loaded = load_config(TrainConfig(), config)
    assert loaded.learning_rate == 3e-4 and loaded.ppo.n_steps == 256 and isinstance(loaded.ppo.n_steps, int)
