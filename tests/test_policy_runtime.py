"""The policy artifact and its NumPy runtime: round trip, every kind of damage refused with a message that says
what is wrong, the observation layout checked, and the export equal to SB3's deterministic predict."""

from __future__ import annotations

import json

import numpy as np
import pytest
from h2df_agent.policy import (
    SPEC_FILE,
    WEIGHTS_FILE,
    PolicyArtifactError,
    layer_keys,
    load_policy,
    policy_spec,
    save_policy,
)

NAMES = [f"observation_{i}" for i in range(16)]
PLANT = {"path": "plant", "sha256": "0" * 64}


def random_weights(sizes, seed=0):
    rng = np.random.default_rng(seed)
    weights = {}
    for i, (inputs, outputs) in enumerate(zip(sizes[:-1], sizes[1:])):
        weight_key, bias_key = layer_keys(i)
        weights[weight_key] = rng.normal(size=(outputs, inputs))
        weights[bias_key] = rng.normal(size=outputs)
    return weights


OFFSET, SCALE = np.linspace(-1, 1, 16), np.linspace(0.5, 2, 16)


@pytest.fixture
def artifact(tmp_path):
    sizes = [16, 8, 4]
    spec = policy_spec("ppo", sizes, ["tanh", "identity"], NAMES, OFFSET, SCALE, PLANT, {"seed": 3})
    return save_policy(tmp_path / "policy", random_weights(sizes), spec)


