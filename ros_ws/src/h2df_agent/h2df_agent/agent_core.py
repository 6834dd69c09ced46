"""The agent without ROS: engine cycles and load requests in, a controller's candidate actuation for the next cycle out.

:class:`AgentCore` pairs each engine cycle k with the load request for k+1,
keeps the cycles in sequence and times the controller; the controller (any
:class:`Controller`) turns the pair into the actuation for k+1:

- :class:`PolicyController`, one trained policy exactly as the Gymnasium env
  (``h2df_training.env.H2dfBatch``) ran it in training::

    EngineCycle k (outputs measured in k, actuation applied in k)  +  LoadReference k+1
        --GRU observer, stepped with the applied actuation and the measured IMEP-->  hidden state after k
        --observation builder-->  observation after k  --policy-->  action  --its action mode-->  candidate k+1

- :class:`NmpcController`, the GRU NMPC (``h2df_agent.nmpc.GruNmpc``, with its
  own GRU observer) solving for the next cycle.

The candidate is *unshielded*: the selector applies the shield. Engine cycles
and references may arrive in any order; the candidate for k+1 comes from
whichever of the two completes the pair.

Synchronisation. A controller carries state from cycle to cycle (the
observer, the builder, the NMPC's warm start), so the agent answers cycle k
by continuing from cycle k-1 only if it answered k-1. Otherwise it
*resynchronises*: the controller restarts from cycle k alone, as the env
starts an episode (``ObservationBuilder.reset`` and ``GruObserver.resync``
from the measured cycle). That happens at the first cycle and after

- a lost cycle (a gap in the cycle counter),
- a late cycle: one not answered before the next arrived (its reference came
  late or never),
- a non-finite input (any NaN or infinity in the outputs, the applied actuation
  or the reference): it gives no candidate, and the next good cycle resyncs.

A repeated or older engine cycle (out of order) is ignored. :class:`AgentCounters`
counts each case for the node's diagnostics.
"""

from __future__ import annotations

import math
import pathlib
import time
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from h2df_common.signals import ACTUATORS, OUTPUTS

from h2df_agent.observation import GruObserver, ObservationBuilder, observation_scaling
from h2df_agent.policy import Policy, observer_model, policy_layout
from h2df_agent.shield import to_actuation

if TYPE_CHECKING:   # the NMPC needs CasADi: the policy agents do without it
    from h2df_agent.nmpc import GruNmpc, NmpcResult

SHIPPED_POLICIES_DIR = pathlib.Path(__file__).resolve().parent / "data" / "policies"
"""The policy artifacts shipped with h2df_agent, one directory per agent name (``make policies`` writes them)."""

REFERENCE_WINDOW = 256
"""Most load requests kept for cycles not yet answered (a reference running ahead of the engine); the oldest go."""


def shipped_agents() -> tuple[str, ...]:
    """The names of the shipped policies, sorted."""
    return tuple(sorted(p.name for p in SHIPPED_POLICIES_DIR.iterdir() if p.is_dir()))


def shipped_policy(agent: str) -> pathlib.Path:
    """The shipped policy artifact of ``agent``; ``ValueError`` listing the shipped names if there is none."""
    if agent not in shipped_agents():
        raise ValueError(f"no shipped policy named {agent!r} (shipped: {', '.join(shipped_agents())}); "
                         "use one of those names or give the artifact directory with policy:=PATH")
    return SHIPPED_POLICIES_DIR / agent


class Controller(Protocol):
    """What turns engine cycle k and the load request for k+1 into the actuation for k+1."""

    def act(self, measured: np.ndarray, applied: np.ndarray, reference: float, resync: bool) -> np.ndarray:
        """The unshielded actuation (4,) for cycle k+1, message units.

        ``measured`` (4,) are the outputs measured in cycle k and ``applied``
        (4,) the actuation applied in it (message units, finite), ``reference``
        the load request for k+1 [bar]. With ``resync`` the controller restarts
        from cycle k alone; without, cycle k follows the cycle of its last call.
        """

    def diagnostics(self) -> dict[str, object]:
        """What the controller runs and how it is going, for the agent node's ``/diagnostics`` values."""


