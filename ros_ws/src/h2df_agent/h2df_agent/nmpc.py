"""The GRU-based nonlinear MPC of the public H2DF NMPC (``H2dfDeepMpc``), in CasADi: the baseline of the comparison.

The formulation is the public code's (``construct_C2C_NMPC_H2DF_LSTM_GRU.m``
and its defaults in ``run_SS_H2DF_control.m``), in its scaled units: every
signal as ``(x - scale_mean) / scale_std`` with the published scaling of
``h2df_common.signals``. After engine cycle k, with horizon N = 3::

    state      x_i = [h_i, u_i, y_i]: the GRU's hidden state, the controls applied in cycle k+i, its outputs;
               x_0 = [the GRU observer's state after k, the actuation applied in k, the outputs measured in k]
    decisions  du_0..du_{N-1}, the control increments, and a slack s_i >= 0 per output and predicted cycle
    dynamics   u_{i+1} = u_i + du_i;  (y_{i+1}, h_{i+1}) = GRU(u_{i+1}, IMEP of y_i, h_i)
    objective  sum_{i=1..N} 1/2 |u_i - u_ref|^2_Wu + 1/2 |y_i - y_ref|^2_Wy      (y_ref: the load request for
               + sum_{i=0..N-1} 1/2 |du_i|^2_Wdu                                   cycle k+1 in IMEP; u_ref and
               + sum_{i=1..N} z' s_i + 1/2 Z |s_i|^2                                the other outputs: 0)
    subject to |du_i| <= the per-cycle rate limits, lower <= u_i <= upper (actuator bounds),
               y_i <= the hard output limits, soft_lower - s_i <= y_i <= soft limit + s_i

The cost is acados' ``linear_ls`` (with its factor 1/2) on ``[u, y, du]`` of
stages 0..N-1 and ``[u, y]`` of the terminal stage; the stage-0 terms that
depend on x_0 alone are constants and left out. The public code also softens
the actuator bounds and the rate limits with slacks, at exactly the hard
bounds, so those slacks are always zero: they are left out too. The load
request is held over the horizon unless a longer one is given (the public
code holds it).

Solution: the GRU written symbolically (:func:`gru_function`, the same
equations as ``h2df_plant.gru.GruPlant``, with the artifact's own scaling
folded in), the states eliminated (single shooting over the increments, as
acados' full condensing does), and a Gauss-Newton SQP: CasADi's ``sqpmethod``
with the Hessian of the least-squares terms ``J^T W J`` (the public code:
acados SQP, Gauss-Newton, at most 3 iterations, tolerance 1e-4, full steps),
each QP solved by qpOASES; or IPOPT with the exact Hessian, to
convergence (``solver="ipopt"``, a reference). The NLP is built once with the
state and the load request as parameters; each solve starts from the last
solution and its multipliers (warm start, as acados keeps its iterate).
The ReLU layers make the problem piecewise smooth and not convex: where the
iterates cross a kink they can alternate between two nearly equal costs, and
in load transients 3 iterations do not always reach the optimum, so many
solves end at the iteration limit (``Maximum_Iterations_Exceeded``, acados'
status 2) with a usable plan (``docs/nmpc.md`` has the figures). A solve that
fails outright (the hard limits out of reach within the rate limits) still
gives an actuation within the bounds and rate limits.

:class:`GruNmpc` is the controller: it keeps its own GRU observer
(``h2df_agent.observation.GruObserver``, stepped with the applied actuation
and the measured IMEP, as the agents do), so it runs the same in validation
and on the rig.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np
from h2df_plant.gru import GruPlant
from h2df_common.signals import (ACTUATOR_LOWER, ACTUATOR_MAX_STEP, ACTUATOR_UPPER, ACTUATORS, OUTPUT_HARD_LIMITS,
                                OUTPUT_SOFT_LIMITS, OUTPUTS)

from h2df_agent.observation import GruObserver

SOLVERS = ("sqp", "ipopt")
QP_SOLVERS = ("qpoases", "qrqp")

_U_MEAN, _U_STD = np.array([a.scale_mean for a in ACTUATORS]), np.array([a.scale_std for a in ACTUATORS])
_Y_MEAN, _Y_STD = np.array([o.scale_mean for o in OUTPUTS]), np.array([o.scale_std for o in OUTPUTS])
_N_U, _N_Y = len(ACTUATORS), len(OUTPUTS)
_ROUND_OFF = 1e-9
"""Relative margin inside the actuator bounds and rate limits that the actuation is projected into: the plan
meets them to the solver's precision, and this keeps the round-off of the unit conversion from crossing them
(which the shield would count as clipping)."""
_STEP_INSIDE = ACTUATOR_MAX_STEP * (1.0 - _ROUND_OFF)
_LOWER_INSIDE = ACTUATOR_LOWER + _ROUND_OFF * (ACTUATOR_UPPER - ACTUATOR_LOWER)
_UPPER_INSIDE = ACTUATOR_UPPER - _ROUND_OFF * (ACTUATOR_UPPER - ACTUATOR_LOWER)
_QUIET_QP = {"qpoases": {"printLevel": "none"}, "qrqp": {"print_iter": False, "print_header": False}}
"""Options that silence each QP solver's per-iteration printing."""


