"""The policy artifact and its NumPy runtime: a trained actor evaluated without torch or Stable-Baselines3.

An artifact is a directory with ``weights.npz`` (one weight matrix and bias
per layer: ``layers.0.weight`` (out, in), ``layers.0.bias`` (out,), ...) and
``spec.json``::

    format, version      "h2df-policy", 2 (version 1, without an action mode, is read as mode "absolute")
    algorithm            "ppo" or "td3"
    network              layer_sizes [n_obs, ..., 4], activations per layer ("tanh", "relu", "identity")
    observation          names (the observation builder's layout, in order) and the builder's scaling
                         (offset, scale: observation = (raw - offset) / scale, as
                         ``h2df_agent.observation.observation_scaling`` gives it)
    action               the four actuators with name, unit, lower, upper, the action mode
                         (``h2df_agent.shield.ACTION_MODES``) and its mapping in words
    plant                the GRU plant artifact it was trained on (and whose model is its state observer):
                         path, sha256 (see :func:`plant_sha256`)
    provenance           config, seed, git revision, creation time (``h2df_common.artifact.provenance``)
    metrics              any summary of training and validation

The action is deterministic, for an observation x as the builder makes it::

    x = activation_i(W_i x + b_i) for each layer i
    action = x clipped to [-1, 1]

which is SB3's deterministic ``predict`` for both algorithms: PPO's Gaussian
mean clipped to the action space (its last activation is the identity), and
TD3's actor (its last activation is tanh, so the clip changes nothing). The
action in ``[-1, 1]^4`` becomes an actuation by the spec's action mode
(``h2df_agent.shield.to_actuation``): ``absolute``, onto the actuator bounds as
``lower + (action + 1) / 2 * (upper - lower)``, or ``increment``, a step of at
most the rate limit from the last applied actuation; the spec records the
bounds it was trained with, and loading refuses a policy whose bounds differ
from ``h2df_common.signals`` (its actions would mean other actuations). The
observation's scaling is recorded, not applied: the builder applies it, and
:meth:`Policy.require_layout` refuses a builder whose layout or scaling differ.

:func:`load_policy` checks all of it and raises :class:`PolicyArtifactError`
naming the file, the key, what is wrong and what to do.
"""

from __future__ import annotations

import hashlib
import math
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np
from h2df_common.artifact import (SPEC_FILE, WEIGHTS_FILE, check_spec_header, check_weights, read_artifact,
                                 write_artifact)
from h2df_plant.gru import DEFAULT_PLANT_DIR, GruPlant, load_plant
from h2df_common.signals import ACTUATORS

from h2df_agent.observation import layout_of
from h2df_agent.shield import ABSOLUTE, ACTION_MODES, INCREMENT

FORMAT = "h2df-policy"
"""The ``format`` field of every policy spec."""
FORMAT_VERSION = 2
"""The spec version this module writes."""
READ_VERSIONS = (1, 2)
"""The spec versions this module reads (1: before action modes, always ``absolute``)."""
ALGORITHMS = ("ppo", "td3")
ACTIVATIONS = ("tanh", "relu", "identity")
ACTION_MAPPINGS = {ABSOLUTE: "actuation = lower + (action + 1) / 2 * (upper - lower), action in [-1, 1]",
                   INCREMENT: "actuation = last applied actuation + step * max_step, action in [-1, 1], step the "
                              "action through each actuator's dead zone d (0 where |action| <= d, else "
                              "sign(action) * (|action| - d) / (1 - d)), d = h2df_agent.shield.INCREMENT_DEAD_ZONE"}

REMEDY = "re-export the policy with `h2df agent train` (it writes RUN_DIR/policy/)"

_APPLY = {"tanh": np.tanh, "relu": lambda x, out: np.maximum(x, 0.0, out=out), "identity": None}


class PolicyArtifactError(ValueError):
    """A policy artifact or observation that cannot be used; the message says what is wrong and what to do."""


def action_signals() -> list[dict]:
    """The action entries of a spec: each actuator's name, unit and bounds, in signal order."""
    return [{"name": a.name, "unit": a.unit, "lower": a.lower, "upper": a.upper} for a in ACTUATORS]


