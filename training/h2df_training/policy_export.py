"""Export of trained Stable-Baselines3 actors to the h2df policy artifact (``h2df_agent.policy``).

What is exported is what SB3's deterministic ``predict`` evaluates:

- PPO (``MlpPolicy``): ``mlp_extractor.policy_net`` followed by ``action_net``,
  whose output is the mean of the Gaussian; ``predict`` clips it to the action
  space ``[-1, 1]^4``, as the NumPy runtime does.
- TD3 (``MlpPolicy``): ``actor.mu``, linear layers with ReLU and a final tanh.

The observation is the builder's, scaled there (h2df trains without
``VecNormalize``), so the actor reads it as it comes; the spec records the
builder's scaling for the agent to check. The log standard deviation of PPO
and the critics are not exported: deployment is deterministic.
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence

import numpy as np
from h2df_agent.policy import layer_keys, policy_spec, save_policy
from h2df_agent.shield import ABSOLUTE
from stable_baselines3 import PPO, TD3
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

_ACTIVATION_NAMES = {nn.Tanh: "tanh", nn.ReLU: "relu"}
"""torch activation -> its name in the policy spec (one of ``h2df_agent.policy.ACTIVATIONS``)."""


def actor_modules(model: PPO | TD3) -> list[nn.Module]:
    """The torch modules, in order, that map a (flattened) observation to the deterministic action."""
    if isinstance(model, PPO):
        policy = model.policy
        if not isinstance(policy.pi_features_extractor, FlattenExtractor):
            raise ValueError("only PPO with MlpPolicy (a FlattenExtractor) can be exported")
        return [*policy.mlp_extractor.policy_net, policy.action_net]
    if isinstance(model, TD3):
        if not isinstance(model.policy.actor.features_extractor, FlattenExtractor):
            raise ValueError("only TD3 with MlpPolicy (a FlattenExtractor) can be exported")
        return list(model.policy.actor.mu)
    raise ValueError(f"cannot export a {type(model).__name__}; h2df exports PPO and TD3")


def actor_layers(model: PPO | TD3) -> tuple[list[int], list[str], dict[str, np.ndarray]]:
    """``(layer_sizes, activations, weights)`` of the model's deterministic actor, in the artifact's terms."""
    sizes, activations, weights = [], [], {}
    for module in actor_modules(model):
        if isinstance(module, nn.Linear):
            weight_key, bias_key = layer_keys(len(activations))
            weights[weight_key] = module.weight.detach().cpu().numpy().astype(np.float64)
            weights[bias_key] = module.bias.detach().cpu().numpy().astype(np.float64)
            if not sizes:
                sizes.append(module.in_features)
            sizes.append(module.out_features)
            activations.append("identity")
        elif type(module) in _ACTIVATION_NAMES and activations and activations[-1] == "identity":
            activations[-1] = _ACTIVATION_NAMES[type(module)]
        else:
            raise ValueError(f"cannot export the actor module {module!r}: expected Linear layers, each followed "
                             f"by at most one of {', '.join(m.__name__ for m in _ACTIVATION_NAMES)}")
    return sizes, activations, weights


def export_policy(model: PPO | TD3, path: str | pathlib.Path, observation_names: Sequence[str],
                  observation_offset, observation_scale, plant: Mapping, provenance: Mapping,
                  metrics: Mapping | None = None, action_mode: str = ABSOLUTE) -> pathlib.Path:
    """Write the deterministic actor of ``model`` as a policy artifact at ``path`` (must not exist); return it.

    ``observation_names``, ``observation_offset`` and ``observation_scale``
    are the observation builder's layout and scaling; ``plant``,
    ``provenance`` and ``action_mode`` as for :func:`h2df_agent.policy.policy_spec`.
    """
    space = model.action_space
    if space.shape != (4,) or not (np.all(space.low == -1.0) and np.all(space.high == 1.0)):
        raise ValueError(f"the model's action space is {space}; h2df policies act in [-1, 1]^4")
    sizes, activations, weights = actor_layers(model)
    if sizes[0] != len(observation_names):
        raise ValueError(f"the actor reads {sizes[0]} observations, but the layout names {len(observation_names)}")
    spec = policy_spec(model.__class__.__name__.lower(), sizes, activations, observation_names, observation_offset,
                       observation_scale, plant, provenance, metrics, action_mode)
    return save_policy(path, weights, spec)