@dataclass(frozen=True)
class NmpcConfig:
    """The NMPC's formulation and solver; the defaults are the public H2DF NMPC's (weights in scaled units)."""

    horizon: int = 3
    """Predicted cycles N."""
    output_weights: tuple[float, float, float, float] = (3.0, 0.001, 0.001, 0.1)
    """Wy on the scaled [IMEP, NOx, soot, MPRR] against their targets."""
    control_weights: tuple[float, float, float, float] = (0.6e-3, 1e-3, 1e-3, 1e-3)
    """Wu on the scaled [doi_main, p2m, soi_main, doi_h2] against ``control_targets`` ([0.6, 1, 1, 1] x 0.001)."""
    increment_weights: tuple[float, float, float, float] = (0.1, 0.1, 0.1, 0.1)
    """Wdu on the scaled control increments ([1, 1, 1, 1] x 0.1)."""
    slack_linear_weight: float = 1.0
    """z': linear cost per scaled unit of soft-limit violation (acados ``cost_z``)."""
    slack_quadratic_weight: float = 1.0
    """Z: quadratic cost of the scaled soft-limit violation (acados ``cost_Z``)."""
    control_targets: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """u_ref in message units [ms, us, deg, ms]: the public code's zero controls reference."""
    emission_targets: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Targets of [NOx ppm, soot mg/m^3, MPRR bar/deg] in message units (IMEP's is the load request): the
    public code's zeros, pulled towards with the small output weights."""
    soft_lower: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """Lower edge of the soft output band in message units (the upper edge is ``signals``' soft limits): the
    public code's zeros."""
    solver: str = "sqp"
    """``"sqp"``: the Gauss-Newton SQP of the public code; ``"ipopt"``: IPOPT with the exact Hessian (a
    reference solution: give it ``max_iterations`` of a hundred or so)."""
    max_iterations: int = 3
    """Most solver iterations per solve (the public code's 3 SQP iterations)."""
    tolerance: float = 1e-4
    """Stopping tolerance on primal and dual infeasibility (the public code's 1e-4; IPOPT's ``tol``)."""
    qp_solver: str = "qpoases"
    """CasADi QP solver of each SQP iteration: ``"qpoases"`` (an active-set solver for MPC, which acados offers
    too; it prints its licence banner when the NMPC is built) or ``"qrqp"`` (CasADi's own, silent, but some of
    the QPs here take it 100 ms and more). The public code used HPIPM, which CasADi takes only for QPs with the
    stage structure of multiple shooting."""

    def __post_init__(self) -> None:
        for name, size in (("output_weights", _N_Y), ("control_weights", _N_U), ("increment_weights", _N_U),
                           ("control_targets", _N_U), ("emission_targets", _N_Y - 1), ("soft_lower", _N_Y)):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != size:
                raise ValueError(f"{name} needs {size} values, got {getattr(self, name)}")
            object.__setattr__(self, name, values)
        if self.horizon < 1 or self.max_iterations < 1:
            raise ValueError(f"horizon and max_iterations must be at least 1, got {self.horizon} and "
                             f"{self.max_iterations}")
        if self.solver not in SOLVERS or self.qp_solver not in QP_SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)} and qp_solver one of "
                             f"{', '.join(QP_SOLVERS)}, got {self.solver!r} and {self.qp_solver!r}")
        weights = np.array([*self.output_weights, *self.control_weights, *self.increment_weights,
                            self.slack_linear_weight, self.slack_quadratic_weight, self.tolerance])
        if not (np.all(np.isfinite(weights)) and np.all(weights >= 0.0)):
            raise ValueError("the NMPC's weights and tolerance must be finite and not negative")


