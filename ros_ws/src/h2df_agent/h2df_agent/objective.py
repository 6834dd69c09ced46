"""The reward of the paper's Eq. (RewardForm), term by term, batched over n engines.

For one cycle with load request ``ref``, outputs ``y`` = [IMEP, NOx, soot,
MPRR] and applied actuation ``u`` (message units), with ``s(.)`` the published
scaling of ``h2df_common.signals``, ``(x - scale_mean) / scale_std``, and
differences divided by ``scale_std``::

    tracking  = -alpha * (q_tracking * e^2 + q_tracking_abs * |e|),  e = (ref - IMEP) / std_imep
    mprr      = -alpha * q_mprr      * s(MPRR)^2
    emissions = -alpha * q_emissions * (s(NOx)^2 + s(soot)^2)
    effort    = -beta  * sum_i r_i * s(u_i)^2
    change    = -sum_i c_i * ((u_i - u_prev_i) / max_step_i)^2
    staging   = +staging_gain * 10^floor(5 - log10(max(|ref - IMEP|, floor) [Pa]))
    violation = -zeta  * sum_j max(0, y_j - hard_limit_j) / std_j
    total     = the sum of the seven

The change term is not the paper's: it weighs the change of each actuator
from the cycle before in units of its per-cycle rate limit, so that holding
still pays nothing and a swing between the rate limits pays ``c_i`` per cycle,
the most there is. The public NMPC weighs actuation changes in its cost in
the same way; without the term, a policy that swings the injectors
every cycle loses nothing in reward, and injectors and emissions pay for it.

Reading of the staging term. The paper writes
``R^-_t = -0.0025 * 10^floor(5 - log10(dIMEP_t))``, ``dIMEP = |ref - IMEP|`` in
Pa. Taken literally as a reward it would punish good tracking, and tenfold
more per decade of *smaller* error, without bound. Its intent is the
opposite: a bonus that grows tenfold per decade of smaller tracking error
(0.0025 for errors of 0.1..1 bar, 0.025 for 0.01..0.1 bar, ...), which
sharpens tracking where the quadratic tracking term has gone flat. We read
the minus sign as belonging to a cost to be minimised (the reward is its
negative) and implement the bonus. Errors below ``staging_error_floor_bar``
count as that floor, so the bonus is bounded above by :attr:`ObjectiveConfig.staging_cap`
(and an error of zero stays finite); it is positive and falls towards zero
for large errors.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from h2df_common.signals import ACTUATOR_MAX_STEP, ACTUATORS, OUTPUT_HARD_LIMITS, OUTPUTS

PA_PER_BAR = 1e5

_OUTPUT_STD = np.array([o.scale_std for o in OUTPUTS])
# The published scaling of [ref - IMEP (a difference: no offset), NOx, soot, MPRR, the four actuators].
_SCALE_MEAN = np.array([0.0, *(o.scale_mean for o in OUTPUTS[1:]), *(a.scale_mean for a in ACTUATORS)])
_SCALE_STD = np.array([o.scale_std for o in OUTPUTS] + [a.scale_std for a in ACTUATORS])


@dataclass(frozen=True)
class ObjectiveConfig:
    """Weights of the reward. The defaults keep tracking first, and each term's typical size per cycle in a
    known relation to it; figures below are at the data's typical operating point (NOx 600 ppm, soot
    0.3 mg/m^3, MPRR 8 bar/deg).

    The paper gives the staging term's constants but not all weights; these were chosen here.
    """

    alpha: float = 1.0
    """Weight of the output term (tracking, MPRR, emissions) as a whole."""
    q_tracking: float = 100.0
    """Q weight of the squared scaled tracking error: a 1 bar error costs 0.65 per cycle, 0.2 bar 0.026."""
    q_tracking_abs: float = 2.0
    """Weight of the absolute scaled tracking error, beside the paper's square: the square goes flat near zero
    (0.05 bar costs 0.0016), so alone it leaves a policy content with a steady offset of tenths of a bar; the
    absolute term keeps a pull of 0.16 per bar all the way in (0.05 bar costs 0.008 more)."""
    q_mprr: float = 10.0
    """Q weight of squared scaled MPRR: 8 bar/deg costs 0.028, 12 bar/deg 0.068; one bar/deg more at
    8 bar/deg costs as much as going from 0.2 to 0.23 bar tracking error."""
    q_emissions: float = 0.1
    """Q weight of the squared scaled NOx plus squared scaled soot: 600 ppm NOx costs 0.016; soot adds little
    (0.3 mg/m^3 costs 0.0001: its published scale is wide). Five times less than the first choice, 0.5, which
    kept the hydrogen injector where it hardly moves the load, to save NOx, and left the slow diesel injector
    to follow every step (docs/control.md)."""
    beta: float = 1.0
    """Weight of the control-effort term as a whole."""
    r_actuators: tuple[float, float, float, float] = (0.01, 0.01, 0.01, 0.0)
    """R weights of the squared scaled actuators [doi_main, p2m, soi_main, doi_h2]; scaled actuators lie in
    about 0..1, so effort costs at most about 0.03 per cycle: a mild preference for less diesel and lower
    settings that never outweighs tracking. None on hydrogen, the fuel the engine is meant to burn."""
    c_change: tuple[float, float, float, float] = (0.05, 0.01, 0.01, 0.3)
    """C weights of the squared change of each actuator per cycle in units of its rate limit [doi_main, p2m,
    soi_main, doi_h2]. A full-rate swing of DOI H2 costs 0.3 per cycle, as much as a 0.6 bar tracking error:
    more than following cycle-to-cycle variability could gain, little beside the cost of a load step not yet
    met (a 1 bar error costs 0.81). DOI main moves the load six times slower per step and costs less to move;
    the two timings barely move the load."""
    staging_gain: float = 0.0025
    """The paper's constant: the bonus for tracking errors of 0.1 to 1 bar; tenfold per decade below."""
    staging_error_floor_bar: float = 0.01
    """Errors below this count as this: bounds the bonus at ``staging_cap`` (0.25 for 0.01 bar)."""
    zeta: float = 100.0
    """Weight of the L1 penalty on outputs above their hard limits (scaled excess): 1 bar/deg MPRR above
    15 costs 0.73 per cycle, 0.1 bar IMEP above 10 costs 0.81, 100 ppm NOx above 1800 costs 6.7."""

    def __post_init__(self) -> None:
        for name in ("r_actuators", "c_change"):
            object.__setattr__(self, name, tuple(float(r) for r in getattr(self, name)))
            if len(getattr(self, name)) != len(ACTUATORS):
                raise ValueError(f"{name} needs {len(ACTUATORS)} weights (doi_main, p2m, soi_main, doi_h2), "
                                 f"got {len(getattr(self, name))}")
        for field in dataclasses.fields(self):
            values = getattr(self, field.name)
            if any(not np.isfinite(v) or v < 0.0 for v in np.atleast_1d(values)):
                raise ValueError(f"objective weight {field.name} = {values} must be finite and not negative")
        if self.staging_error_floor_bar <= 0.0:
            raise ValueError("staging_error_floor_bar must be above 0 bar (it bounds the staging bonus), "
                             f"got {self.staging_error_floor_bar}")

    @property
    def staging_cap(self) -> float:
        """The largest staging bonus: its value at the error floor."""
        return float(staging_bonus(np.array(self.staging_error_floor_bar), self.staging_gain,
                                   self.staging_error_floor_bar))