class PolicyController:
    """One policy with its GRU observer and observation builder, stepped as the env steps them.

    ``observer`` is the GRU plant artifact the policy was trained on (``None``:
    the one its spec names), checked by its hash with
    ``h2df_agent.policy.observer_model``. Raises ``PolicyArtifactError`` if the
    observer is not that plant or the policy reads another observation layout.
    """

    def __init__(self, policy: Policy, observer: str | pathlib.Path | None = None) -> None:
        self.policy = policy
        self.observer_model = observer_model(policy, observer)
        layout = policy_layout(policy)
        augment = self.observer_model is not None
        hidden_size = self.observer_model.hidden_size if augment else 0
        self.builder = ObservationBuilder(1, augment, hidden_size, layout)
        policy.require_layout(self.builder.names, *observation_scaling(augment, hidden_size, layout))
        self.observer = GruObserver(self.observer_model, 1) if augment else None

    def act(self, measured: np.ndarray, applied: np.ndarray, reference: float, resync: bool) -> np.ndarray:
        """See :meth:`Controller.act`: observer step, observation, policy, the policy's action mode."""
        measured, applied, reference = measured[None], applied[None], np.array([reference])
        if resync:
            self.builder.reset(measured, reference)
        hidden = None
        if self.observer is not None:
            step = self.observer.resync if resync else self.observer.step
            hidden = step(applied, measured[:, 0])
        observation = self.builder.observe(measured, reference, hidden, applied)
        return to_actuation(self.policy.action_mode, self.policy.act(observation[0]), applied[0])

    def diagnostics(self) -> dict[str, object]:
        """The policy's algorithm and the hash of its observer's plant (``None`` without state augmentation)."""
        return {"algorithm": self.policy.algorithm,
                "observer_sha256": self.policy.spec["plant"]["sha256"] if self.observer else None}


class NmpcController:
    """The GRU NMPC as a controller: :meth:`GruNmpc.step <h2df_agent.nmpc.GruNmpc.step>` once per cycle.

    The NMPC keeps its own GRU observer and warm start, and restarts both
    when resynchronised. The candidate is the solve's actuation, also where
    the solve ended at the iteration limit or failed (it keeps the actuator
    bounds and rate limits; the selector's shield checks it like any other).
    """

    def __init__(self, nmpc: GruNmpc) -> None:
        self.nmpc = nmpc
        self.last: NmpcResult | None = None
        """The result of the last solve (``None`` before the first)."""
        self.statuses: Counter[str] = Counter()
        """Solver return status -> solves that ended with it."""

    def act(self, measured: np.ndarray, applied: np.ndarray, reference: float, resync: bool) -> np.ndarray:
        """See :meth:`Controller.act`: observer step and solve."""
        self.last = self.nmpc.step(measured, applied, reference, resync=resync)
        self.statuses[self.last.status] += 1
        return self.last.actuation

    def diagnostics(self) -> dict[str, object]:
        """The solver and horizon, the solves per return status and, after the first, the last one's status,
        iterations and time."""
        config, last = self.nmpc.config, self.last
        values = {"solver": config.solver if config.solver == "ipopt" else f"{config.solver} ({config.qp_solver})",
                  "horizon": config.horizon, "statuses": dict(self.statuses)}
        if last is not None:
            values |= {"last_status": last.status, "last_iterations": last.iterations,
                       "last_solve_us": round(1e6 * last.solve_s)}
        return values


@dataclass(frozen=True)
class Candidate:
    """The controller's actuation for cycle ``cycle``, computed from engine cycle ``answers_cycle``."""

    cycle: int
    """The cycle the actuation is for, k+1."""
    answers_cycle: int
    """The engine cycle it was computed from, k."""
    actuation: np.ndarray
    """(4,) the unshielded actuation in message units (``h2df_common.signals.ACTUATORS`` order)."""
    compute_time_us: float
    """Time the controller took for it (policy: observer, observation and policy; NMPC: observer and solve), us."""
    resynced: bool
    """Whether the controller restarted from cycle k for it."""
    received_ns: int | None
    """When engine cycle k arrived, as given to :meth:`AgentCore.on_engine_cycle` (the caller's clock)."""