@dataclass(frozen=True)
class NmpcResult:
    """What one :meth:`GruNmpc.step` gives: the actuation for the next cycle and how the solve went."""

    actuation: np.ndarray
    """(4,) the actuation for cycle k+1, message units: the first planned cycle, within the actuator bounds and
    rate limits (non-finite only where the solver failed numerically)."""
    planned: np.ndarray
    """(N, 4) the planned actuation of cycles k+1..k+N, message units."""
    predicted: np.ndarray
    """(N, 4) the GRU's predicted outputs of cycles k+1..k+N under the plan, message units."""
    solve_s: float
    """Wall time of the solve [s] (the observer step excluded)."""
    iterations: int
    """Solver iterations (SQP or IPOPT)."""
    status: str
    """The solver's return status (``Solve_Succeeded``, ``Maximum_Iterations_Exceeded``, ...)."""
    success: bool
    """Whether the solver converged within its tolerance and iteration limit."""
    cost: float
    """The objective at the solution (scaled units)."""


def gru_step(plant: GruPlant, u: ca.MX, imep_prev: ca.MX, h: ca.MX) -> tuple[ca.MX, ca.MX]:
    """The GRU plant's step on CasADi symbols: ``(y, h_next)`` from ``u`` (4), ``imep_prev`` and ``h``, message units.

    The equations of ``h2df_plant.gru`` (PyTorch's GRU cell, gates r, z, n)
    with the artifact's input and output scaling. MX symbols keep the layers
    as dense matrix products, which evaluate and differentiate faster than
    scalar SX graphs of this size.
    """
    w = plant.weights
    x_offset, x_scale = (np.array([s[f] for s in plant.spec["inputs"]]) for f in ("offset", "scale"))
    y_offset, y_scale = (np.array([s[f] for s in plant.spec["outputs"]]) for f in ("offset", "scale"))
    hidden = plant.hidden_size

    def affine(weight: str, bias: str, x: ca.MX) -> ca.MX:
        return ca.mtimes(ca.DM(w[weight]), x) + w[bias]

    def dense(name: str, x: ca.MX) -> ca.MX:
        return affine(f"{name}.weight", f"{name}.bias", x)

    def relu(x: ca.MX) -> ca.MX:
        return ca.fmax(x, 0.0)

    def sigmoid(x: ca.MX) -> ca.MX:
        return 1.0 / (1.0 + ca.exp(-x))

    x = (ca.vertcat(u, imep_prev) - x_offset) / x_scale
    encoded = relu(dense("fc3", relu(dense("fc2", relu(dense("fc1", x))))))
    input_gates = affine("gru.weight_ih_l0", "gru.bias_ih_l0", encoded)
    hidden_gates = affine("gru.weight_hh_l0", "gru.bias_hh_l0", h)
    r = sigmoid(input_gates[:hidden] + hidden_gates[:hidden])
    z = sigmoid(input_gates[hidden:2 * hidden] + hidden_gates[hidden:2 * hidden])
    n = ca.tanh(input_gates[2 * hidden:] + r * hidden_gates[2 * hidden:])
    h_next = (1.0 - z) * n + z * h
    y = dense("fc6", relu(dense("fc5", relu(dense("fc4", h_next))))) * y_scale + y_offset
    return y, h_next


def gru_function(plant: GruPlant) -> ca.Function:
    """:func:`gru_step` as a CasADi function ``gru(u, imep_prev, h) -> (y, h_next)``, message units."""
    u, imep_prev, h = ca.MX.sym("u", _N_U), ca.MX.sym("imep_prev"), ca.MX.sym("h", plant.hidden_size)
    return ca.Function("gru", [u, imep_prev, h], list(gru_step(plant, u, imep_prev, h)),
                       ["u", "imep_prev", "h"], ["y", "h_next"])


def _scaled_outputs(values) -> np.ndarray:
    return (np.asarray(values, dtype=float) - _Y_MEAN) / _Y_STD