def plant_sha256(plant_dir: str | pathlib.Path) -> str:
    """SHA-256 of a GRU plant artifact: of its ``spec.json`` bytes followed by its ``weights.npz`` bytes.

    Two artifacts with equal files have the same hash wherever they lie, so an
    agent can check that its GRU observer is the plant the policy was trained on.
    """
    plant_dir = pathlib.Path(plant_dir)
    digest = hashlib.sha256()
    for name in (SPEC_FILE, WEIGHTS_FILE):
        digest.update((plant_dir / name).read_bytes())
    return digest.hexdigest()


def layer_keys(index: int) -> tuple[str, str]:
    """The ``weights.npz`` keys of layer ``index``: its weight matrix and its bias."""
    return f"layers.{index}.weight", f"layers.{index}.bias"


def policy_spec(algorithm: str, layer_sizes: Sequence[int], activations: Sequence[str],
                observation_names: Sequence[str], observation_offset, observation_scale, plant: Mapping,
                provenance: Mapping, metrics: Mapping | None = None, action_mode: str = ABSOLUTE) -> dict:
    """A policy spec (see the module docstring).

    ``observation_offset`` and ``observation_scale`` are the builder's
    scaling of each entry; ``plant`` is ``{"path": ..., "sha256": ...}`` of
    the plant artifact trained on; ``provenance`` comes from
    ``h2df_common.artifact.provenance``.
    """
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "algorithm": algorithm,
        "network": {"layer_sizes": [int(s) for s in layer_sizes], "activations": list(activations)},
        "observation": {"names": list(observation_names),
                        "offset": np.asarray(observation_offset, float).tolist(),
                        "scale": np.asarray(observation_scale, float).tolist()},
        "action": {"signals": action_signals(), "mode": action_mode, "mapping": ACTION_MAPPINGS[action_mode]},
        "plant": dict(plant),
        "provenance": dict(provenance),
        "metrics": dict(metrics or {}),
    }


def _check_spec(spec, where: str) -> None:
    """Nothing if ``spec`` is a valid policy spec; else :class:`PolicyArtifactError` saying what is wrong."""
    def fail(problem: str):
        raise PolicyArtifactError(f"{where}: {problem}; {REMEDY}")

    def finite_numbers(value, length: int) -> bool:
        return (isinstance(value, list) and len(value) == length
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))

    check_spec_header(spec, FORMAT, READ_VERSIONS, "an h2df policy artifact", fail)
    if spec.get("algorithm") not in ALGORITHMS:
        fail(f"'algorithm' is {spec.get('algorithm')!r}, expected one of {', '.join(ALGORITHMS)}")

    network = spec.get("network")
    if not isinstance(network, dict):
        fail("'network' must be an object with 'layer_sizes' and 'activations'")
    sizes, activations = network.get("layer_sizes"), network.get("activations")
    if not (isinstance(sizes, list) and len(sizes) >= 2
            and all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in sizes)):
        fail(f"'network.layer_sizes' is {sizes!r}, expected at least two positive integers (inputs, ..., actions)")
    if not (isinstance(activations, list) and len(activations) == len(sizes) - 1
            and all(a in ACTIVATIONS for a in activations)):
        fail(f"'network.activations' is {activations!r}, expected {len(sizes) - 1} of {', '.join(ACTIVATIONS)}")

    observation = spec.get("observation")
    if not isinstance(observation, dict):
        fail("'observation' must be an object with 'names', 'offset' and 'scale'")
    names = observation.get("names")
    if not (isinstance(names, list) and all(isinstance(n, str) for n in names) and len(names) == sizes[0]):
        fail(f"'observation.names' must list {sizes[0]} names (the network's input size), found {names!r}")
    for key in ("offset", "scale"):
        if not finite_numbers(observation.get(key), sizes[0]):
            fail(f"'observation.{key}' must be {sizes[0]} finite numbers")
    if any(s <= 0 for s in observation["scale"]):
        fail("'observation.scale' must be positive")

    action = spec.get("action")
    if not isinstance(action, dict) or action.get("signals") != action_signals():
        found = action.get("signals") if isinstance(action, dict) else action
        fail(f"'action.signals' is {found!r}, but the actuators of h2df_common.signals are {action_signals()} "
             "(a policy trained for other bounds maps its actions onto other actuations)")
    mode = action.get("mode", ABSOLUTE if spec["version"] == 1 else None)
    if mode not in ACTION_MODES:
        fail(f"'action.mode' is {mode!r}, expected one of {', '.join(ACTION_MODES)}")
    if sizes[-1] != len(ACTUATORS):
        fail(f"the network's output size is {sizes[-1]}, expected one action per actuator ({len(ACTUATORS)})")

    plant = spec.get("plant")
    if not (isinstance(plant, dict) and isinstance(plant.get("sha256"), str) and isinstance(plant.get("path"), str)):
        fail(f"'plant' is {plant!r}, expected an object with the trained-on plant artifact's 'path' and 'sha256'")
    for key in ("provenance", "metrics"):
        if not isinstance(spec.get(key), dict):
            fail(f"'{key}' must be a JSON object")