@dataclass
class AgentCounters:
    """What the agent has seen, for diagnostics; every count only grows."""

    engine_cycles: int = 0
    """Engine cycles taken in (each newer than all before it)."""
    candidates: int = 0
    """Candidates computed."""
    resyncs: int = 0
    """Candidates computed after resynchronising (the first one included)."""
    lost_cycles: int = 0
    """Cycle numbers skipped by the engine cycles that arrived (gaps)."""
    late_cycles: int = 0
    """Engine cycles not answered before the next arrived (no reference for them in time)."""
    ignored_cycles: int = 0
    """Repeated or older engine cycles (out of order), ignored."""
    stale_references: int = 0
    """Load requests for a cycle whose engine cycle had passed, ignored."""
    non_finite_inputs: int = 0
    """Engine cycles or load requests with a NaN or infinity, dropped."""

    def as_dict(self) -> dict[str, int]:
        """Name -> count."""
        return dict(vars(self))


@dataclass
class _EngineCycle:
    cycle: int
    measured: np.ndarray   # (4,)
    applied: np.ndarray    # (4,)
    received_ns: int | None


class AgentCore:
    """A controller answering engine cycles with candidates: pairing, resynchronisation, counters and timing."""

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        self.counters = AgentCounters()
        self.last_cycle: int | None = None
        """The newest engine cycle taken in."""
        self._pending: _EngineCycle | None = None      # the newest engine cycle, until it is answered
        self._answered: int | None = None              # the cycle the controller is synchronised to
        self._references: dict[int, float] = {}        # cycle -> load request [bar], for cycles not yet answered

    def on_engine_cycle(self, cycle: int, measured, applied, received_ns: int | None = None) -> Candidate | None:
        """Take engine cycle ``cycle``: outputs ``measured`` (4,) and the actuation ``applied`` (4,) in it.

        Message units, signal order of ``h2df_common.signals``. Returns the
        candidate for ``cycle + 1`` if its load request is already here, else
        ``None``. ``received_ns`` is handed back with the candidate.
        """
        if self.last_cycle is not None and cycle <= self.last_cycle:
            self.counters.ignored_cycles += 1
            return None
        if self.last_cycle is not None:
            self.counters.lost_cycles += cycle - self.last_cycle - 1
        if self._pending is not None:
            self.counters.late_cycles += 1
            self._pending = None
        self.last_cycle = cycle
        self.counters.engine_cycles += 1
        for old in [c for c in self._references if c <= cycle]:
            del self._references[old]
        measured = np.asarray(measured, dtype=float).reshape(len(OUTPUTS))
        applied = np.asarray(applied, dtype=float).reshape(len(ACTUATORS))
        if not (np.isfinite(measured).all() and np.isfinite(applied).all()):
            self._drop_non_finite()
            return None
        self._pending = _EngineCycle(cycle, measured, applied, received_ns)
        return self._answer()

    def on_reference(self, cycle: int, imep_ref_bar: float) -> Candidate | None:
        """Take the load request ``imep_ref_bar`` [bar] for cycle ``cycle``.

        Returns the candidate for ``cycle`` if engine cycle ``cycle - 1`` is
        here and not yet answered, else ``None``.
        """
        awaited = self._pending is not None and cycle == self._pending.cycle + 1
        if self.last_cycle is not None and cycle <= self.last_cycle + 1 and not awaited:
            self.counters.stale_references += 1
            return None
        if not math.isfinite(imep_ref_bar):
            self._references.pop(cycle, None)
            self._drop_non_finite()
            return None
        self._references[cycle] = float(imep_ref_bar)
        if len(self._references) > REFERENCE_WINDOW:
            del self._references[min(self._references)]
        return self._answer()

    def _drop_non_finite(self) -> None:
        self.counters.non_finite_inputs += 1
        self._answered = None

    def _answer(self) -> Candidate | None:
        """The candidate for the pending engine cycle k, if the load request for k+1 is here."""
        if self._pending is None or self._pending.cycle + 1 not in self._references:
            return None
        k, measured, applied = self._pending.cycle, self._pending.measured, self._pending.applied
        reference = self._references.pop(k + 1)
        resync = self._answered != k - 1
        start = time.perf_counter()
        actuation = self.controller.act(measured, applied, reference, resync)
        compute_time_us = 1e6 * (time.perf_counter() - start)

        self._answered = k
        received_ns = self._pending.received_ns
        self._pending = None
        self.counters.candidates += 1
        self.counters.resyncs += resync
        return Candidate(cycle=k + 1, answers_cycle=k, actuation=actuation, compute_time_us=compute_time_us,
                         resynced=resync, received_ns=received_ns)
