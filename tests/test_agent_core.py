"""The agent core: with a policy its candidates equal the training env's actions over the same cycles, with the NMPC
they equal ``GruNmpc.step``'s, and lost, late, repeated, out-of-order and non-finite input resynchronise it or are
ignored, as its module docstring promises."""

from __future__ import annotations

import shutil
from dataclasses import dataclass

import numpy as np
import pytest
from h2df_agent.agent_core import AgentCore, NmpcController, PolicyController, shipped_agents, shipped_policy
from h2df_agent.nmpc import GruNmpc
from h2df_agent.policy import PolicyArtifactError, load_policy, plant_sha256, policy_spec, save_policy
from h2df_agent.shield import to_actuation
from h2df_plant.gru import DEFAULT_PLANT_DIR, load_plant

from h2df_training.env import H2dfBatch, policy_env_config
from h2df_training.plant_cores import make_plant_core
from h2df_training.rollout import run_closed_loop

CYCLES = 200


@dataclass
class RecordedRun:
    """A closed-loop env run as the rig publishes it, indexed by cycle number k = 0..CYCLES."""

    measured: np.ndarray
    """(CYCLES + 1, 4) the outputs measured in cycle k (with the env's measurement noise)."""
    applied: np.ndarray
    """(CYCLES + 1, 4) the actuation applied in cycle k."""
    request: np.ndarray
    """(CYCLES + 2,) the load request for cycle k (index 0 unused)."""
    candidate: np.ndarray
    """(CYCLES + 1, 4) the env's unshielded actuation for cycle k (index 0 unused)."""

    def engine_cycle(self, k: int) -> tuple[int, np.ndarray, np.ndarray]:
        return k, self.measured[k], self.applied[k]

    def reference(self, k: int) -> tuple[int, float]:
        return k, float(self.request[k])


def record(policy, seed: int = 3) -> RecordedRun:
    """One training-like episode (random load reference, the env's default noise) of ``policy`` on the GRU plant."""
    core, model = make_plant_core(DEFAULT_PLANT_DIR, 1, augment=True)
    batch = H2dfBatch(core, policy_env_config(policy, episode_cycles=CYCLES), model)
    rollout = run_closed_loop(policy.act, batch, [np.random.default_rng(seed)])
    first = np.full((1, 4), np.nan)
    applied = np.concatenate([rollout.start_applied, rollout.applied[0]])
    return RecordedRun(measured=np.concatenate([rollout.start_measured, rollout.measured[0]]), applied=applied,
                       request=np.concatenate([[np.nan], batch.reference[0]]),
                       candidate=np.concatenate([first, to_actuation(policy.action_mode, rollout.action[0],
                                                                     applied[:-1])]))


@pytest.fixture(scope="module", params=shipped_agents())
def policy(request):
    return load_policy(shipped_policy(request.param))


@pytest.fixture(scope="module")
def run(policy) -> RecordedRun:
    return record(policy)


def feed(core: AgentCore, run: RecordedRun, cycles, reference_first: bool = False) -> dict:
    """Engine cycle k and the request for k+1 for each k of ``cycles``; the candidates by the cycle they are for."""
    candidates = {}
    for k in cycles:
        if reference_first:
            answers = [core.on_reference(*run.reference(k + 1)), core.on_engine_cycle(*run.engine_cycle(k))]
        else:
            answers = [core.on_engine_cycle(*run.engine_cycle(k)), core.on_reference(*run.reference(k + 1))]
        for candidate in answers:
            if candidate is not None:
                candidates[candidate.cycle] = candidate
    return candidates


def test_candidates_equal_the_env_loop_in_either_arrival_order(policy, run):
    core = AgentCore(PolicyController(policy))
    candidates = {}
    for k in range(CYCLES):   # the reference arrives before its engine cycle every other cycle
        candidates.update(feed(core, run, [k], reference_first=k % 2 == 1))
    assert sorted(candidates) == list(range(1, CYCLES + 1))
    for k, candidate in candidates.items():
        assert candidate.answers_cycle == k - 1 and candidate.compute_time_us > 0.0
        np.testing.assert_allclose(candidate.actuation, run.candidate[k], rtol=0.0, atol=1e-9)
    assert [c.resynced for c in candidates.values()] == [True] + [False] * (CYCLES - 1)
    assert core.counters.as_dict() == {"engine_cycles": CYCLES, "candidates": CYCLES, "resyncs": 1,
                                       "lost_cycles": 0, "late_cycles": 0, "ignored_cycles": 0,
                                       "stale_references": 0, "non_finite_inputs": 0}


def test_a_lost_cycle_resyncs_as_a_fresh_agent_started_after_it(policy, run):
    core = AgentCore(PolicyController(policy))
    feed(core, run, range(0, 40))
    after_gap = feed(core, run, range(42, 60))      # cycles 40 and 41 lost
    fresh = feed(AgentCore(PolicyController(policy)), run, range(42, 60))
    assert core.counters.lost_cycles == 2 and core.counters.resyncs == 2
    assert after_gap[43].resynced and not after_gap[44].resynced
    for k in fresh:
        np.testing.assert_array_equal(after_gap[k].actuation, fresh[k].actuation)


def test_repeated_and_older_cycles_are_ignored_and_the_sequence_goes_on(policy, run):
    core = AgentCore(PolicyController(policy))
    feed(core, run, range(0, 30))
    assert core.on_engine_cycle(*run.engine_cycle(29)) is None    # repeated
    assert core.on_engine_cycle(*run.engine_cycle(12)) is None    # older, out of order
    assert core.on_reference(*run.reference(30)) is None          # already answered
    going_on = feed(core, run, range(30, 40))
    assert core.counters.ignored_cycles == 2 and core.counters.stale_references == 1
    assert core.counters.resyncs == 1 and not going_on[31].resynced
    np.testing.assert_allclose(going_on[31].actuation, run.candidate[31], rtol=0.0, atol=1e-9)