def _check_weights(weights: Mapping, sizes: Sequence[int], where: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """(weight, bias) float64 pairs of valid ``weights``; else :class:`PolicyArtifactError` naming the key."""
    expected = {}
    for i, (inputs, outputs) in enumerate(zip(sizes[:-1], sizes[1:])):
        weight_key, bias_key = layer_keys(i)
        expected[weight_key], expected[bias_key] = (outputs, inputs), (outputs,)
    checked = check_weights(weights, expected, where, f"the layer sizes {list(sizes)} of the spec",
                            PolicyArtifactError, REMEDY)
    return [(checked[w], checked[b]) for w, b in (layer_keys(i) for i in range(len(sizes) - 1))]


class Policy:
    """A trained actor in NumPy (float64): ``act`` maps observations to actions in ``[-1, 1]^4``."""

    def __init__(self, weights: Mapping[str, np.ndarray], spec: dict, source: pathlib.Path | None = None):
        """A policy from ``layers.i.*`` ``weights`` and a ``spec`` (see :func:`policy_spec`).

        Raises :class:`PolicyArtifactError` for a spec or weights that do not
        fit together; ``source``, the artifact directory, names the files in it.
        """
        _check_spec(spec, str(source / SPEC_FILE) if source else "policy spec")
        sizes = spec["network"]["layer_sizes"]
        layers = _check_weights(weights, sizes, str(source / WEIGHTS_FILE) if source else "policy weights")
        self.spec = spec
        self.algorithm: str = spec["algorithm"]
        self.observation_names: tuple[str, ...] = tuple(spec["observation"]["names"])
        self.action_mode: str = spec["action"].get("mode", ABSOLUTE)
        """How an action becomes an actuation (``h2df_agent.shield.to_actuation``)."""
        self.source = source
        self.observation_offset = np.array(spec["observation"]["offset"], dtype=float)
        """The builder's offset of each entry the policy was trained with (applied by the builder)."""
        self.observation_scale = np.array(spec["observation"]["scale"], dtype=float)
        """The builder's scale of each entry the policy was trained with (applied by the builder)."""
        # Transposed weights: a row of observations times W^T, so one (16,) and (n, 16) take the same path.
        self._layers = [(np.ascontiguousarray(w.T), b, _APPLY[a])
                        for (w, b), a in zip(layers, spec["network"]["activations"])]

    @property
    def observation_size(self) -> int:
        """Length of one observation."""
        return len(self.observation_names)

    def require_layout(self, names: Sequence[str], offset, scale) -> None:
        """Nothing if the policy reads observations as a builder with these entry ``names`` and scaling makes them.

        The agent and the validation call it with their observation builder's
        layout and scaling (``h2df_agent.observation.observation_scaling``), so
        that a policy trained on another layout (say, without state
        augmentation) or scaling is refused, with :class:`PolicyArtifactError`, before it acts.
        """
        where = self.source / SPEC_FILE if self.source else "this policy"
        if tuple(names) != self.observation_names:
            raise PolicyArtifactError(
                f"{where}: the policy reads observations laid out as {list(self.observation_names)}, but the "
                f"observation builder gives {list(names)}; build the observation the policy was trained with "
                f"(state augmentation on or off as in training) or train a policy for this layout")
        for what, trained, given in (("offsets", self.observation_offset, offset),
                                     ("scales", self.observation_scale, scale)):
            given = np.asarray(given, dtype=float)
            if given.shape != trained.shape or not np.allclose(given, trained, rtol=1e-9, atol=0.0):
                raise PolicyArtifactError(
                    f"{where}: the observation builder scales the entries with {what} {given.tolist()}, but the "
                    f"policy was trained with {trained.tolist()}; the observation module changed since training: "
                    f"train the policy again")

    def act(self, observation) -> np.ndarray:
        """The deterministic action in ``[-1, 1]^4`` for one observation (n_obs,), or (n, 4) for (n, n_obs).

        A non-finite observation gives a non-finite action (the shield rejects
        it); an observation of the wrong length raises :class:`PolicyArtifactError`.
        """
        x = np.asarray(observation, dtype=np.float64)
        if x.ndim not in (1, 2) or x.shape[-1] != self.observation_size:
            raise PolicyArtifactError(
                f"observation has shape {x.shape}, but the policy reads {self.observation_size} values "
                f"({', '.join(self.observation_names)}) per observation: (n_obs,) or (n, n_obs)")
        for weight_t, bias, activation in self._layers:
            x = np.dot(x, weight_t)
            x += bias
            if activation is not None:
                activation(x, out=x)
        np.minimum(x, 1.0, out=x)
        np.maximum(x, -1.0, out=x)
        return x


def save_policy(path: str | pathlib.Path, weights: Mapping[str, np.ndarray], spec: dict) -> pathlib.Path:
    """Write the artifact directory ``path`` (``weights.npz`` in float64 and ``spec.json``); return it.

    Checks ``weights`` and ``spec`` as :func:`load_policy` does first
    (:class:`PolicyArtifactError`), never overwrites (``FileExistsError`` if
    ``path`` exists), and appears complete or not at all.
    """
    Policy(weights, spec)
    return write_artifact(path, weights, spec, "policy")


def load_policy(path: str | pathlib.Path) -> Policy:
    """The policy of the artifact directory ``path``, checked; :class:`PolicyArtifactError` says what is wrong."""
    weights, spec = read_artifact(path, "policy", REMEDY, PolicyArtifactError)
    return Policy(weights, spec, source=pathlib.Path(path))


def policy_layout(policy: Policy) -> str:
    """The observation layout (``h2df_agent.observation.LAYOUTS``) ``policy`` reads; :class:`PolicyArtifactError`
    if it reads none of them."""
    try:
        return layout_of(policy.observation_names)[0]
    except ValueError as error:
        raise PolicyArtifactError(f"{policy.source or 'this policy'}: {error}; {REMEDY}") from None


def observer_model(policy: Policy, observer: str | pathlib.Path | None = None) -> GruPlant | None:
    """The GRU model that observes for ``policy``: the plant artifact it was trained on, checked by its hash.

    It is ``observer`` if given, else the path in the policy's spec or, where
    that is gone (a policy moved to another machine), the shipped default plant
    if it is the same artifact. Returns ``None`` for a policy without state
    augmentation; raises :class:`PolicyArtifactError` when no such model is found.
    """
    policy_layout(policy)
    if not layout_of(policy.observation_names)[1]:
        return None
    trained = policy.spec["plant"]
    if observer is not None:
        if not pathlib.Path(observer, SPEC_FILE).is_file():
            raise PolicyArtifactError(f"observer {observer} is not a GRU plant artifact (no {SPEC_FILE}); give the "
                                      "directory of the plant the policy was trained on")
        found = plant_sha256(observer)
        if found != trained["sha256"]:
            raise PolicyArtifactError(f"{observer} is not the plant the policy was trained on (sha256 "
                                      f"{found[:12]}..., expected {trained['sha256'][:12]}...): its hidden states "
                                      "would mean something else; give the trained-on artifact as the observer")
        return load_plant(observer)
    for candidate in (pathlib.Path(trained["path"]), DEFAULT_PLANT_DIR):
        if candidate.is_dir() and plant_sha256(candidate) == trained["sha256"]:
            return load_plant(candidate)
    raise PolicyArtifactError(f"the policy observes with the GRU plant it was trained on, {trained['path']} "
                              f"(sha256 {trained['sha256'][:12]}...), which is neither there nor the default "
                              "plant: give that artifact as the observer (--observer, or the node's observer parameter)")
