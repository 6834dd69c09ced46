"""Time per action of the NumPy policy runtime (``h2df_agent.policy.Policy.act``), one observation and batched.

Goal: at most 20 microseconds per action for one observation. The limit
beside it: the same layers as one fused NumPy expression (``np.tanh(x @ W1 +
b1) @ W2 ...``, the policy's own weights and activations, no checks, no
clipping), timed the same way; the ratio is the limit's time over the policy's
(1: the policy costs no more than its arithmetic). Prints the figures and, with
``--json OUT``, writes them.

    python bench/bench_policy.py [--policy POLICY_DIR] [--json OUT.json]

Without ``--policy`` it times random weights of the default network of
``h2df agent train`` (PPO's, tanh; the ReLU network of TD3 costs the same).
"""

from __future__ import annotations

import argparse
import pathlib
from dataclasses import asdict, dataclass

import numpy as np
from h2df_agent.policy import Policy, layer_keys, load_policy, policy_spec
from timing import best_seconds, machine, write_result

GOAL_US = 20.0
"""Goal: microseconds per action for one observation."""


@dataclass
class BenchConfig:
    """What to measure."""

    single_actions: int = 20_000
    """Single-observation actions per timed repeat."""
    batch_size: int = 16
    """Observations per call in the batched measurement."""
    batch_calls: int = 5_000
    """Batched calls per timed repeat."""
    repeats: int = 5
    """Timed repeats; the best counts (the least disturbed by other load on the machine)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layers of the random policy timed without ``--policy`` (the training default)."""


def random_policy(hidden_sizes: tuple[int, ...]) -> Policy:
    """A PPO-shaped policy with random weights: 16 observations, tanh hidden layers, 4 actions."""
    rng = np.random.default_rng(0)
    sizes = [16, *hidden_sizes, 4]
    weights = {}
    for i, (inputs, outputs) in enumerate(zip(sizes[:-1], sizes[1:])):
        weight_key, bias_key = layer_keys(i)
        weights[weight_key] = rng.normal(scale=1 / np.sqrt(inputs), size=(outputs, inputs))
        weights[bias_key] = rng.normal(scale=0.1, size=outputs)
    spec = policy_spec("ppo", sizes, ["tanh"] * len(hidden_sizes) + ["identity"],
                       [f"observation_{i}" for i in range(16)], np.zeros(16), np.ones(16),
                       {"path": "", "sha256": ""}, {})
    return Policy(weights, spec)


def fused_chain(policy: Policy):
    """The limit: ``policy``'s layers as one NumPy expression for one observation, without its checks and clip."""
    (w1, b1, _), (w2, b2, _), (w3, b3, _) = policy._layers
    first, second = (np.tanh if a == "tanh" else (lambda x: np.maximum(x, 0.0))
                     for a in policy.spec["network"]["activations"][:2])
    last = np.tanh if policy.spec["network"]["activations"][2] == "tanh" else (lambda x: x)
    return lambda x: last(second(first(x @ w1 + b1) @ w2 + b2) @ w3 + b3)


def measure(policy: Policy, config: BenchConfig) -> dict:
    """Microseconds per action for one observation per call and for ``batch_size`` per call, and the limit's (the
    fused chain of :func:`fused_chain`, for a policy of two hidden layers) for one observation."""
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(config.batch_size, policy.observation_size))
    one = observations[0]

    def single():
        for _ in range(config.single_actions):
            policy.act(one)

    def batched():
        for _ in range(config.batch_calls):
            policy.act(observations)

    single_us = 1e6 * best_seconds(single, config.repeats) / config.single_actions
    batched_us = 1e6 * best_seconds(batched, config.repeats) / (config.batch_calls * config.batch_size)
    result = {"single_us_per_action": single_us, "batched_us_per_action": batched_us,
              "goal_us_per_action": GOAL_US, "goal_met": bool(single_us <= GOAL_US)}
    if len(policy._layers) == 3:
        chain = fused_chain(policy)
        np.testing.assert_allclose(np.clip(chain(one), -1.0, 1.0), policy.act(one), rtol=1e-12, atol=1e-12)

        def limit():
            for _ in range(config.single_actions):
                chain(one)

        limit_us = 1e6 * best_seconds(limit, config.repeats) / config.single_actions
        result |= {"limit_us_per_action": limit_us, "limit_over_policy": limit_us / single_us}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=pathlib.Path, help="policy artifact directory (default: random weights)")
    parser.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = parser.parse_args()
    config = BenchConfig()
    policy = load_policy(args.policy) if args.policy else random_policy(config.hidden_sizes)
    what = str(args.policy) if args.policy else f"random weights, hidden layers {list(config.hidden_sizes)}"
    result = {"policy": what, "network": policy.spec["network"], "config": asdict(config),
              **measure(policy, config),
              "machine": machine()}
    print(f"{what}: {result['single_us_per_action']:.1f} us per action (one observation), "
          f"{result['batched_us_per_action']:.2f} us per action in batches of {config.batch_size}; "
          f"goal {GOAL_US:.0f} us met: {result['goal_met']}")
    if "limit_us_per_action" in result:
        print(f"the limit, the fused chain: {result['limit_us_per_action']:.1f} us = "
              f"{result['limit_over_policy']:.2f} of the policy's time")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