class _Problem:
    """The NLP in scaled units, built once: decision vector ``[du (4N), s (4N)]``, parameters
    ``[h0 (H), u0 (4), imep0 (1), imep_ref (N)]``, constraints ``[u_i (4N), y_i (4N), y_i - s_i, y_i + s_i]``."""

    def __init__(self, plant: GruPlant, config: NmpcConfig) -> None:
        n, hidden = config.horizon, plant.hidden_size
        w = ca.MX.sym("w", 2 * _N_U * n)
        du, slack = ca.reshape(w[:_N_U * n], _N_U, n), ca.reshape(w[_N_U * n:], _N_Y, n)
        p = ca.MX.sym("p", hidden + _N_U + 1 + n)
        h, u, imep = p[:hidden], p[hidden:hidden + _N_U], p[hidden + _N_U]
        reference = p[hidden + _N_U + 1:]

        u_target = (np.array(config.control_targets) - _U_MEAN) / _U_STD
        emission_target = (np.array(config.emission_targets) - _Y_MEAN[1:]) / _Y_STD[1:]
        root = {name: np.sqrt(getattr(config, name))
                for name in ("output_weights", "control_weights", "increment_weights")}
        residuals, controls, outputs = [], [], []
        for i in range(n):
            u = u + du[:, i]
            y_message, h = gru_step(plant, _U_MEAN + _U_STD * u, _Y_MEAN[0] + _Y_STD[0] * imep, h)
            y = (y_message - _Y_MEAN) / _Y_STD
            imep = y[0]
            residuals += [root["control_weights"] * (u - u_target),
                          root["output_weights"] * (y - ca.vertcat(reference[i], emission_target)),
                          root["increment_weights"] * du[:, i]]
            controls.append(u)
            outputs.append(y)
        residual, y_all, s_all = ca.vertcat(*residuals), ca.vertcat(*outputs), ca.vec(slack)
        objective = (0.5 * ca.dot(residual, residual) + config.slack_linear_weight * ca.sum1(s_all)
                     + 0.5 * config.slack_quadratic_weight * ca.sumsqr(s_all))
        constraints = ca.vertcat(*controls, y_all, y_all - s_all, y_all + s_all)
        self.nlp = {"x": w, "p": p, "f": objective, "g": constraints}

        # Gauss-Newton: the least-squares terms' J^T J and the slacks' exact Z; no constraint curvature.
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", constraints.numel())
        jacobian = ca.jacobian(residual, w)
        slack_hessian = ca.diag(ca.vertcat(ca.DM.zeros(_N_U * n), ca.DM.ones(_N_Y * n)))
        self.gauss_newton = ca.Function(
            "nlp_hess_l", [w, p, lam_f, lam_g],
            [lam_f * (ca.mtimes(jacobian.T, jacobian) + config.slack_quadratic_weight * slack_hessian)])

        step = ACTUATOR_MAX_STEP / _U_STD
        self.lbx = np.concatenate([np.tile(-step, n), np.zeros(_N_Y * n)])
        self.ubx = np.concatenate([np.tile(step, n), np.full(_N_Y * n, np.inf)])
        free = np.full(_N_Y * n, -np.inf)
        self.lbg = np.concatenate([np.tile((ACTUATOR_LOWER - _U_MEAN) / _U_STD, n), free, free,
                                   np.tile(_scaled_outputs(config.soft_lower), n)])
        self.ubg = np.concatenate([np.tile((ACTUATOR_UPPER - _U_MEAN) / _U_STD, n),
                                   np.tile(_scaled_outputs(OUTPUT_HARD_LIMITS), n),
                                   np.tile(_scaled_outputs(OUTPUT_SOFT_LIMITS), n), -free])
        self.size = w.numel()
        self.n_constraints = constraints.numel()

    def solver(self, config: NmpcConfig) -> ca.Function:
        """The NLP solver the config names, quiet."""
        if config.solver == "ipopt":
            return ca.nlpsol("nmpc", "ipopt", self.nlp, {
                "ipopt.max_iter": config.max_iterations, "ipopt.tol": config.tolerance, "ipopt.print_level": 0,
                "ipopt.sb": "yes", "print_time": False})
        return ca.nlpsol("nmpc", "sqpmethod", self.nlp, {
            "hess_lag": self.gauss_newton, "max_iter": config.max_iterations, "max_iter_ls": 0,   # full steps
            "tol_pr": config.tolerance, "tol_du": config.tolerance, "qpsol": config.qp_solver,
            "qpsol_options": {**_QUIET_QP[config.qp_solver], "error_on_fail": False}, "error_on_fail": False,
            "print_time": False, "print_header": False, "print_iteration": False, "print_status": False})


