"""H2DF-v0 and its VecEnv: Gymnasium's checker, the layout, episodes, seeding, batching, the plant cores."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from h2df_agent.observation import observation_names
from h2df_agent.reference import ReferenceConfig
from h2df_agent.shield import NON_FINITE
from h2df_common import signals
from h2df_plant.gru import GruPlant, load_plant
from h2df_plant.plant_core import GruPlantSimulation
from h2df_plant.virtual_engine import VirtualEngineParams

from h2df_training.env import ENV_ID, H2dfEnv, H2dfVecEnv
from h2df_training.plant_cores import GruPlantCore, MultiPlantCore

SHORT = 30
"""Cycles per episode where a test needs several episodes."""


@pytest.fixture(scope="module")
def plant(plant_dir) -> GruPlant:
    return load_plant(plant_dir)


def run(env, seed, actions):
    """Observations, rewards and infos of an episode start and ``actions``."""
    observation, info = env.reset(seed=seed)
    observations, rewards, infos = [observation], [], [info]
    for action in actions:
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        rewards.append(reward)
        infos.append(info)
    return np.array(observations), np.array(rewards), infos


@pytest.mark.parametrize("augment", [True, False])
def test_gymnasium_checker_passes(plant_dir, augment):
    env = gymnasium.make(ENV_ID, plant=str(plant_dir), augment=augment)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Documented: the measured entries have no bound (only the GRU's hidden states do).
        warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum) value is")
        check_env(env.unwrapped)


@pytest.mark.parametrize(("augment", "layout", "size"), [(True, "rate_aware", 21), (False, "rate_aware", 13),
                                                     (True, "paper", 16), (False, "paper", 8)])
def test_observation_layout(plant, augment, layout, size):
    env = H2dfEnv(plant, augment=augment, observation=layout)
    assert env.observation_space.shape == (size,) and env.observation_space.dtype == np.float32
    assert env.observation_names == observation_names(augment, layout=layout)
    assert env.action_space.shape == (4,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    observation, _ = env.reset(seed=0)
    assert observation.shape == (size,) and observation.dtype == np.float32


def test_an_episode_is_625_cycles_ending_by_truncation(plant):
    env = H2dfEnv(plant)
    env.reset(seed=1)
    action = np.zeros(4, dtype=np.float32)
    for cycle in range(1, 626):
        _, _, terminated, truncated, info = env.step(action)
        assert not terminated and truncated == (cycle == 625)
        assert info["cycle"] == cycle


def test_same_seed_same_episode_other_seed_other_reference(plant):
    actions = np.random.default_rng(0).uniform(-1, 1, size=(40, 4)).astype(np.float32)
    first = run(H2dfEnv(plant), 5, actions)
    second = run(H2dfEnv(plant), 5, actions)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    other = run(H2dfEnv(plant), 6, actions)
    assert first[2][1]["reference_bar"] != other[2][1]["reference_bar"]


def test_info_reports_each_reward_term_the_applied_actuation_and_the_true_outputs(plant):
    env = H2dfEnv(plant, noise_std=(0.0, 0.0, 0.0, 0.0))
    env.reset(seed=2)
    previous = np.array(signals.BASE_CALIBRATION)
    for action in np.random.default_rng(2).uniform(-1, 1, size=(20, 4)):
        _, reward, _, _, info = env.step(action)
        terms = info["reward_terms"]
        assert reward == pytest.approx(sum(v for k, v in terms.items() if k != "total")) == terms["total"]
        applied = info["applied"]
        assert np.all(applied >= signals.ACTUATOR_LOWER) and np.all(applied <= signals.ACTUATOR_UPPER)
        assert np.all(np.abs(applied - previous) <= signals.ACTUATOR_MAX_STEP * (1 + 1e-9))
        np.testing.assert_array_equal(info["measured"], info["outputs"])     # no noise asked for
        reference = ReferenceConfig()
        assert reference.imep_min_bar <= info["reference_bar"] <= reference.imep_max_bar
        previous = applied


def test_a_given_load_reference_replaces_the_drawn_one(plant):
    batch = H2dfVecEnv(2, plant, episode_cycles=SHORT).batch
    reference = np.linspace(5.0, 8.0, 2 * (SHORT + 1)).reshape(2, SHORT + 1)
    batch.reset([np.random.default_rng(i) for i in range(2)], reference=reference)
    np.testing.assert_array_equal(batch.reference, reference)
    with pytest.raises(ValueError, match=r"load reference must be \(2, 31\) finite values"):
        batch.reset([np.random.default_rng(i) for i in range(2)], reference=reference[:, :-1])


def test_the_agent_sees_noise_of_the_configured_size(plant):
    sigma = np.array([0.1, 20.0, 0.02, 0.5])
    env = H2dfEnv(plant, noise_std=tuple(sigma))
    _, _, infos = run(env, 3, np.zeros((625, 4), dtype=np.float32))
    noise = np.array([i["measured"] - i["outputs"] for i in infos])
    np.testing.assert_allclose(noise.std(axis=0), sigma, rtol=0.15)


def test_a_non_finite_action_holds_the_last_actuation(plant):
    env = H2dfEnv(plant)
    env.reset(seed=4)
    _, _, _, _, info = env.step(np.array([0.0, np.nan, 0.0, 0.0], dtype=np.float32))
    np.testing.assert_array_equal(info["applied"], signals.BASE_CALIBRATION)
    assert info["shield_flags"] == NON_FINITE


def test_increments_step_from_the_applied_actuation_and_absolute_actions_span_the_bounds(plant):
    increments = H2dfEnv(plant, action="increment")
    increments.reset(seed=0)
    held = increments.step(np.zeros(4, dtype=np.float32))[4]
    np.testing.assert_array_equal(held["applied"], signals.BASE_CALIBRATION)
    assert held["reward_terms"]["change"] == 0.0
    stepped = increments.step(np.array([1.0, -1.0, 0.5, 1.0], dtype=np.float32))[4]
    np.testing.assert_allclose(stepped["applied"] - held["applied"],
                               [1.0, -1.0, 0.5, 1.0] * signals.ACTUATOR_MAX_STEP, rtol=1e-12)
    assert stepped["shield_flags"] == 0          # an increment within [-1, 1] never needs the rate limit
    absolute = H2dfEnv(plant, action="absolute")
    absolute.reset(seed=0)
    info = absolute.step(np.ones(4, dtype=np.float32))[4]
    np.testing.assert_allclose(info["applied"], signals.BASE_CALIBRATION + signals.ACTUATOR_MAX_STEP, rtol=1e-12)


def test_the_gru_plant_varies_from_cycle_to_cycle_and_feeds_the_varied_imep_back(plant):
    quiet = H2dfEnv(plant, noise_std=(0.0, 0.0, 0.0, 0.0), variability_rel=(0.0, 0.0, 0.0, 0.0))
    varied = H2dfEnv(plant, noise_std=(0.0, 0.0, 0.0, 0.0), variability_rel=(0.03, 0.1, 0.2, 0.2),
                     variability_autocorrelation=(0.5, 0.5, 0.5, 0.5))
    quiet.reset(seed=1)
    varied.reset(seed=1)
    hold = np.zeros(4, dtype=np.float32)
    ratio = np.array([varied.step(hold)[4]["outputs"] / quiet.step(hold)[4]["outputs"] for _ in range(600)])
    assert np.all(ratio > 0.0)
    # IMEP's factor mixes with its own feedback through the GRU; the others are the factor itself.
    np.testing.assert_allclose(np.log(ratio[:, 1:]).std(axis=0), [0.1, 0.2, 0.2], rtol=0.2)
    assert 0.01 < np.log(ratio[:, 0]).std() < 0.1
    lag_one = np.corrcoef(np.log(ratio[:-1, 1]), np.log(ratio[1:, 1]))[0, 1]
    assert 0.35 < lag_one < 0.65


def test_several_plant_models_share_the_engines_in_turn(plant, plant_dir):
    vec = H2dfVecEnv(4, [plant, load_plant(plant_dir)], episode_cycles=SHORT, variability_rel=(0.0,) * 4)
    core = vec.batch.core
    assert isinstance(core, MultiPlantCore) and [c.n for c in core.cores] == [2, 2]
    assert vec.batch.observer.plant is plant
    single = H2dfVecEnv(4, plant, episode_cycles=SHORT, variability_rel=(0.0,) * 4)
    for env in (vec, single):
        env.seed(3)
        env.reset()
    actions = np.random.default_rng(4).uniform(-1, 1, (5, 4, 4)).astype(np.float32)
    for action in actions:   # the same model twice: the engines run as on one plant
        np.testing.assert_allclose(vec.step(action)[0], single.step(action)[0], rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="2 plant models need at least as many engines, got 1"):
        H2dfVecEnv(1, [plant, plant])


def test_the_gru_core_steps_the_plant_as_the_plant_node_does(plant):
    env = H2dfEnv(plant, noise_std=(0.0, 0.0, 0.0, 0.0), variability_rel=(0.0, 0.0, 0.0, 0.0), action="absolute")
    env.reset(seed=0)
    node = GruPlantSimulation(plant, initial_actuation=signals.BASE_CALIBRATION)
    for action in np.random.default_rng(5).uniform(-1, 1, size=(30, 4)):
        _, _, _, _, info = env.step(action)
        record = node.advance(info["applied"])
        np.testing.assert_allclose(info["outputs"], record.outputs, rtol=1e-12)


def test_the_observer_stepped_with_the_plant_equals_the_observer_alone(plant, plant_dir):
    """On the GRU plant the observer runs in the plant's batched call; with another model object it runs alone."""
    actions = np.random.default_rng(6).uniform(-1, 1, size=(50, 4)).astype(np.float32)
    stacked = H2dfEnv(plant)
    alone = H2dfEnv(GruPlantCore(plant, 1), observer=load_plant(plant_dir))
    assert stacked.batch.stacked and not alone.batch.stacked
    np.testing.assert_allclose(run(stacked, 8, actions)[0], run(alone, 8, actions)[0], rtol=1e-6, atol=1e-7)


