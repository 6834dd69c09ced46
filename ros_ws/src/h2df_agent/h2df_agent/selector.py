"""The cascaded policy selector with its safety shield, without ROS: one decision per engine cycle.

Per engine cycle k, :meth:`Selector.decide` takes the cycle as measured
(:class:`EngineInput`: outputs, the actuation applied in it, whether it is
stale), the load request for k+1, and the candidates that arrived for k+1 in
time (agent name -> actuation (4,)), and returns the one actuation to apply in
k+1 with everything that explains it (:class:`Decision`)::

    every candidate: bounds and rate limits from the last applied actuation (h2df_agent.shield),
                     then the GRU's one-step prediction of k+1 and its predicted cost
    the agents' order for this cycle: by predicted cost, cheapest first (arbitration "predicted_cost"),
                                      or by the operating state's order (arbitration "operating_state")
    for each agent in that order:
        a candidate for k+1 that arrived in time?          else "late"        (SHIELD_LATE)
        finite?                                            else "non-finite"  (SHIELD_NON_FINITE)
        the prediction keeps every output <= (1 - margin) x hard limit,
        and <= hard limit x exp(-variability_z x s) - disturbance (IMEP: hard limit - variability_z x s - ...)
                                                           else "predicted ..." (SHIELD_PREDICTED_VIOLATION)
        -> applied, refined: the cheapest of it and its neighbours that passes the same check
    none passed: the fallback map's actuation for the request, through the same shield and check
                 (applied even if predicted to violate: it is the safe map, and the violation is flagged)

- A stale or invalid engine cycle (``STATUS_STALE``, or a NaN or infinity in
  its outputs or applied actuation) applies the fallback, flagged
  ``SHIELD_STALE_INPUT``, rate-limited from the last actuation this selector
  decided.
- No load request yet: the last applied actuation is held (``SOURCE_HOLD``).
  A missing request after the first one repeats the last request.
- ``force`` (an agent's name or ``"fallback"``) replaces the order by that one
  source (``SHIELD_FORCED``); the shield and the prediction still apply, and a
  forced agent that fails goes to the fallback.

The arbitration ranks what the agents offer by what the plant model says it
will do, so the cascade follows whichever agent is better in this cycle
rather than a fixed rule of which agent is better where: the predicted cost
of a candidate is the negative of the training reward (``h2df_agent.objective``,
without the staging bonus, a step function that would make ties jumpy)
for the request of k+1 and the GRU's one-step prediction under it: the
tracking error, MPRR, emissions, effort and its change from the applied
actuation, with the diesel injector's effort weighed as the hydrogen-leaning
agent is trained (:data:`SELECTOR_OBJECTIVE`): of candidates that track alike,
the one with less diesel, whose load the fast hydrogen injector can shed when
the request falls. The prediction is corrected for what the model gets wrong (the
disturbance estimate: measured minus predicted outputs, an exponential mean
over ``disturbance_cycles``, added to every candidate's prediction of k+1, as
an offset-free MPC estimates its disturbance), so that a plant the model does
not match exactly is ranked on where it is, not where the model thinks it is;
the limit check uses the uncorrected prediction, as before.

The refinement (``refine``). An agent's policy is a function learnt to a
finite precision: near the request it leaves steady offsets of a few
hundredths to a tenth of a bar, which its increments cannot resolve, and the
GRU can. So the chosen agent's candidate (after the shield) is compared with
its neighbours: the candidate with each of ``refine_actuators`` (the two
injectors) moved, alone and together, by each of ``refine_steps`` rate
limits up and down, kept within the bounds and the rate limit from the
applied actuation. Each is predicted and costed as the agents are, except
that its change is measured from the agent's candidate: a neighbour pays for
moving away from what the agent chose as the agent pays for moving away from
what is applied. The cheapest that passes the limit check is applied, and
the reason says by how much it moved (``"ppo passed; refined by doi_h2
+0.25 rate limits"``). Since the agents' next increments start from the
applied actuation, a move is paid once and its effect lasts. A forced agent
is applied as it came; the fallback is never refined.

A held offset (``offset_error_bar``, ``offset_horizon_cycles``,
``offset_actuators``). The cost is one cycle's: a move's change is charged
in full against the tracking it gains in that cycle, although the gain lasts
while the request holds. Where the gain per cycle is small against the
change, holding stays cheaper every cycle and an offset is never removed:
on the generated cycle's 3.1 bar hold the cascade sat 0.48 bar above the
request for 114 cycles, PPO and PPO-H2 offering less diesel, TD3 (a
little more) ranked cheapest each cycle. So in steady state, once the
tracking error's mean over ``disturbance_cycles`` is beyond
``offset_error_bar``, the change of the diesel injection and its timings is
charged ``1 / offset_horizon_cycles`` in the ranking and the refinement, and
the reason says so (``"offset -0.45 bar held: doi_main, p2m, soi_main
changes charged 1/3"``); hydrogen's change is charged in full, since that
weight is what keeps its injector from chattering. Only while an offset is
held: discounting every steady cycle's change let the cascade drift to less
diesel at part load, and the next step up then waited for the diesel's rate
limit (docs/control.md).

The model's range (``in_model_range``). Every actuation the selector weighs
and applies keeps P2M within the range of the data its observer model was
fitted on (the shipped plant's data begins at 695 us, the actuator's bound
at 430), as bounds of the shield (``SHIELD_CLIPPED_BOUNDS`` where they cut a
candidate). The reward's effort term is least at the lower bound and the
model predicts less NOx at shorter separations, so in steady state PPO walks
P2M down, and the cascade followed it under the data, where the model's
predictions, which rank the candidates and check the limits, are
extrapolations (at 430 us the GRU plant and the virtual engine, both fitted
to the same data, part by up to 0.6 bar of IMEP). The injectors are not
bounded so: the lowest loads asked for lie below the data too.

The variability (``variability_z``, ``variability_cycles``). The margin is
on the one-step prediction, the engine's mean response as the model sees
it; a real engine's cycles scatter about it, MPRR most (the virtual
engine's spread, fitted to the data, is log-normal with a standard deviation
of 0.27), and where the model is off, the mean is off too. Near the ceiling
the scatter alone passes the hard limit: at a mean MPRR of 13.5 bar/deg one
cycle in three would. So a candidate passes only if its prediction corrected
by the disturbance estimate, times ``exp(variability_z x s)``, stays under
the hard limit too, ``s`` the standard deviation of each output's
logarithmic error (measured over predicted, exponential means over
``variability_cycles``); IMEP's, whose scatter in bar does not grow with the
load (:data:`SCATTER_IN_UNITS`), plus ``variability_z x s``, ``s`` its
error's standard deviation in bar. With ``s`` = 0.25 and z = 3, a mean MPRR of 7.1
bar/deg, where one cycle in about 740 would still pass 15 if held there (at
z = 2, 9.1 and one in 40: two soaks passed the limit so). On a
plant the model matches (the GRU plant itself) ``s`` and the disturbance are
zero, and only the margin checks. The check is written as a limit on the
uncorrected prediction (:attr:`Selector.limit`), which the reason names
(``"ppo predicted mprr 9.1 > 8.2 bar_per_deg"``).

The shield and the fallback are the same for either arbitration:
the ranking only decides which passing candidate is applied, never whether an
unsafe one is. ``Decision.costs`` carries each agent's cost, so that every
choice can be checked from the bag.

The prediction. A :class:`~h2df_agent.observation.GruObserver` runs beside
the engine: each valid cycle it is stepped with the applied actuation and the
measured IMEP, and it resynchronises (``GruObserver.resync``) after a gap in
the cycle counter or an invalid cycle. The actuations the cycle needs are
predicted from the observer's state in batched calls of its model (what
``GruObserver.predict`` does for one): the last one held with the fallback's,
and each finite candidate after the shield with its refinement's neighbours.

Ahead of the decision (:meth:`Selector.prepare`). The work is per input: the
observer's step needs engine cycle k, the held and fallback actuations its
request, each candidate only itself. So the node prepares each input as it
arrives, while the agents still compute, and the decision, once the last
input is in, weighs that one candidate and picks; it is the same decision as
one made from scratch (``decide`` alone, as in the closed-loop validation).

The operating state (:func:`operating_state`), in this priority, reported in
every decision and, with the ``operating_state`` arbitration, choosing the order:

- ``near_limit``: an output measured in k, or predicted for k+1 with the last
  actuation held, above ``near_limit_fraction`` x its soft limit;
- ``transient``: the request moves, ``|ref(k+1) - ref(k)| > transient_step_bar``,
  or is not met, ``|ref(k+1) - imep(k)| > transient_error_bar``;
- ``steady`` otherwise.

Each state has its order of agents in :class:`SelectorConfig`; ``docs/selector.md``
has the measurements behind the default orders and thresholds.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
from h2df_common.msgtypes import message_class
from h2df_plant.gru import GruPlant
from h2df_common.signals import (ACTUATOR_LOWER, ACTUATOR_MAX_STEP, ACTUATOR_NAMES, ACTUATOR_UPPER, BASE_CALIBRATION,
                                 OUTPUT_HARD_LIMITS, OUTPUT_SOFT_LIMITS, OUTPUTS, clip_to_bounds, limit_rate)

from h2df_agent.fallback_map import FallbackMap
from h2df_agent.objective import Objective, ObjectiveConfig
from h2df_agent.observation import GruObserver
from h2df_agent.shield import bound_and_rate_limit

Actuation = message_class("h2df_msgs/msg/Actuation")
"""The rosbags Actuation class, for its SOURCE_* and SHIELD_* constants (defined once, in the .msg file)."""

STEADY, TRANSIENT, NEAR_LIMIT = "steady", "transient", "near_limit"
OPERATING_STATES = (STEADY, TRANSIENT, NEAR_LIMIT)
"""The operating states, each with its order of agents."""
MEASURED_ORDERS = {STEADY: ("ppo", "td3"), TRANSIENT: ("td3", "ppo"), NEAR_LIMIT: ("ppo", "td3")}
"""Each state's order of the shipped agents, as measured (above); an order not configured is this one cut to the
configured agents."""
FALLBACK, HOLD = "fallback", "hold"
"""The ``chosen`` names of the two sources that are not agents; no agent may be called so."""

PREDICTED_COST, OPERATING_STATE = "predicted_cost", "operating_state"
ARBITRATIONS = (PREDICTED_COST, OPERATING_STATE)
"""How the cascade orders the agents each cycle (see the module docstring)."""

DEFAULT_MARGIN = 0.1
"""Default margin: a predicted output must stay at most 90 % of its hard limit."""


LOG_ERROR_FLOOR = 0.1
"""In the measured variability, an output below this fraction of its hard limit counts as that fraction."""
SCATTER_IN_UNITS = np.array([o.name == "imep" for o in OUTPUTS])
"""The outputs whose scatter about the model is measured in their own unit, not as a ratio: IMEP, whose
cycle-to-cycle spread in bar is about the same at every load (its coefficient of variation falls as the load
rises), so that a ratio measured at 1.5 bar would be several times the one at 9 bar, near its limit. NOx, soot and
MPRR scatter in proportion to their level (log-normal) and are measured as ratios."""


def output_ceiling(margin: float) -> np.ndarray:
    """(4,) the highest output a prediction may reach with ``margin``: ``(1 - margin) x`` each hard limit."""
    return (1.0 - margin) * OUTPUT_HARD_LIMITS


@dataclass(frozen=True)
class SelectorConfig:
    """Which agents the selector cascades over, in which order per operating state, and how strictly."""

    agents: tuple[str, ...] = ("ppo", "td3", "ppo_h2")
    """The agents whose candidates are expected every cycle (the order of those no state order names): the shipped
    PPO, TD3 and the hydrogen-leaning PPO (docs/control.md)."""
    arbitration: str = PREDICTED_COST
    """``predicted_cost``: the agents in order of their candidates' predicted cost, cheapest first;
    ``operating_state``: in the order of the operating state (below)."""
    steady_order: tuple[str, ...] | None = None
    """Order of the agents in steady state; ``None``: PPO, TD3 (PPO tracks better there), cut to ``agents``.
    Agents it does not name follow in ``agents`` order; a name that is not in ``agents`` is refused. So for
    the other orders."""
    transient_order: tuple[str, ...] | None = None
    """Order of the agents while the request moves or is not met; ``None``: TD3 (it answers large steps
    better), PPO."""
    near_limit_order: tuple[str, ...] | None = None
    """Order of the agents near an output limit; ``None``: PPO (it tracks better and keeps more margin there),
    TD3."""
    margin: float = DEFAULT_MARGIN
    """A candidate passes only if every output of the GRU's one-step prediction is at most
    ``(1 - margin)`` x its hard limit."""
    variability_z: float = 3.0
    """And only if every predicted output, corrected by the disturbance estimate, times ``exp(variability_z x s)``
    is at most its hard limit, ``s`` the standard deviation of the model's logarithmic error measured on this
    engine (below; IMEP's plus ``variability_z x s``, ``s`` in bar): the engine's cycle-to-cycle variability, which no
    one-step prediction foresees, kept that many of its standard deviations from the hard limit (0: the disturbance
    estimate alone; see the module docstring)."""
    variability_cycles: float = 200.0
    """Time constant [cycles] of that standard deviation: of the exponential means of the error (logarithmic,
    measured over predicted output; IMEP's measured minus predicted) and of its square, each corrected for its
    start."""
    transient_step_bar: float = 0.2
    """Transient when the request changes by more than this from cycle k to k+1 [bar]."""
    transient_error_bar: float = 0.6
    """Transient when the request for k+1 differs from the IMEP measured in k by more than this [bar]."""
    near_limit_fraction: float = 0.9
    """Near a limit when an output (measured in k, or predicted for k+1 with the last actuation held) is
    above this fraction of its soft limit."""
    refine: bool = True
    """Refine the chosen agent's candidate: apply the cheapest of it and its neighbours (below) by the same
    predicted cost, a neighbour paying for its distance from the agent's choice (see the module docstring)."""
    refine_actuators: tuple[str, ...] = ("doi_main", "doi_h2")
    """The actuators the neighbours move: each alone, and all of them together in the same direction (the two
    injectors, which set the load)."""
    refine_steps: tuple[float, ...] = (0.1, 0.25, 0.5, 1.0, 2.0)
    """The sizes of the neighbours' moves from the agent's candidate, in units of each actuator's rate limit,
    each taken up and down (then kept within the bounds and the rate limit from the applied actuation)."""
    disturbance_cycles: float = 20.0
    """Time constant [cycles] of the disturbance estimate that corrects every prediction's cost: the exponential
    mean of measured minus predicted outputs (1: the last cycle's error alone); also of the tracking error that
    tells a held offset (below)."""
    offset_error_bar: float = 0.1
    """A held offset: in steady state, the tracking error's exponential mean (request minus measured IMEP, over
    ``disturbance_cycles``) beyond this [bar]."""
    offset_horizon_cycles: float = 3.0
    """While an offset is held, the change of each of ``offset_actuators`` is charged 1/this in the predicted cost
    (1: never discounted): the move that removes the offset keeps paying off while the request holds, where a
    one-cycle cost would charge it in full against one cycle's gain (see the module docstring)."""
    offset_actuators: tuple[str, ...] = ("doi_main", "p2m", "soi_main")
    """The actuators whose change is discounted while an offset is held; hydrogen's is not (its change weight is
    what keeps the hydrogen injector from chattering)."""
    in_model_range: tuple[str, ...] = ("p2m",)
    """The actuators every applied actuation keeps within the range of the data the observer model was fitted on
    (:attr:`GruPlant.fitted_input_range <h2df_plant.gru.GruPlant.fitted_input_range>`; none for a model whose range
    is not known), as bounds inside the actuators' own: outside it the model's predictions, which the ranking and
    the limit check trust, are extrapolations. P2M, which the agents otherwise walk below the data (see the module
    docstring); the injectors leave it at the lowest loads asked for, which lie below the data too."""

    def __post_init__(self) -> None:
        for state in OPERATING_STATES:
            if getattr(self, f"{state}_order") is None:   # the measured order, cut to the agents
                measured = tuple(a for a in MEASURED_ORDERS[state] if a in self.agents)
                object.__setattr__(self, f"{state}_order", measured)
        for name in ("agents", *(f"{state}_order" for state in OPERATING_STATES)):
            value = getattr(self, name)
            if isinstance(value, str) or not all(isinstance(a, str) and a for a in value):
                raise ValueError(f"{name} must be a list of agent names, got {value!r}")
            if len(set(value)) != len(value):
                raise ValueError(f"{name} names an agent twice: {list(value)}")
            object.__setattr__(self, name, tuple(value))
        reserved = sorted({FALLBACK, HOLD} & set(self.agents))
        if reserved:
            raise ValueError(f"agents may not be called {', '.join(reserved)}: those names mean the selector's "
                             "own sources")
        for state in OPERATING_STATES:
            if unknown := [a for a in getattr(self, f"{state}_order") if a not in self.agents]:
                raise ValueError(f"{state}_order names {', '.join(unknown)}, which is not among the agents "
                                 f"[{', '.join(self.agents)}]: name configured agents only, or add it to agents")
        if self.arbitration not in ARBITRATIONS:
            raise ValueError(f"arbitration is {self.arbitration!r}; choose one of {', '.join(ARBITRATIONS)}")
        for name in ("refine_actuators", "offset_actuators", "in_model_range"):
            object.__setattr__(self, name, _actuator_names(name, getattr(self, name)))
        object.__setattr__(self, "refine_steps", tuple(float(step) for step in self.refine_steps))
        if not all(math.isfinite(step) and step > 0.0 for step in self.refine_steps):
            raise ValueError(f"refine_steps must be positive numbers (rate limits), got {list(self.refine_steps)}")
        for name in ("disturbance_cycles", "offset_horizon_cycles", "variability_cycles"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 1.0):
                raise ValueError(f"{name} must be at least 1 cycle, got {getattr(self, name)}")
        if not (math.isfinite(self.margin) and 0.0 <= self.margin < 1.0):
            raise ValueError(f"margin must be in [0, 1), got {self.margin}")
        if not (math.isfinite(self.variability_z) and self.variability_z >= 0.0):
            raise ValueError(f"variability_z must be a number of standard deviations, 0 or more, got "
                             f"{self.variability_z}")
        for name in ("transient_step_bar", "transient_error_bar", "near_limit_fraction", "offset_error_bar"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a positive number, got {value}")

    def order(self, state: str) -> tuple[str, ...]:
        """The agents in cascade order for operating ``state``."""
        named = getattr(self, f"{state}_order")
        return (*named, *(a for a in self.agents if a not in named))


def _actuator_names(name: str, value) -> tuple[str, ...]:
    """``value`` as a tuple of distinct actuator names; ``ValueError`` naming the field ``name`` otherwise."""
    if isinstance(value, str) or len(set(value)) != len(value):
        raise ValueError(f"{name} must be a list of distinct actuator names, got {value!r}")
    if unknown := [a for a in value if a not in ACTUATOR_NAMES]:
        raise ValueError(f"{name} names {', '.join(map(str, unknown))}; the actuators are {', '.join(ACTUATOR_NAMES)}")
    return tuple(value)


@dataclass(frozen=True)
class EngineInput:
    """Engine cycle k as the selector needs it (the content of an ``EngineCycle`` message)."""

    cycle: int
    """Cycle counter k."""
    outputs: np.ndarray
    """(4,) IMEP [bar], NOx [ppm], soot [mg/m^3], MPRR [bar/deg] measured in k."""
    applied: np.ndarray
    """(4,) the actuation applied in k, message units: the shield's starting point for k+1."""
    stale: bool = False
    """The source had no fresh measurement (``EngineCycle.STATUS_STALE``)."""

    @functools.cached_property
    def problem(self) -> str:
        """Why the cycle cannot be used (``"stale"``, ``"non-finite"``), or ``""`` if it can (found once: every
        input of the cycle asks)."""
        if self.stale:
            return "stale"
        if not (np.isfinite(self.outputs).all() and np.isfinite(self.applied).all()):
            return "non-finite"
        return ""


@dataclass(frozen=True)
class Decision:
    """The actuation for cycle k+1 and why: what ``Actuation`` and ``SelectorStatus`` carry."""

    cycle: int
    """The cycle the actuation is for, k+1."""
    answers_cycle: int
    """The engine cycle it answers, k."""
    actuation: np.ndarray
    """(4,) the actuation to apply, message units: within the bounds and rate limits."""
    source: int
    """``Actuation.SOURCE_*``."""
    chosen: str
    """The chosen agent's name, ``"fallback"`` or ``"hold"``."""
    leader: str
    """The source the cascade tried first (an agent, or ``"fallback"`` when no agent was tried)."""
    reason: str
    """Why, in words, e.g. ``"ppo late; td3 passed"``."""
    operating_state: str
    """The operating state that set the order (``""`` when none was determined: no request, invalid cycle)."""
    candidates: tuple[str, ...]
    """The agents considered, in cascade order."""
    rejections: tuple[str, ...]
    """Per agent in ``candidates``: ``""`` if accepted or not reached, else why it was rejected."""
    predicted: np.ndarray
    """(4,) the GRU's one-step prediction of k+1 under ``actuation`` (NaN when there is none)."""
    shield_flags: int
    """``Actuation.SHIELD_*`` bits: what the shield changed or rejected in this cycle."""
    interventions: int
    """Shield interventions in this cycle: rejected candidates, plus a clip and a rate limit of the applied."""
    reference_bar: float
    """The load request for k+1 the decision was made for (NaN for a hold without one)."""
    costs: tuple[float, ...] = ()
    """Per agent in ``candidates``: the predicted cost of its candidate (NaN: none offered, or not finite)."""
    agent: str = field(init=False)
    """The chosen agent's name, ``""`` unless ``source`` is ``SOURCE_AGENT`` (the ``Actuation.agent`` field)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "agent", self.chosen if self.source == Actuation.SOURCE_AGENT else "")


def operating_state(config: SelectorConfig, measured: np.ndarray, predicted_hold: np.ndarray,
                    reference_next: float, reference_now: float) -> str:
    """The operating state of cycle k (see the module docstring): ``near_limit``, ``transient`` or ``steady``.

    ``measured`` (4,) are the outputs of k, ``predicted_hold`` (4,) the
    prediction of k+1 with the last actuation held (NaN: not known),
    ``reference_next`` and ``reference_now`` the requests for k+1 and k [bar].
    """
    near = config.near_limit_fraction * OUTPUT_SOFT_LIMITS
    if np.any(measured > near) or np.any(predicted_hold > near):
        return NEAR_LIMIT
    if (abs(reference_next - reference_now) > config.transient_step_bar
            or abs(reference_next - measured[0]) > config.transient_error_bar):
        return TRANSIENT
    return STEADY


def model_range_bounds(actuators: tuple[str, ...], model: GruPlant) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (4,): the actuators' bounds, those of ``actuators`` narrowed to ``model``'s fitted range
    where it has one (:attr:`SelectorConfig.in_model_range`)."""
    lower, upper = ACTUATOR_LOWER.copy(), ACTUATOR_UPPER.copy()
    fitted = model.fitted_input_range
    if fitted is not None:
        narrowed = np.array([name in actuators for name in ACTUATOR_NAMES])
        lower[narrowed] = np.maximum(lower, fitted[0][:len(lower)])[narrowed]
        upper[narrowed] = np.minimum(upper, fitted[1][:len(upper)])[narrowed]
    return lower, upper


def refinement_moves(config: SelectorConfig) -> np.ndarray:
    """(m, 4) the moves from the chosen agent's candidate that the refinement tries (message units): each of
    ``config.refine_actuators`` alone, then all of them together, by each of ``config.refine_steps`` rate limits,
    up and down; none when refinement is off."""
    if not config.refine:
        return np.zeros((0, len(ACTUATOR_NAMES)))
    masks = [np.array([name == a for name in ACTUATOR_NAMES], dtype=float) for a in config.refine_actuators]
    if len(masks) > 1:
        masks.append(np.sum(masks, axis=0))
    return np.array([sign * step * mask * ACTUATOR_MAX_STEP for mask in masks for step in config.refine_steps
                     for sign in (1.0, -1.0)])


def describe_move(move: np.ndarray) -> str:
    """A refinement's move in rate limits, in words, e.g. ``"doi_main -1, doi_h2 -1 rate limits"``."""
    steps = move / ACTUATOR_MAX_STEP
    return ", ".join(f"{name} {step:+.3g}" for name, step in zip(ACTUATOR_NAMES, steps) if step) + " rate limits"


_CLIP_AND_RATE = (Actuation.SHIELD_CLIPPED_BOUNDS, Actuation.SHIELD_RATE_LIMITED)
_NO_PREDICTION = np.full(len(OUTPUTS), np.nan)


@dataclass(frozen=True)
class _Evaluation:
    """One agent's candidate weighed in one cycle: what :meth:`Selector.decide` needs of it."""

    offered: np.ndarray
    """(4,) the candidate as it arrived."""
    actuation: np.ndarray | None
    """(4,) after the shield; ``None``: not finite."""
    flags: int
    """The shield's ``SHIELD_*`` bits for it."""
    predicted: np.ndarray
    """(4,) the one-step prediction of k+1 under ``actuation``."""
    cost: float
    """Its predicted cost, its change counted from the applied actuation (``inf``: not finite)."""
    violation: str
    """``""`` if the prediction passes the limit check, else why not."""
    refined: tuple[np.ndarray, np.ndarray] | None
    """The cheaper neighbour that the refinement applies if it is chosen, with its prediction; ``None``: none."""


@dataclass
class _Cycle:
    """What every candidate of one valid engine cycle is weighed against, with the candidates weighed so far."""

    engine: EngineInput
    reference: float
    """The request for k+1 [bar]."""
    force: str
    """The force the cycle was weighed with."""
    base: np.ndarray
    """(4,) the actuation applied in k."""
    fallback: np.ndarray
    """(4,) the fallback map's actuation for the request, after the shield."""
    fallback_flags: int
    """The shield's ``SHIELD_*`` bits for it."""
    predicted_fallback: np.ndarray
    """(4,) the one-step prediction of k+1 under ``fallback``."""
    state: str
    """The operating state (from the measured outputs and the prediction with ``base`` held)."""
    held_offset: bool
    """A held offset discounts the change of the offset actuators (``change_scale``)."""
    change_scale: np.ndarray | None
    """(4,) the factors of each actuator's change weight while an offset is held; ``None``: none."""
    evaluations: dict[str, _Evaluation] = field(default_factory=dict)
    """Agent -> its candidate weighed."""


_REWARD = ObjectiveConfig()
SELECTOR_OBJECTIVE = replace(_REWARD, r_actuators=(10.0 * _REWARD.r_actuators[0], *_REWARD.r_actuators[1:]))
"""The weights of the predicted cost: the training reward's, the diesel injector's effort weight tenfold (that of
``docs/policies/ppo_h2.yaml``). With the reward's own, a hold at 7.3 bar went to whichever agent the one-step cost
favoured by a hair, and the agent holding 0.43 ms of diesel met a step down to 3 bar 20 cycles later than the one
holding 0.29 (docs/control.md, "The hydrogen injector's dead zone")."""


class Selector:
    """The cascade over ``config.agents`` with the shield, the GRU's one-step check and the fallback map.

    ``observer_model`` is the GRU plant model that predicts; ``fallback_map``
    the safe map; ``objective`` the weights of the predicted cost. One instance follows one engine: call
    :meth:`decide` once per engine cycle, in cycle order.
    """

    def __init__(self, config: SelectorConfig, observer_model: GruPlant, fallback_map: FallbackMap,
                 objective: ObjectiveConfig = SELECTOR_OBJECTIVE) -> None:
        self.config = config
        self.fallback_map = fallback_map
        self.observer = GruObserver(observer_model, 1)
        self._objective = Objective(objective)
        self._ceiling = output_ceiling(config.margin)
        self._limit = self._ceiling                    # the ceiling tightened by the measured variability
        self._error_moments = np.zeros((2, len(OUTPUTS)))   # exponential means of the error (logarithmic, IMEP's
        self._error_weight = 0.0                       # in bar) and of its square, their weight: 1 - (1 - 1/N)^cycles
        self._force = ""
        self._synced_cycle: int | None = None         # the engine cycle the observer was last stepped with
        self._last_actuation: np.ndarray | None = None  # what the last decision applied
        self._last_reference: float | None = None     # the request of the last decision
        self._offset = np.zeros(len(OUTPUTS))          # the disturbance estimate: measured minus predicted, averaged
        self._neighbours = refinement_moves(config)    # (m, 4) the refinement's moves from the agent's candidate
        self._tracking_error = 0.0                     # request minus measured IMEP, averaged (a held offset)
        self._offset_change_scale = np.array([1.0 / config.offset_horizon_cycles if name in config.offset_actuators
                                              else 1.0 for name in ACTUATOR_NAMES])
        self._prepared: _Cycle | None = None           # the pending cycle weighed ahead of its decision (prepare)
        self.bounds = model_range_bounds(config.in_model_range, observer_model)   # (lower, upper) of what is applied

    @property
    def force(self) -> str:
        """``""`` (the cascade decides), an agent's name or ``"fallback"``: the one source tried."""
        return self._force

    @force.setter
    def force(self, name: str) -> None:
        allowed = ("", *self.config.agents, FALLBACK)
        if name not in allowed:
            raise ValueError(f"force={name!r} is neither a configured agent ({', '.join(self.config.agents) or 'none'})"
                             f" nor 'fallback'; use one of those, or '' to let the cascade decide")
        self._force = name

    def observe(self, engine: EngineInput) -> None:
        """Step the GRU observer with engine cycle k as soon as it is measured, before the candidates for k+1 came:
        the decision then does not wait for it. :meth:`decide` calls it too; a cycle observed already is not stepped
        again."""
        if not engine.problem and engine.cycle != self._synced_cycle:
            self._track(engine)

    def decide(self, engine: EngineInput, reference: float | None,
               candidates: Mapping[str, np.ndarray]) -> Decision:
        """The actuation for cycle ``engine.cycle + 1`` and why.

        ``reference`` is the load request for k+1 [bar] (``None`` or NaN: not
        here); ``candidates`` maps agent names to the actuation (4,) each
        offered for k+1 in time (a configured agent without one is "late";
        names that are not configured are ignored).
        """
        problem = engine.problem
        if problem:
            self._synced_cycle = None
            base = self._last_actuation
        else:
            base = clip_to_bounds(np.asarray(engine.applied, dtype=float))
            self.observe(engine)
        reference = self._request(reference)
        if reference is None:
            decision = self._hold(engine, base, problem)
        elif problem:
            decision = self._fallback_on_bad_input(engine, base, reference, problem)
        else:
            decision = self._cascade(engine, base, reference, candidates)
        if reference is not None:
            self._last_reference = reference
        self._last_actuation = decision.actuation
        self._prepared = None
        return decision

    def prepare(self, engine: EngineInput, reference: float | None, candidates: Mapping[str, np.ndarray], *,
                request_awaited: bool = True) -> None:
        """Do ahead of :meth:`decide` what it will need of these inputs while the rest is still to come: step the
        observer with ``engine`` and, once there is a request, weigh the held and the fallback actuations and each
        candidate in ``candidates`` (as :meth:`decide` takes them). While the decision waits for the request for
        k+1 (``request_awaited``), only that one counts (``reference`` finite): the last request, which
        :meth:`decide` stands in for a missing one, would be weighed in vain when the awaited one differs. The
        decision on the same ``engine`` (the same object), request and force is the one :meth:`decide` makes without
        it, with less left to do; a candidate that changed is weighed again."""
        self.observe(engine)
        if not request_awaited:
            reference = self._request(reference)
        if engine.problem or reference is None or not math.isfinite(reference):
            return
        cycle = self._cycle(engine, clip_to_bounds(np.asarray(engine.applied, dtype=float)), reference)
        for name in self.config.agents:
            if name in candidates:
                self._evaluate(cycle, name, np.asarray(candidates[name], dtype=float))

    def _request(self, reference: float | None) -> float | None:
        """The request for k+1: ``reference``, or the last one when it is missing (``None``, NaN)."""
        return reference if reference is not None and math.isfinite(reference) else self._last_reference

    def _track(self, engine: EngineInput) -> None:
        """Step the observer with cycle k, or resynchronise it from k after a gap or an invalid cycle."""
        applied, imep = np.asarray(engine.applied, dtype=float)[None], np.array([engine.outputs[0]], dtype=float)
        if self._synced_cycle is not None and engine.cycle == self._synced_cycle + 1:
            self.observer.step(applied, imep)
            measured, predicted = np.asarray(engine.outputs, dtype=float), self.observer.prediction[0]   # of k
            self._offset += (measured - predicted - self._offset) / self.config.disturbance_cycles
            self._track_variability(measured, predicted)
            if self._last_reference is not None:   # the request cycle k was decided for
                self._tracking_error += (self._last_reference - imep[0] - self._tracking_error) / \
                    self.config.disturbance_cycles
        else:
            self.observer.resync(applied, imep)
            self._offset = np.zeros(len(OUTPUTS))
            self._tracking_error = 0.0
        self._synced_cycle = engine.cycle
        allowance = self.config.variability_z * self.variability
        self._limit = np.minimum(self._ceiling, np.where(SCATTER_IN_UNITS, OUTPUT_HARD_LIMITS - allowance,
                                                         OUTPUT_HARD_LIMITS * np.exp(-allowance)) - self._offset)

    def _track_variability(self, measured: np.ndarray, predicted: np.ndarray) -> None:
        """Add cycle k's error to the measured variability: logarithmic (measured over predicted), IMEP's measured
        minus predicted (:data:`SCATTER_IN_UNITS`). In a ratio, outputs below a tenth of their hard limit count as
        that tenth: far from a limit, a ratio of small numbers says nothing about it."""
        floor = LOG_ERROR_FLOOR * OUTPUT_HARD_LIMITS
        error = np.where(SCATTER_IN_UNITS, measured - predicted,
                         np.log(np.maximum(measured, floor) / np.maximum(predicted, floor)))
        rate = 1.0 / self.config.variability_cycles
        self._error_moments += rate * (np.array([error, error * error]) - self._error_moments)
        self._error_weight += rate * (1.0 - self._error_weight)

    @property
    def variability(self) -> np.ndarray:
        """(4,) the standard deviation of the model's error measured so far (zero before a cycle was predicted),
        logarithmic, IMEP's in bar: the engine's cycle-to-cycle scatter about what the model predicts."""
        if self._error_weight == 0.0:
            return np.zeros(len(OUTPUTS))
        mean, square = self._error_moments / self._error_weight
        return np.sqrt(np.maximum(square - mean * mean, 0.0))

    @property
    def disturbance(self) -> np.ndarray:
        """(4,) the disturbance estimate: measured minus predicted outputs, an exponential mean over
        ``disturbance_cycles`` (zero after a resynchronisation)."""
        return self._offset

    @property
    def limit(self) -> np.ndarray:
        """(4,) the highest output a candidate's (uncorrected) prediction may reach now: the ceiling of the margin,
        and the hard limit less the disturbance estimate and the measured variability's allowance."""
        return self._limit

    def _cost(self, actuation: np.ndarray, predicted: np.ndarray, previous: np.ndarray, reference: float,
              change_scale: np.ndarray | None) -> np.ndarray:
        """(m,) the predicted cost of each of m actuations (m, 4) with its one-step prediction ``predicted`` (m, 4):
        the negative of the training reward without the staging bonus, for the outputs corrected by the disturbance
        estimate and the request ``reference``, the change measured from ``previous`` (1 or m, 4) with each
        actuator's weight times ``change_scale`` (4,) if given."""
        return self._objective.cost(reference, predicted + self._offset, actuation, previous, change_scale)

    def _predict(self, actuation: np.ndarray) -> np.ndarray:
        """The observer's one-step prediction (m, 4) for each of m actuations (m, 4), in one batched call."""
        observer = self.observer
        return observer.plant.step(actuation, observer.imep_prev, observer.hidden)[0]

    def _violation(self, predicted: np.ndarray) -> str:
        """``""`` if every predicted output is within :attr:`limit`, else which are not, in words."""
        above = [f"{o.name} {y:.4g} > {c:.4g} {o.unit}" for o, y, c in zip(OUTPUTS, predicted, self._limit)
                 if not y <= c]
        return "predicted " + ", ".join(above) if above else ""

    def _hold(self, engine: EngineInput, base: np.ndarray | None, problem: str) -> Decision:
        """No load request yet: hold the last applied actuation (the base calibration if none is known)."""
        actuation = base if base is not None else BASE_CALIBRATION.copy()
        predicted = _NO_PREDICTION if problem else self._predict(actuation[None])[0]
        flags = Actuation.SHIELD_STALE_INPUT if problem else 0
        why = "no load request yet" + (f", engine cycle {engine.cycle} {problem}" if problem else "")
        return Decision(cycle=engine.cycle + 1, answers_cycle=engine.cycle, actuation=actuation,
                        source=Actuation.SOURCE_HOLD, chosen=HOLD, leader="", reason=f"{why}: hold",
                        operating_state="", candidates=(), rejections=(), predicted=predicted, shield_flags=flags,
                        interventions=0, reference_bar=math.nan)

    def _fallback_on_bad_input(self, engine: EngineInput, base: np.ndarray | None, reference: float,
                               problem: str) -> Decision:
        """A stale or invalid engine cycle: the fallback, rate-limited from the last decision, no prediction."""
        wanted = self.fallback_map.actuation(reference)
        if base is None:
            actuation, flags = wanted, 0
        else:
            shielded = bound_and_rate_limit(wanted, base, self.bounds)
            actuation, flags = shielded.actuation, int(shielded.flags)
        flags |= Actuation.SHIELD_STALE_INPUT
        return Decision(cycle=engine.cycle + 1, answers_cycle=engine.cycle, actuation=actuation,
                        source=Actuation.SOURCE_FALLBACK, chosen=FALLBACK, leader=FALLBACK,
                        reason=f"engine cycle {engine.cycle} {problem}: fallback", operating_state="",
                        candidates=(), rejections=(), predicted=_NO_PREDICTION, shield_flags=flags,
                        interventions=sum(bool(flags & bit) for bit in _CLIP_AND_RATE), reference_bar=reference)

    def _cycle(self, engine: EngineInput, base: np.ndarray, reference: float) -> _Cycle:
        """What every candidate of this valid engine cycle is weighed against (kept until the decision; made once)."""
        cycle = self._prepared
        if cycle is not None and cycle.engine is engine and cycle.reference == reference and \
                cycle.force == self._force:
            return cycle
        fallback = bound_and_rate_limit(self.fallback_map.actuation(reference), base, self.bounds)
        predicted = self._predict(np.array([base, fallback.actuation]))   # holding, and the fallback
        reference_now = self._last_reference if self._last_reference is not None else reference
        state = operating_state(self.config, engine.outputs, predicted[0], reference, reference_now)
        costs_decide = self.config.arbitration == PREDICTED_COST or len(self._neighbours) > 0
        held_offset = (costs_decide and not self._force and state == STEADY
                       and abs(self._tracking_error) > self.config.offset_error_bar
                       and self.config.offset_horizon_cycles > 1.0 and bool(self.config.offset_actuators))
        self._prepared = _Cycle(engine=engine, reference=reference, force=self._force, base=base,
                                fallback=fallback.actuation, fallback_flags=int(fallback.flags),
                                predicted_fallback=predicted[1], state=state,
                                held_offset=held_offset,
                                change_scale=self._offset_change_scale if held_offset else None)
        return self._prepared

    def _evaluate(self, cycle: _Cycle, name: str, offered: np.ndarray) -> _Evaluation:
        """Agent ``name``'s candidate ``offered`` (4,) in ``cycle``: shielded, predicted, costed, checked and its
        refinement (made once per candidate)."""
        known = cycle.evaluations.get(name)
        if known is not None and np.array_equal(known.offered, offered):
            return known
        if not np.isfinite(offered).all():
            evaluation = _Evaluation(offered, None, 0, _NO_PREDICTION, math.inf, "", None)
        else:
            shielded = bound_and_rate_limit(offered, cycle.base, self.bounds)
            actuation = shielded.actuation
            # The candidate and its neighbours (each within the bounds and the rate limit from the applied
            # actuation) in one prediction, costed with the change from the candidate, which its neighbours are
            # weighed against; the cost that ranks the agents adds the candidate's change from the applied one.
            tried = np.vstack([actuation, limit_rate(clip_to_bounds(actuation + self._neighbours, *self.bounds),
                                                     cycle.base)])
            predicted = self._predict(tried)
            costs = self._cost(tried, predicted, actuation[None], cycle.reference, cycle.change_scale)
            cost = costs[0] - self._objective.change_term(actuation[None], cycle.base[None], cycle.change_scale)[0]
            refined = None
            if len(self._neighbours):
                passes = np.all(predicted <= self._limit, axis=1)   # the check of _violation, every row at once
                refinement = np.where(passes, costs, np.inf)
                best = int(np.argmin(refinement))
                if best != 0 and refinement[best] < refinement[0]:
                    refined = (tried[best], predicted[best])
            evaluation = _Evaluation(offered, actuation, int(shielded.flags), predicted[0], float(cost),
                                     self._violation(predicted[0]), refined)
        cycle.evaluations[name] = evaluation
        return evaluation

    def _cascade(self, engine: EngineInput, base: np.ndarray, reference: float,
                 candidates: Mapping[str, np.ndarray]) -> Decision:
        """A valid engine cycle with a request: the agents in order, then the fallback."""
        cycle = self._cycle(engine, base, reference)
        evaluated = {name: self._evaluate(cycle, name, np.asarray(candidates[name], dtype=float))
                     for name in self.config.agents if name in candidates}
        cost = {name: e.cost for name, e in evaluated.items() if e.actuation is not None}
        if self._force:
            order = () if self._force == FALLBACK else (self._force,)
        elif self.config.arbitration == PREDICTED_COST:   # cheapest first; those without a finite candidate last
            order = tuple(sorted(self.config.agents, key=lambda name: cost.get(name, math.inf)))
        else:
            order = self.config.order(cycle.state)

        flags, rejections, notes, chosen = 0, [], [], None
        for name in order:
            if chosen is not None:
                rejections.append("")
                continue
            if name not in evaluated:
                why, bit = "late", Actuation.SHIELD_LATE
            elif name not in cost:
                why, bit = "non-finite", Actuation.SHIELD_NON_FINITE
            else:
                why, bit = evaluated[name].violation, Actuation.SHIELD_PREDICTED_VIOLATION
            if why:
                flags |= bit
                notes.append(f"{name} {why}")
            else:
                chosen = name
                notes.append(f"{name} passed")
            rejections.append(why)

        interventions = sum(1 for why in rejections if why)
        if chosen is None:
            source, chosen = Actuation.SOURCE_FALLBACK, FALLBACK
            actuation, applied_prediction, applied_flags = cycle.fallback, cycle.predicted_fallback, \
                cycle.fallback_flags
            violation = self._violation(applied_prediction)
            if violation:
                flags |= Actuation.SHIELD_PREDICTED_VIOLATION
                notes.append(f"fallback {violation}, applied anyway (the safe map)")
            else:
                notes.append("fallback" if order or self._force else "no agents configured: fallback")
        else:
            source, evaluation = Actuation.SOURCE_AGENT, evaluated[chosen]
            actuation, applied_prediction, applied_flags = evaluation.actuation, evaluation.predicted, \
                evaluation.flags
            if evaluation.refined is not None and not self._force:
                actuation, applied_prediction = evaluation.refined
                notes.append(f"refined by {describe_move(actuation - evaluation.actuation)}")
        if cycle.held_offset and source == Actuation.SOURCE_AGENT:   # it ranked and refined what is applied
            notes.append(f"offset {self._tracking_error:+.2f} bar held: {', '.join(self.config.offset_actuators)} "
                         f"changes charged 1/{self.config.offset_horizon_cycles:g}")
        flags |= applied_flags
        interventions += sum(bool(applied_flags & bit) for bit in _CLIP_AND_RATE)
        if self._force:
            flags |= Actuation.SHIELD_FORCED
            notes[0] = f"forced: {notes[0]}"
        return Decision(cycle=engine.cycle + 1, answers_cycle=engine.cycle, actuation=actuation,
                        source=source, chosen=chosen, leader=order[0] if order else FALLBACK,
                        reason="; ".join(notes), operating_state=cycle.state, candidates=tuple(order),
                        rejections=tuple(rejections), predicted=applied_prediction, shield_flags=flags,
                        interventions=interventions, reference_bar=reference,
                        costs=tuple(cost.get(name, math.nan) for name in order))