def test_a_cycle_without_its_reference_in_time_is_late_and_the_next_resyncs(policy, run):
    core = AgentCore(PolicyController(policy))
    feed(core, run, range(0, 20))
    assert core.on_engine_cycle(*run.engine_cycle(20)) is None    # its reference (cycle 21) does not come in time
    assert core.on_engine_cycle(*run.engine_cycle(21)) is None
    assert core.on_reference(*run.reference(21)) is None          # too late: cycle 21 has arrived
    candidate = core.on_reference(*run.reference(22))
    assert candidate.cycle == 22 and candidate.answers_cycle == 21 and candidate.resynced
    assert core.counters.late_cycles == 1 and core.counters.stale_references == 1


@pytest.mark.parametrize("where", ["measured", "applied", "reference"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_input_gives_no_candidate_and_the_next_good_cycle_resyncs(policy, run, where, bad):
    core = AgentCore(PolicyController(policy))
    feed(core, run, range(0, 20))
    k, measured, applied = run.engine_cycle(20)
    measured, applied, request = measured.copy(), applied.copy(), run.request[21]
    if where == "measured":
        measured[1] = bad
    elif where == "applied":
        applied[3] = bad
    else:
        request = bad
    assert core.on_engine_cycle(k, measured, applied) is None
    assert core.on_reference(21, request) is None
    assert core.counters.non_finite_inputs == 1 and core.counters.candidates == 20
    next_good = feed(core, run, [21])[22]
    assert next_good.resynced and np.all(np.isfinite(next_good.actuation))


def test_received_time_is_handed_back_with_the_candidate(policy, run):
    core = AgentCore(PolicyController(policy))
    assert core.on_engine_cycle(*run.engine_cycle(0), received_ns=123_456_789) is None
    assert core.on_reference(*run.reference(1)).received_ns == 123_456_789


def test_unknown_shipped_agent_is_refused_with_the_shipped_names():
    with pytest.raises(ValueError, match=r"no shipped policy named 'sac' \(shipped: ppo, ppo_h2, td3\)"):
        shipped_policy("sac")


def test_an_observer_that_is_not_the_trained_on_plant_is_refused(policy, tmp_path):
    other = shutil.copytree(DEFAULT_PLANT_DIR, tmp_path / "other_plant")
    (other / "spec.json").write_text((other / "spec.json").read_text().replace("}", " }", 1))   # same model, other hash
    with pytest.raises(PolicyArtifactError, match="is not the plant the policy was trained on"):
        PolicyController(policy, other)
    assert PolicyController(policy, DEFAULT_PLANT_DIR).observer_model is not None   # the trained-on one is taken


def test_a_policy_for_another_observation_layout_is_refused(policy, tmp_path):
    names = [f"entry_{i}" for i in range(len(policy.observation_names))]
    spec = policy_spec(policy.algorithm, policy.spec["network"]["layer_sizes"], policy.spec["network"]["activations"],
                       names, policy.observation_offset, policy.observation_scale,
                       {"path": str(DEFAULT_PLANT_DIR), "sha256": plant_sha256(DEFAULT_PLANT_DIR)}, {})
    weights = dict(np.load(policy.source / "weights.npz"))
    with pytest.raises(PolicyArtifactError, match="is none of the layouts paper, rate_aware"):
        PolicyController(load_policy(save_policy(tmp_path / "policy", weights, spec)))


@pytest.fixture(scope="module")
def nmpc_run() -> RecordedRun:
    """The cycles of a PPO episode, for the NMPC to answer."""
    return record(load_policy(shipped_policy("ppo")))


def test_nmpc_candidates_equal_its_own_steps_resynced_where_the_core_resyncs(nmpc_run, plant_dir):
    """Cycles 0-24, a non-finite cycle 25, 26-39, cycles 40-41 lost, 42-59: the core resyncs the NMPC at 0, 26 and
    42, and each candidate is what ``GruNmpc.step`` gives on the same cycles with the same resyncs."""
    plant = load_plant(plant_dir)
    controller = NmpcController(GruNmpc(plant))
    core = AgentCore(controller)
    candidates = feed(core, nmpc_run, range(0, 25), reference_first=True)
    k, _, applied = nmpc_run.engine_cycle(25)
    assert core.on_engine_cycle(k, np.full(4, np.nan), applied) is None   # no NMPC step for it: nothing to refuse
    candidates.update(feed(core, nmpc_run, range(26, 40)) | feed(core, nmpc_run, range(42, 60)))

    answered = [*range(0, 25), *range(26, 40), *range(42, 60)]
    assert sorted(candidates) == [k + 1 for k in answered]
    assert [k for k in answered if candidates[k + 1].resynced] == [0, 26, 42]
    assert core.counters.resyncs == 3 and core.counters.lost_cycles == 2 and core.counters.non_finite_inputs == 1
    alone = GruNmpc(plant)
    for k in answered:
        expected = alone.step(nmpc_run.measured[k], nmpc_run.applied[k], nmpc_run.request[k + 1],
                              resync=k in (0, 26, 42))
        np.testing.assert_array_equal(candidates[k + 1].actuation, expected.actuation)
        assert candidates[k + 1].compute_time_us > 0.0
    assert sum(controller.diagnostics()["statuses"].values()) == len(answered)