def test_vec_env_equals_single_envs_with_the_same_seeds_and_actions(plant):
    n, seed, steps = 3, 11, 2 * SHORT + 7
    vec = H2dfVecEnv(n, plant, episode_cycles=SHORT)
    singles = [H2dfEnv(plant, episode_cycles=SHORT) for _ in range(n)]
    actions = np.random.default_rng(9).uniform(-1, 1, size=(steps, n, 4)).astype(np.float32)
    vec.seed(seed)
    observations = vec.reset()
    for i, env in enumerate(singles):
        np.testing.assert_allclose(observations[i], env.reset(seed=seed + i)[0], rtol=1e-6, atol=1e-9)
    episode_returns = np.zeros(n)
    for k in range(steps):
        observations, rewards, dones, infos = vec.step(actions[k])
        for i, env in enumerate(singles):
            observation, reward, _, truncated, _ = env.step(actions[k, i])
            episode_returns[i] += reward
            assert dones[i] == truncated
            np.testing.assert_allclose(rewards[i], reward, rtol=1e-5)
            if truncated:
                np.testing.assert_allclose(infos[i]["terminal_observation"], observation, rtol=1e-6, atol=1e-9)
                assert infos[i]["TimeLimit.truncated"]
                assert infos[i]["episode_reward_terms"]["total"] == pytest.approx(episode_returns[i])
                episode_returns[i] = 0.0
                observation, _ = env.reset()
            np.testing.assert_allclose(observations[i], observation, rtol=1e-6, atol=1e-9)