def staging_bonus(error_bar: np.ndarray, gain: float, floor_bar: float) -> np.ndarray:
    """The staging bonus ``gain * 10^floor(5 - log10(max(|error|, floor) [Pa]))`` for tracking errors in bar."""
    error_pa = np.maximum(np.abs(error_bar), floor_bar) * PA_PER_BAR
    return gain * np.power(10.0, np.floor(5.0 - np.log10(error_pa)))


@dataclass(frozen=True)
class RewardTerms:
    """Each term of the reward of n engines as it adds to the total (costs negative, the bonus positive).

    ``terms["tracking"]`` is the tracking term of every engine, (n,); the rows
    of ``values`` are the terms in the order of :attr:`NAMES`.
    """

    values: np.ndarray
    """(len(NAMES), n) the terms, row by row."""

    NAMES = ("tracking", "mprr", "emissions", "effort", "staging", "violation", "change", "total")
    """The term names, in order; ``total`` is the sum of the others."""

    def __getitem__(self, name: str) -> np.ndarray:
        """The term ``name`` of every engine, (n,)."""
        return self.values[self.NAMES.index(name)]

    @property
    def total(self) -> np.ndarray:
        """The reward of every engine, (n,)."""
        return self.values[-1]

    def as_dict(self, index: int) -> dict[str, float]:
        """Term name -> value for engine ``index``."""
        return dict(zip(self.NAMES, self.values[:, index].tolist()))