def test_round_trip_acts_as_the_network_it_was_saved_from(artifact):
    policy = load_policy(artifact)
    weights = random_weights([16, 8, 4])
    observations = np.random.default_rng(1).normal(size=(50, 16))

    hidden = np.tanh(observations @ weights["layers.0.weight"].T + weights["layers.0.bias"])
    expected = np.clip(hidden @ weights["layers.1.weight"].T + weights["layers.1.bias"], -1.0, 1.0)

    np.testing.assert_allclose(policy.act(observations), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(policy.act(observations[7]), expected[7], rtol=0, atol=1e-12)
    assert policy.spec == json.loads((artifact / SPEC_FILE).read_text())
    assert policy.algorithm == "ppo" and policy.observation_names == tuple(NAMES)


def test_actions_lie_in_the_unit_box_and_are_deterministic(artifact):
    policy = load_policy(artifact)
    observations = np.random.default_rng(2).normal(scale=100.0, size=(200, 16))
    actions = policy.act(observations)
    assert actions.shape == (200, 4) and np.all(np.abs(actions) <= 1.0)
    np.testing.assert_array_equal(policy.act(observations), actions)


@pytest.mark.parametrize("shape", [(15,), (17,), (3, 8), (2, 2, 16), ()])
def test_observation_of_the_wrong_length_is_refused(artifact, shape):
    with pytest.raises(PolicyArtifactError, match=r"reads 16 values .*observation_0"):
        load_policy(artifact).act(np.zeros(shape))


def test_other_observation_layout_or_scaling_is_refused(artifact):
    policy = load_policy(artifact)
    policy.require_layout(NAMES, OFFSET, SCALE)
    with pytest.raises(PolicyArtifactError, match="laid out as .*state augmentation"):
        policy.require_layout(NAMES[:8], OFFSET[:8], SCALE[:8])
    with pytest.raises(PolicyArtifactError, match="scales the entries with scales .*train the policy again"):
        policy.require_layout(NAMES, OFFSET, 2 * SCALE)


def edit_spec(path, edit):
    spec = json.loads((path / SPEC_FILE).read_text())
    edit(spec)
    (path / SPEC_FILE).write_text(json.dumps(spec))


def edit_weights(path, edit):
    with np.load(path / WEIGHTS_FILE) as npz:
        weights = dict(npz)
    edit(weights)
    np.savez(path / WEIGHTS_FILE, **weights)


@pytest.mark.parametrize(("damage", "message"), [
    (lambda p: (p / SPEC_FILE).unlink(), "spec.json: missing"),
    (lambda p: (p / WEIGHTS_FILE).unlink(), "weights.npz: missing"),
    (lambda p: (p / SPEC_FILE).write_text("{"), "not valid JSON"),
    (lambda p: (p / WEIGHTS_FILE).write_bytes(b"PK garbage"), "not a readable .npz"),
    (lambda p: edit_spec(p, lambda s: s.update(format="h2df-gru-plant")), "'format' is 'h2df-gru-plant'"),
    (lambda p: edit_spec(p, lambda s: s.update(version=3)), "'version' is 3; this h2df reads version 1 or 2"),
    (lambda p: edit_spec(p, lambda s: s["action"].update(mode="relative")), "'action.mode' is 'relative'"),
    (lambda p: edit_spec(p, lambda s: s.update(algorithm="sac")), "'algorithm' is 'sac'"),
    (lambda p: edit_spec(p, lambda s: s["network"].update(activations=["gelu", "identity"])), "activations"),
    (lambda p: edit_spec(p, lambda s: s["network"].update(layer_sizes=[16, 9, 4])), "'layers.0.weight' has shape"),
    (lambda p: edit_spec(p, lambda s: s["observation"]["names"].pop()), "must list 16 names"),
    (lambda p: edit_spec(p, lambda s: s["observation"].update(scale=[0.0] * 16)), "scale' must be positive"),
    (lambda p: edit_spec(p, lambda s: s["action"]["signals"][0].update(upper=0.6)), "other bounds"),
    (lambda p: edit_spec(p, lambda s: s.pop("plant")), "'plant' is None"),
    (lambda p: edit_weights(p, lambda w: w.pop("layers.1.bias")), "layers.1.bias missing"),
    (lambda p: edit_weights(p, lambda w: w.update({"layers.2.weight": np.zeros((4, 4))})), "unexpected key"),
    (lambda p: edit_weights(p, lambda w: w["layers.0.weight"].__setitem__((0, 0), np.nan)), "1 non-finite"),
    (lambda p: edit_weights(p, lambda w: w.update({"layers.1.bias": np.zeros(5)})), "'layers.1.bias' has shape"),
])
def test_damaged_artifact_is_refused_naming_the_problem(artifact, damage, message):
    damage(artifact)
    with pytest.raises(PolicyArtifactError, match=message) as error:
        load_policy(artifact)
    assert "h2df agent train" in str(error.value)


def test_missing_directory_and_overwrite(artifact, tmp_path):
    with pytest.raises(PolicyArtifactError, match="no policy artifact there"):
        load_policy(tmp_path / "nowhere")
    with np.load(artifact / WEIGHTS_FILE) as npz:
        weights = dict(npz)
    with pytest.raises(FileExistsError, match="never overwritten"):
        save_policy(artifact, weights, json.loads((artifact / SPEC_FILE).read_text()))


@pytest.mark.parametrize("augment", [True, False])
@pytest.mark.parametrize("algo", ["ppo", "td3"])
def test_export_equals_sb3_deterministic_predict(plant_dir, tmp_path, algo, augment):
    import torch
    from h2df_agent.observation import observation_scaling
    from h2df_training.agent_train import TrainConfig, make_model
    from h2df_training.env import EnvConfig, H2dfVecEnv
    from h2df_training.policy_export import actor_modules, export_policy

    env = H2dfVecEnv(4, plant_dir, EnvConfig(augment=augment))
    model = make_model(TrainConfig(algo=algo, n_envs=4), env)
    with torch.no_grad():   # weights far from the initial ones, so that tanh and the clip to [-1, 1] saturate
        for module in actor_modules(model):
            for parameter in module.parameters():
                parameter.normal_(0.0, 0.5)
    export_policy(model, tmp_path / "policy", env.observation_names, *observation_scaling(augment), PLANT, {})
    policy = load_policy(tmp_path / "policy")

    env.seed(0)
    observations = [env.reset()]
    rng = np.random.default_rng(0)
    for _ in range(200):
        observations.append(env.step(rng.uniform(-1, 1, (4, 4)))[0])
    observations = np.concatenate(observations + [rng.normal(scale=3.0, size=(100, env.observation_space.shape[0]))])
    expected = model.predict(observations.astype(np.float32), deterministic=True)[0]
    # SB3 computes in float32, the runtime in float64; with weights this large the pre-activations reach tens.
    assert np.max(np.abs(policy.act(observations) - expected)) <= 1e-4
    assert np.any(np.abs(expected) == 1.0)   # the saturated path is covered
    assert policy.observation_names == env.observation_names