def test_stable_baselines3_trains_on_the_vec_env(plant, tmp_path, monkeypatch):
    from stable_baselines3 import PPO

    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path))   # SB3's own logger makes a folder there, not in the system's
    vec = H2dfVecEnv(2, plant, episode_cycles=SHORT)
    model = PPO("MlpPolicy", vec, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=64)
    assert model.num_timesteps == 64


def test_the_virtual_engine_runs_the_env_with_the_gru_as_observer(plant):
    env = gymnasium.make(ENV_ID, plant=VirtualEngineParams(), observer=plant, episode_cycles=SHORT)
    observation, _ = env.reset(seed=0)
    assert observation.shape == (21,)
    truncated = False
    while not truncated:
        observation, reward, _, truncated, info = env.step(env.action_space.sample())
        assert np.isfinite(reward) and np.all(np.isfinite(observation))
    assert 0.0 < info["h2_energy_share_pct"] < 100.0
    vec = H2dfVecEnv(4, VirtualEngineParams(), observer=plant, episode_cycles=SHORT)
    vec.seed(0)
    vec.reset()
    observations, rewards, _, _ = vec.step(np.zeros((4, 4), dtype=np.float32))
    assert observations.shape == (4, 21) and np.all(np.isfinite(rewards))


def test_not_augmented_on_the_virtual_engine_needs_no_gru():
    env = H2dfEnv(VirtualEngineParams(), augment=False, episode_cycles=SHORT)
    assert env.reset(seed=0)[0].shape == (13,)


@pytest.mark.parametrize(("options", "error", "message"), [
    ({"episode_lenght": 10}, TypeError, "unknown H2DF-v0 option.*episode_lenght.*valid: .*episode_cycles"),
    ({"noise_std": (0.1, 0.1)}, ValueError, "noise_std needs 4 finite values"),
    ({"start_actuation": (1.0, 1050.0, -2.0, 3.2)}, ValueError, "start_actuation .* outside the actuator bounds"),
    ({"action": "relative"}, ValueError, "action is 'relative'; choose one of absolute, increment"),
    ({"observation": "full"}, ValueError, "observation layout 'full' is not one of paper, rate_aware"),
    ({"variability_autocorrelation": (1.0, 0.5, 0.5, 0.5)}, ValueError, "must lie in"),
])
def test_bad_options_are_refused(plant, options, error, message):
    with pytest.raises(error, match=message):
        H2dfEnv(plant, **options)


def test_a_missing_plant_artifact_says_what_to_do(tmp_path):
    with pytest.raises(ValueError, match="no plant artifact there"):
        H2dfEnv(str(tmp_path / "missing"))
