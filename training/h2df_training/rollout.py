"""The closed loop of the env's batch run for one episode with any controller, and what it measured.

:func:`run_closed_loop` is the loop validation, the training's evaluations and
the benchmarks share: the env's own batch (:class:`h2df_training.env.H2dfBatch`),
so that what is validated is what was trained; :class:`Rollout` keeps every
cycle, :func:`episode_metrics` and :func:`plant_variability_floor` sum it up.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from h2df_agent.objective import RewardTerms
from h2df_common import signals
from h2df_plant.virtual_engine import fuel_energy, open_loop
from tqdm import tqdm

from h2df_training.env import H2dfBatch
from h2df_training.metrics import closed_loop_metrics, variability_floor


@dataclass
class Rollout:
    """n closed-loop episodes of T cycles, cycle by cycle (arrays (n, T, ...)), and the settled start before them.

    Cycle t + 1 of an episode (index t) ran with the load request
    ``reference[:, t]``; the policy's ``action[:, t]`` answered the cycle before
    it and went through the shield to ``applied[:, t]``, which gave the
    true ``outputs[:, t]``, seen as ``measured[:, t]``.
    """

    reference: np.ndarray
    """(n, T) load request of each cycle [bar]."""
    action: np.ndarray
    """(n, T, 4) the policy's action in [-1, 1]."""
    applied: np.ndarray
    """(n, T, 4) the actuation applied (after the shield), message units."""
    shield_flags: np.ndarray
    """(n, T) ``Actuation.SHIELD_*`` bits of the applied actuation."""
    outputs: np.ndarray
    """(n, T, 4) the plant's outputs [IMEP bar, NOx ppm, soot mg/m^3, MPRR bar/deg]."""
    measured: np.ndarray
    """(n, T, 4) the outputs as the policy saw them (with the configured noise)."""
    reward_terms: np.ndarray
    """(n, T, len(RewardTerms.NAMES)) each reward term per cycle."""
    h2_energy_share_pct: np.ndarray | None
    """(n, T) hydrogen energy share [%] where the plant models it, else ``None``."""
    start_measured: np.ndarray
    """(n, 4) the outputs of the settled cycle 0 the first action answers."""
    start_applied: np.ndarray
    """(n, 4) the actuation of cycle 0."""
    compute_s: np.ndarray
    """(T,) wall time of each controller call [s] (one call acts for all n engines)."""

    @property
    def cycles(self) -> int:
        """Cycles per episode, T."""
        return self.reference.shape[1]


def run_closed_loop(act: Callable[[np.ndarray], np.ndarray], batch: H2dfBatch,
                    rngs: Sequence[np.random.Generator], reference: np.ndarray | None = None,
                    progress: bool = False) -> Rollout:
    """Run one episode of every engine of ``batch`` with ``act`` (observations (n, d) -> actions (n, 4)).

    ``rngs`` (one per engine) draw the plant's randomness and the noise, and
    the load reference unless ``reference`` (n, T + 1) is given (the last
    column is only the final observation's 'reference now').
    """
    observation = batch.reset(rngs, reference=reference)
    n, cycles = batch.n, batch.config.episode_cycles
    start_measured, start_applied = batch.measured.copy(), batch.applied.copy()
    action, applied, outputs, measured = (np.empty((n, cycles, len(signals.ACTUATORS))) for _ in range(4))
    shield_flags = np.empty((n, cycles), np.uint32)
    terms = np.empty((n, cycles, len(RewardTerms.NAMES)))
    share = None if batch.core.h2_energy_share_pct is None else np.empty((n, cycles))
    compute_s = np.empty(cycles)
    for t in tqdm(range(cycles), desc="closed loop", unit="cycle", disable=None if progress else True):
        start = time.perf_counter()
        action[:, t] = act(observation)
        compute_s[t] = time.perf_counter() - start
        observation = batch.step(action[:, t])
        applied[:, t], shield_flags[:, t] = batch.applied, batch.shield_flags
        outputs[:, t], measured[:, t] = batch.outputs, batch.measured
        terms[:, t] = batch.terms.values.T
        if share is not None:
            share[:, t] = batch.core.h2_energy_share_pct
    return Rollout(reference=batch.reference[:, :cycles].copy(), action=action, applied=applied,
                   shield_flags=shield_flags, outputs=outputs, measured=measured, reward_terms=terms,
                   h2_energy_share_pct=share, start_measured=start_measured, start_applied=start_applied,
                   compute_s=compute_s)


def episode_metrics(rollout: Rollout, index: int = 0, fuel_params=None) -> dict:
    """Tracking, limits, means, fuel use, return and shield activity of episode ``index``.

    ``fuel_params`` (the virtual engine's parameters) adds the injected fuel
    masses from its injector model; the GRU plant does not model them.
    """
    share = rollout.h2_energy_share_pct
    metrics = closed_loop_metrics(rollout.reference[index], rollout.outputs[index], rollout.applied[index],
                                  rollout.shield_flags[index], None if share is None else share[index])
    if fuel_params is not None:
        main, pilot, h2 = fuel_energy(fuel_params, rollout.applied[index])
        metrics["fuel"]["diesel_mg_per_cycle"] = float(np.mean(main + pilot) / fuel_params.lhv_diesel_j_per_mg)
        metrics["fuel"]["h2_mg_per_cycle"] = float(np.mean(h2) / fuel_params.lhv_h2_j_per_mg)
    return {**metrics, "return": float(rollout.reward_terms[index, :, -1].sum()),
            "reward_terms": dict(zip(RewardTerms.NAMES, rollout.reward_terms[index].sum(axis=0).tolist()))}


def plant_variability_floor(rollout: Rollout, virtual_engine=None, index: int = 0) -> dict:
    """:func:`h2df_training.metrics.variability_floor` of episode ``index``: the IMEP the plant gave against its
    mean response to the same actuation (the virtual engine's without variability, for ``virtual_engine``
    its parameters; a plant without variability is its own mean response: the floor is zero)."""
    imep = rollout.outputs[index, :, 0]
    mean_response = imep
    if virtual_engine is not None:
        actuation = np.concatenate([rollout.start_applied[index][None], rollout.applied[index]])
        mean_response = open_loop(virtual_engine, actuation)[0][1:, 0]
    return variability_floor(rollout.reference[index], imep, mean_response)