class GruNmpc:
    """The GRU NMPC as a controller: after each cycle, the actuation for the next (see the module docstring).

    Call :meth:`step` once per cycle with what the plant published; the
    first call (and any with ``resync=True``, after lost cycles) restarts
    its observer from that cycle.
    """

    def __init__(self, model: GruPlant, config: NmpcConfig = NmpcConfig()) -> None:
        """An NMPC predicting with the GRU ``model`` (also its observer); builds its NLP solver once."""
        self.model, self.config = model, config
        self.observer = GruObserver(model, 1)
        self._problem = _Problem(model, config)
        self._solver = self._problem.solver(config)
        self._synced = False
        self._cold_start()

    def _cold_start(self) -> None:
        """Start the next solve from zero increments and slacks."""
        self._warm = {"x0": np.zeros(self._problem.size), "lam_x0": np.zeros(self._problem.size),
                      "lam_g0": np.zeros(self._problem.n_constraints)}

    def step(self, measured: np.ndarray, applied: np.ndarray, reference: float | Sequence[float],
             resync: bool = False) -> NmpcResult:
        """The actuation for cycle k+1 after cycle k, with the solve's statistics.

        ``measured`` (4,) are the outputs measured in cycle k and ``applied``
        (4,) the actuation applied in it, message units; ``reference`` is the
        load request for cycle k+1 [bar], or those of cycles k+1, k+2, ...
        (the last one given is held to the end of the horizon). Raises
        ``ValueError`` for a non-finite input: drop that cycle and resync at
        the next good one.
        """
        measured = np.asarray(measured, dtype=float)
        applied = np.asarray(applied, dtype=float)
        requests = np.atleast_1d(np.asarray(reference, dtype=float))[:self.config.horizon]
        if not (requests.size and np.isfinite(measured).all() and np.isfinite(applied).all()
                and np.isfinite(requests).all()):
            raise ValueError(f"the NMPC needs finite inputs, got measured {measured}, applied {applied} and "
                             f"reference {requests}: drop this cycle and resync at the next good one")
        if resync or not self._synced:
            self.observer.resync(applied[None], measured[:1])
            self._cold_start()
            self._synced = True
        else:
            self.observer.step(applied[None], measured[:1])
        horizon = self.config.horizon
        requests = np.concatenate([requests, np.full(horizon - len(requests), requests[-1])])
        parameters = np.concatenate([self.observer.hidden[0], (applied - _U_MEAN) / _U_STD,
                                     _scaled_outputs(measured)[:1], (requests - _Y_MEAN[0]) / _Y_STD[0]])

        start = time.perf_counter()
        solution = self._solver(p=parameters, lbx=self._problem.lbx, ubx=self._problem.ubx,
                                lbg=self._problem.lbg, ubg=self._problem.ubg, **self._warm)
        solve_s = time.perf_counter() - start
        stats = self._solver.stats()

        w, g = np.asarray(solution["x"]).ravel(), np.asarray(solution["g"]).ravel()
        increments = w[:_N_U * horizon].reshape(horizon, _N_U)
        planned = applied + np.cumsum(increments * _U_STD, axis=0)   # the plan in message units
        predicted = _Y_MEAN + _Y_STD * g[_N_U * horizon:(_N_U + _N_Y) * horizon].reshape(horizon, _N_Y)
        if np.all(np.isfinite(w)):
            self._warm = {"x0": w, "lam_x0": np.asarray(solution["lam_x"]).ravel(),
                          "lam_g0": np.asarray(solution["lam_g"]).ravel()}
        else:
            self._cold_start()
        inside = np.minimum(np.maximum(planned[0], _LOWER_INSIDE), _UPPER_INSIDE)
        actuation = applied + np.minimum(np.maximum(inside - applied, -_STEP_INSIDE), _STEP_INSIDE)
        return NmpcResult(actuation=actuation, planned=planned, predicted=predicted, solve_s=solve_s,
                          iterations=int(stats.get("iter_count", 0)), status=str(stats["return_status"]),
                          success=bool(stats["success"]), cost=float(solution["f"]))