def _scaled(error: np.ndarray, outputs: np.ndarray, actuation: np.ndarray) -> np.ndarray:
    """(n, 8) the scaled [ref - IMEP, NOx, soot, MPRR, doi_main, p2m, soi_main, doi_h2] of n engines."""
    return (np.concatenate([error[:, None], outputs[:, 1:], actuation], axis=1) - _SCALE_MEAN) / _SCALE_STD


class Objective:
    """The reward of n engines per cycle under one :class:`ObjectiveConfig` (see the module docstring)."""

    def __init__(self, config: ObjectiveConfig = ObjectiveConfig()) -> None:
        self.config = config
        alpha, beta = config.alpha, config.beta
        # The four quadratic terms (tracking, mprr, emissions, effort) are the squares of the scaled
        # [ref - IMEP, NOx, soot, MPRR, doi_main, p2m, soi_main, doi_h2] times these weights, one column per term.
        self._quadratic_weights = np.zeros((len(_SCALE_MEAN), 4))
        self._quadratic_weights[0, 0] = -alpha * config.q_tracking
        self._quadratic_weights[3, 1] = -alpha * config.q_mprr
        self._quadratic_weights[1:3, 2] = -alpha * config.q_emissions
        self._quadratic_weights[4:, 3] = -beta * np.array(config.r_actuators)
        self._quadratic_sum = self._quadratic_weights.sum(axis=1)   # the four terms' weights as one
        self._violation_weight = -config.zeta / _OUTPUT_STD
        self._tracking_abs_weight = alpha * config.q_tracking_abs
        self._change_weight = -np.array(config.c_change) / ACTUATOR_MAX_STEP ** 2

    def __call__(self, reference: np.ndarray, outputs: np.ndarray, actuation: np.ndarray,
                 previous: np.ndarray | None = None) -> RewardTerms:
        """The terms for load requests ``reference`` (n,) [bar], ``outputs`` (n, 4) and ``actuation`` (n, 4).

        All in message units; ``outputs`` are the engine's (in the env: the
        true ones, without measurement noise). ``previous`` (n, 4) is the
        actuation of the cycle before (``None``: no change is charged).
        """
        values = np.empty((len(RewardTerms.NAMES), len(outputs)))
        error = reference - outputs[:, 0]
        scaled = _scaled(error, outputs, actuation)
        values[:4] = ((scaled * scaled) @ self._quadratic_weights).T
        values[0] -= self._tracking_abs_weight * np.abs(scaled[:, 0])
        values[4] = staging_bonus(error, self.config.staging_gain, self.config.staging_error_floor_bar)
        np.dot(np.maximum(outputs - OUTPUT_HARD_LIMITS, 0.0), self._violation_weight, out=values[5])
        values[6] = 0.0 if previous is None else self.change_term(actuation, previous)
        np.add.reduce(values[:-1], axis=0, out=values[-1])
        return RewardTerms(values)

    def cost(self, reference: float, outputs: np.ndarray, actuation: np.ndarray, previous: np.ndarray,
             change_scale: np.ndarray | None = None) -> np.ndarray:
        """(n,) the cost (the negative reward) without the staging bonus of ``actuation`` (n, 4) with outputs
        ``outputs`` (n, 4) for one load request ``reference`` [bar], the change from ``previous`` (1 or n, 4)
        weighted as :meth:`change_term` with ``change_scale``: what the selector ranks candidates by. Equals
        ``terms["staging"] - terms.total`` of :meth:`__call__`, without the terms one at a time."""
        scaled = _scaled(reference - outputs[:, 0], outputs, actuation)
        reward = (scaled * scaled) @ self._quadratic_sum
        reward -= self._tracking_abs_weight * np.abs(scaled[:, 0])
        reward += np.maximum(outputs - OUTPUT_HARD_LIMITS, 0.0) @ self._violation_weight
        reward += self.change_term(actuation, previous, change_scale)
        return -reward

    def change_term(self, actuation: np.ndarray, previous: np.ndarray, scale: np.ndarray | None = None
                    ) -> np.ndarray:
        """(n,) the change term (negative) of actuations (n, 4) after ``previous`` (1 or n, 4); ``scale`` (4,), if
        given, multiplies each actuator's change weight."""
        change = actuation - previous
        weight = self._change_weight if scale is None else self._change_weight * scale
        return (change * change) @ weight
