"""The virtual engine: a cycle-level, physically structured model of the H2DF test engine.

A deliberately different model class from the GRU plant model: a few
combustion relations with physical meaning, fitted to Test_502 (``h2df engine
fit``), that stand in for the test bench behind the virtual MABX. Pure NumPy.
Units are those of the ROS messages (``signals.py``): actuation
``u = [doi_main ms, p2m us, soi_main deg bTDC, doi_h2 ms]``, outputs
``y = [imep bar, nox ppm, soot mg/m^3, mprr bar/deg]``. A larger ``soi_main``
is an earlier injection: in Test_502, CA50 comes 0.9 deg earlier per degree
more ``mabx_SOImain``. ``docs/virtual_engine.md`` has the equations with the
fitted values and the fidelity.

One cycle k (``theta`` the thermal state, ``E_ref`` the fuel energy of
``signals.BASE_CALIBRATION``, ``soft(x)`` a smooth ``max(x, 0)`` 0.01 ms wide):

Fuel energy. Both injectors deliver a constant flow once open, after a dead
time (rail and hydrogen supply pressure are constant on the bench). The main
injection's flow varies with its duration (pressure waves in the injector):
a piecewise-linear map with relative slopes between ``MAIN_INJECTOR_KNOTS_MS``
gives its open time at nominal flow, ``t_main``::

    m_main = q_d t_main(doi_main),  m_pilot = q_d soft(doi_pilot - t_d),  m_h2 = q_h soft(doi_h2 - t_h)
    E_x = LHV_x m_x,  E = E_main + E_pilot + E_h2,  share = 100 E_h2 / E      (LHV 42.8 and 120 J/mg)

Hydrogen combustion. The premixed hydrogen burns where the diesel ignites it;
a longer pilot-to-main separation ignites more of it::

    E_h2b = eta_h2 E_h2 (1 - exp(-(E_main + E_pilot) / E_ign exp(k_ip (p2m / 1 ms - 1))))

Phasing. Pilot (at ``th_p = -soi_main - 9 deg/ms p2m``) and main (at
``th_m = -soi_main``) ignite when the Livengood-Wu integral
``int dth / (tau g(th))`` from their start reaches one, with
``g = r^n exp(b_T (r^(n-1) - 1))`` the ignition delay relative to TDC
(polytropic pressure and temperature, ``r`` the volume over the TDC volume),
``tau`` shorter with hot walls: ``tau = id exp(-k_w (theta / E_ref - 1))``. A later
injection never ignites earlier. The main injection burns from the smooth
maximum of both ignitions (it needs the pilot's flame or its own); CA50 adds
the energy-weighted centres of the premixed (hydrogen, pilot) and the main
heat release::

    SOC  = w_s ln(exp(th_i,m / w_s) + exp(th_i,p / w_s)),   ID = SOC - th_m,   D = 9 deg/ms t_main
    CA50 = SOC + (E_pm c_pm (E_h2b / E_ref)^k_h + E_main (c_m + c_inj D)) / (E_pm + E_main),
    E_pm = E_h2b + E_pilot

IMEP. Indicated efficiency falls off away from an optimal CA50 (Lorentzian,
its relative slope is at most 1 / w) and with load (heat loss)::

    eta  = eta_peak exp(-k_E (E / E_ref - 1)) / (1 + ((CA50 - CA50_opt) / w)^2)
    IMEP = eta (E_main + E_pilot + E_h2b) / V_d

MPRR. The premixed charge (hydrogen, pilot and the part of the main injected
during the ignition delay) burns fast, the more steeply the earlier. A knock
margin ``z`` (hydrogen share, thermal load, early phasing) makes it escalate;
``z > 0`` is abnormal combustion. The motored pressure rise is the floor::

    z      = k_s (share - 50) + k_l (theta / E_ref - 1) + k_c (10 - CA50) - z_0
    MPRR_c = g_m ((E_pm + E_main ID / (ID + D)) / E_ref)^n_m exp((10 - CA50) / w_m) (1 + g_k max(z, 0)^2)
    MPRR   = (MPRR_mot^P + MPRR_c^P)^(1/P)

NOx. Thermal (Zeldovich) NO from a flame temperature proxy that rises with
load (partly through the thermal state), hydrogen share and earlier phasing::

    T   = T_ref + dT_E ln((1 - f_w) E / E_ref + f_w theta / E_ref) + dT_h (share - 50) + dT_c (10 - CA50)
    NOx = NOx_ref exp(T_a (1 / T_ref - 1 / T)),  T_a = 38000 K, T_ref = 2400 K, T softly >= 1000 K

Soot. From the main diesel, more with later phasing and more hydrogen
(displaced oxygen), shifted by the thermal state::

    soot = soot_ref (E_main / E_ref)^n_s exp(s_c (CA50 - 10) + s_h (share - 50) - s_w (theta / E_ref - 1))

Thermal state: ``theta(k+1) = theta(k) + (1 - exp(-1 / tau_th)) (E(k) - theta(k))``.

Sensors: NOx and soot reach their sensors ``d`` cycles late, through a first
order lag, ``y(k) = y(k-1) + (1 - exp(-1 / tau_s)) (x(k - d) - y(k-1))``; IMEP
and MPRR come from the cylinder pressure of cycle k itself.

Cycle-to-cycle variability: each output times ``exp(n - s^2 / 2)`` (log-normal,
mean one, stays positive), ``n`` an AR(1) process per output with standard
deviation ``s`` and lag-one autocorrelation ``phi`` matched to the fit
residuals; ``variability_scale = 0`` gives the deterministic mean response.

Actuator saturation: the actuation is clipped to the bounds of ``signals.py``
first; a non-finite actuation is an error.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
from dataclasses import dataclass

import numpy as np

from h2df_common.signals import BASE_CALIBRATION, ENGINE_SPEED_RPM, clip_to_bounds

DEFAULT_PARAMS_FILE = pathlib.Path(__file__).resolve().parent / "data" / "virtual_engine_test502.json"
"""The parameters fitted to Test_502, shipped with the package."""

PARAMS_FORMAT = "h2df-virtual-engine-params/1"
"""The ``format`` entry of a parameter file; loading any other is refused."""

CRANK_DEG_PER_MS = 360.0 * ENGINE_SPEED_RPM / 60.0 / 1000.0
"""Crank angle swept per millisecond at the nominal engine speed (9 deg/ms at 1500 rpm)."""

MAIN_INJECTOR_KNOTS_MS = (0.22, 0.26, 0.30, 0.34, 0.38, 0.42, 0.46, 0.50)
"""Main injection durations between which the injector's relative flow (``main_injector_slopes``) is fitted."""

INJECTOR_SMOOTHING_MS = 0.01
"""Width of the smooth ``max(x, 0)`` of an injector's open time."""

IGNITION_GRID_DEG = np.arange(-90.0, 180.25, 0.5)
"""Crank angles [deg aTDC] on which the ignition integral is tabulated."""

REFERENCE_SHARE_PCT = 50.0
"""Hydrogen energy share the share terms are centred on."""

REFERENCE_CA50_DEG = 10.0
"""CA50 the phasing terms are centred on."""

ZELDOVICH_ACTIVATION_K = 38000.0
"""Activation temperature of thermal NO formation (O + N2 -> NO + N)."""

REFERENCE_FLAME_TEMPERATURE_K = 2400.0
"""Flame temperature proxy at which NOx equals ``nox_ref_ppm``."""

MIN_FLAME_TEMPERATURE_K = 1000.0
"""The flame temperature proxy approaches this softly from above, far outside the data."""


@dataclass(frozen=True)
class VirtualEngineParams:
    """Parameters of the virtual engine; the equations are in the module docstring.

    The first group are assumptions that the fit keeps (engine geometry, fuel
    properties, the knock margin's coefficients and escalation); the rest are
    fitted to Test_502 by ``h2df engine fit``.
    """

    # -- assumptions, kept by the fit --
    lhv_diesel_j_per_mg: float = 42.8
    """Lower heating value of diesel [J/mg]."""
    lhv_h2_j_per_mg: float = 120.0
    """Lower heating value of hydrogen [J/mg]."""
    displaced_volume_l: float = 1.125
    """Displaced volume of the cylinder, ``V_d`` [L] (one cylinder of the 4.5 L four-cylinder QSB)."""
    compression_ratio: float = 17.3
    """Geometric compression ratio [-]."""
    rod_to_crank_ratio: float = 3.2
    """Connecting rod length over crank radius [-]."""
    polytropic_exponent: float = 1.35
    """Polytropic exponent of compression, ``n`` [-]."""
    pilot_doi_ms: float = 0.17
    """Pilot injection duration [ms], fixed on the bench (``mabx_DOIpre``)."""
    peak_indicated_efficiency: float = 0.45
    """Indicated efficiency at the optimal CA50 and ``E = E_ref``, ``eta_peak`` [-]; the data fixes only its
    product with the injector flows."""
    knock_share_per_pct: float = 0.05
    """``k_s``: knock margin per percent of hydrogen share [1/%]."""
    knock_load_per_unit: float = 4.0
    """``k_l``: knock margin per unit of thermal load ``theta / E_ref`` [-]."""
    knock_phasing_per_deg: float = 0.3
    """``k_c``: knock margin per degree of earlier CA50 [1/deg]."""
    knock_gain: float = 0.5
    """``g_k``: MPRR escalation per squared unit of positive knock margin [-] (1.5x at ``z = 1``, 3x at ``z = 2``;
    Test_502 has too few abnormal cycles to fit it)."""

    # -- fitted --
    reference_fuel_energy_j: float = 1800.0
    """``E_ref``: the fuel energy of ``signals.BASE_CALIBRATION``, which the load terms are normalised by [J]."""
    diesel_flow_mg_per_ms: float = 60.0
    """Nominal diesel injector mass flow once open, ``q_d`` [mg/ms]."""
    diesel_dead_time_ms: float = 0.12
    """Diesel injector dead time, ``t_d`` [ms]."""
    h2_flow_mg_per_ms: float = 3.0
    """Hydrogen port injector mass flow once open, ``q_h`` [mg/ms]."""
    h2_dead_time_ms: float = 1.0
    """Hydrogen injector dead time, ``t_h`` [ms]."""
    main_injector_slopes: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    """Flow of the main injection between the knots ``MAIN_INJECTOR_KNOTS_MS`` relative to ``q_d`` (used divided
    by their mean) [-]."""
    h2_combustion_efficiency: float = 0.9
    """Largest fraction of the hydrogen energy that burns, ``eta_h2`` [-]."""
    h2_ignition_energy_j: float = 500.0
    """``E_ign``: diesel energy that ignites 63 % of the burnable hydrogen at 1 ms pilot-to-main separation [J]."""
    h2_ignition_p2m_sensitivity: float = 0.5
    """``k_ip``: relative increase of the diesel's igniting effect per ms of pilot-to-main separation [1/ms]."""

    # -- phasing --
    pilot_ignition_delay_deg: float = 5.0
    """``id_p``: ignition delay of the pilot at TDC conditions and reference thermal load [deg]."""
    main_ignition_delay_deg: float = 3.0
    """``id_m``: ignition delay of the main injection on its own at TDC conditions and reference thermal load
    [deg]."""
    ignition_delay_temperature_sensitivity: float = 1.0
    """``b_T``: activation temperature of the ignition delay over the TDC temperature [-]."""
    ignition_delay_wall_sensitivity: float = 0.0
    """``k_w``: relative shortening of the ignition delays per unit of thermal load ``theta / E_ref`` [-]."""
    start_of_combustion_smoothing_deg: float = 2.0
    """``w_s``: width of the smooth maximum of the two ignitions [deg]."""
    premixed_burn_deg: float = 5.0
    """``c_pm``: crank angle from the start of combustion to the premixed charge's centre of heat release at
    ``E_h2b = E_ref`` [deg]."""
    premixed_burn_h2_exponent: float = 0.0
    """``k_h``: exponent of the burnt hydrogen energy in the premixed centre [-]."""
    main_burn_deg: float = 5.0
    """``c_m``: crank angle from the start of combustion to the main injection's centre of heat release, for a
    vanishing injection [deg]."""
    burn_per_injection_deg: float = 1.0
    """``c_inj``: later centre of the main heat release per degree of main injection [deg/deg]."""

    # -- IMEP --
    efficiency_optimal_ca50_deg: float = 5.0
    """``CA50_opt``: CA50 of the highest indicated efficiency [deg aTDC]."""
    efficiency_width_deg: float = 40.0
    """``w``: half-width of the efficiency fall-off around ``CA50_opt`` [deg]."""
    efficiency_load_sensitivity: float = 0.0
    """``k_E``: relative fall of the efficiency per unit of fuel energy ``E / E_ref`` [-]."""

    # -- MPRR --
    mprr_motored_bar_per_deg: float = 1.5
    """``MPRR_mot``: pressure rise rate without combustion, the floor of MPRR [bar/deg]."""
    mprr_gain_bar_per_deg: float = 5.0
    """``g_m``: premixed pressure rise rate for a premixed energy ``E_ref`` at CA50 = 10 deg [bar/deg]."""
    mprr_premixed_exponent: float = 1.0
    """``n_m``: exponent of the premixed energy in MPRR [-]."""
    mprr_phasing_width_deg: float = 8.0
    """``w_m``: CA50 change that changes the premixed pressure rise rate by a factor e [deg]."""
    mprr_smooth_max_exponent: float = 4.0
    """``P``: exponent of the smooth maximum of motored and combustion pressure rise [-]."""
    knock_threshold: float = 3.0
    """``z_0``: offset of the knock margin, set by the fit so that 0.5 % of the training cycles have ``z > 0``
    (abnormal combustion) [-]."""

    # -- NOx --
    nox_ref_ppm: float = 600.0
    """``NOx_ref``: engine-out NOx at the reference flame temperature [ppm]."""
    flame_temperature_load_k: float = 300.0
    """``dT_E``: flame temperature rise per unit of ``ln(E / E_ref)`` [K]."""
    flame_temperature_share_k_per_pct: float = 0.0
    """``dT_h``: flame temperature rise per percent of hydrogen share [K/%]."""
    flame_temperature_phasing_k_per_deg: float = 10.0
    """``dT_c``: flame temperature rise per degree of earlier CA50 [K/deg]."""
    thermal_fraction_of_load: float = 0.2
    """``f_w``: part of the load's flame temperature rise that comes through the thermal state [-]."""
    nox_delay_cycles: int = 4
    """Exhaust transport delay to the NOx sensor, ``d`` [cycles]."""
    nox_sensor_time_constant_cycles: float = 5.0
    """Time constant of the NOx sensor, ``tau_s`` [cycles]."""

    # -- soot --
    soot_ref_mg_m3: float = 0.5
    """``soot_ref``: soot at ``E_main = E_ref``, CA50 = 10 deg, 50 % share, reference thermal load [mg/m^3]."""
    soot_main_diesel_exponent: float = 1.0
    """``n_s``: exponent of the main diesel energy [-]."""
    soot_phasing_per_deg: float = 0.02
    """``s_c``: relative soot increase per degree of later CA50 [1/deg]."""
    soot_share_per_pct: float = 0.0
    """``s_h``: relative soot increase per percent of hydrogen share [1/%]."""
    soot_wall_sensitivity: float = 0.0
    """``s_w``: relative soot decrease per unit of thermal load ``theta / E_ref`` [-]."""
    soot_delay_cycles: int = 3
    """Delay to the soot sensor, ``d`` [cycles]."""
    soot_sensor_time_constant_cycles: float = 1.0
    """Time constant of the soot sensor, ``tau_s`` [cycles]."""

    # -- thermal state --
    thermal_time_constant_cycles: float = 30.0
    """``tau_th``: time constant of the thermal state [cycles]."""

    # -- cycle-to-cycle variability --
    variability_rel: tuple[float, float, float, float] = (0.035, 0.08, 0.25, 0.27)
    """``s``: standard deviation of the log-normal variability of IMEP, NOx, soot, MPRR [-]."""
    variability_autocorrelation: tuple[float, float, float, float] = (0.75, 0.95, 0.7, 0.5)
    """``phi``: lag-one autocorrelation of that variability [-]."""
    variability_scale: float = 1.0
    """Multiplier on the variability; 0 gives the deterministic mean response [-]."""

    def __post_init__(self) -> None:
        sizes = {"variability_rel": 4, "variability_autocorrelation": 4,
                 "main_injector_slopes": len(MAIN_INJECTOR_KNOTS_MS) - 1}
        for name, size in sizes.items():
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != size:
                raise ValueError(f"{name} needs {size} values, got {len(value)}")
            object.__setattr__(self, name, value)
        if min(self.main_injector_slopes) <= 0.0:
            raise ValueError(f"main_injector_slopes must be positive, got {self.main_injector_slopes}")
        if not all(-1.0 < phi < 1.0 for phi in self.variability_autocorrelation):
            raise ValueError(f"variability_autocorrelation must lie in (-1, 1), got {self.variability_autocorrelation}")
        for name in ("nox_delay_cycles", "soot_delay_cycles"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ValueError(f"{name} must be a whole number of cycles >= 0, got {value}")
            object.__setattr__(self, name, int(value))

    def to_dict(self) -> dict:
        """The parameters as a JSON-ready dict (field name -> number or list of numbers)."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
                for f in dataclasses.fields(self)}

    def save(self, path: str | pathlib.Path, provenance: dict | None = None) -> None:
        """Write the parameters, and what they were fitted on (``provenance``), as JSON to ``path``."""
        document = {"format": PARAMS_FORMAT, "params": self.to_dict(), "provenance": provenance or {}}
        pathlib.Path(path).write_text(json.dumps(document, indent=2) + "\n")

    @classmethod
    def load(cls, path: str | pathlib.Path) -> VirtualEngineParams:
        """The parameters that :meth:`save` wrote to ``path``.

        Raises ``FileNotFoundError`` for a missing file and ``ValueError``
        saying what is wrong for any other file: not JSON, another format,
        missing or unknown parameters, values that are no finite numbers.
        """
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no virtual engine parameter file there; give the file `h2df engine fit` "
                                    "wrote, or leave it out for the parameters shipped with h2df_plant")
        try:
            document = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ValueError(f"{path}: not a JSON file ({error}); write one with `h2df engine fit`") from None
        found = document.get("format") if isinstance(document, dict) else type(document).__name__
        if found != PARAMS_FORMAT:
            raise ValueError(f"{path}: format {found!r}, expected {PARAMS_FORMAT!r}; write one with `h2df engine fit`")
        values = document.get("params")
        if not isinstance(values, dict):
            raise ValueError(f"{path}: 'params' must be an object of parameter name -> value")
        names = {f.name for f in dataclasses.fields(cls)}
        missing, unknown = sorted(names - values.keys()), sorted(values.keys() - names)
        if missing or unknown:
            raise ValueError(f"{path}: missing parameters {missing}, unknown parameters {unknown}")
        for name, value in values.items():
            numbers = value if isinstance(value, list) else [value]
            if not all(isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) for v in numbers):
                raise ValueError(f"{path}: parameter {name} = {value!r} is not a finite number (or list of them)")
        return cls(**values)


def default_params() -> VirtualEngineParams:
    """The parameters fitted to Test_502, shipped with the package."""
    return VirtualEngineParams.load(DEFAULT_PARAMS_FILE)


@dataclass(frozen=True)
class EngineState:
    """What one engine cycle gives: its outputs and what produced them.

    From :meth:`VirtualEngine.step` the values are one engine's (``outputs``
    (4,), flags ``bool``, numbers ``float``); from :meth:`VirtualEngine.step_batch`
    and :func:`steady_state` they are arrays with the batch's leading shape.
    """

    outputs: np.ndarray
    """Measured IMEP [bar], NOx [ppm], soot [mg/m^3], MPRR [bar/deg] of the cycle."""
    applied: np.ndarray
    """The actuation applied, after saturation at the actuator bounds (message units)."""
    saturated: bool | np.ndarray
    """Whether any actuator was clipped at a bound."""
    h2_energy_share_pct: float | np.ndarray
    """Hydrogen share of the injected fuel energy [%]."""
    ca50_deg: float | np.ndarray
    """Crank angle of 50 % heat release [deg aTDC]."""
    abnormal_combustion: bool | np.ndarray
    """Whether the knock margin is positive (MPRR escalating)."""


@dataclass(frozen=True)
class Combustion:
    """The in-cylinder quantities of one cycle, arrays of the actuation's leading shape."""

    fuel_energy_j: np.ndarray
    """Injected fuel energy ``E`` [J]."""
    h2_energy_share_pct: np.ndarray
    """Hydrogen share of ``E`` [%]."""
    ignition_delay_deg: np.ndarray
    """``ID``: start of combustion minus start of the main injection [deg]."""
    ca50_deg: np.ndarray
    """CA50 [deg aTDC]."""
    imep_bar: np.ndarray
    """IMEP [bar]."""
    mprr_bar_per_deg: np.ndarray
    """MPRR [bar/deg]."""
    knock_margin: np.ndarray
    """``z``; positive is abnormal combustion."""
    nox_engine_ppm: np.ndarray
    """Engine-out NOx, before the sensor [ppm]."""
    soot_engine_mg_m3: np.ndarray
    """Engine-out soot, before the sensor [mg/m^3]."""


def _soft_positive(x: np.ndarray, width: float) -> np.ndarray:
    """Smooth ``max(x, 0)``: ``width * ln(1 + exp(x / width))``."""
    return width * np.logaddexp(0.0, x / width)


def volume_ratio(compression_ratio: float, rod_to_crank_ratio: float, crank_deg_atdc: np.ndarray) -> np.ndarray:
    """Cylinder volume over the volume at TDC at a crank angle (slider-crank kinematics)."""
    angle = np.radians(crank_deg_atdc)
    stroke_fraction = (rod_to_crank_ratio + 1.0 - np.cos(angle)
                       - np.sqrt(rod_to_crank_ratio ** 2 - np.sin(angle) ** 2))
    return 1.0 + 0.5 * (compression_ratio - 1.0) * stroke_fraction


@functools.lru_cache(maxsize=64)
def _ignition_progress(compression_ratio: float, rod_to_crank_ratio: float, polytropic_exponent: float,
                       temperature_sensitivity: float) -> np.ndarray:
    """The integral of ``1 / g`` over ``IGNITION_GRID_DEG``, strictly increasing (so it can be inverted)."""
    r = volume_ratio(compression_ratio, rod_to_crank_ratio, IGNITION_GRID_DEG)
    n = polytropic_exponent
    rate = np.exp(-n * np.log(r) - temperature_sensitivity * (r ** (n - 1.0) - 1.0))
    progress = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(IGNITION_GRID_DEG))])
    return progress + 1e-9 * np.arange(len(progress))


def ignition_angle(p: VirtualEngineParams, start_deg: np.ndarray, delay_deg: np.ndarray) -> np.ndarray:
    """Crank angle [deg aTDC] where fuel injected at ``start_deg`` ignites, for an ignition delay ``delay_deg``
    at TDC conditions (Livengood-Wu); a later start never ignites earlier."""
    progress = _ignition_progress(p.compression_ratio, p.rod_to_crank_ratio, p.polytropic_exponent,
                                  p.ignition_delay_temperature_sensitivity)
    reached = np.interp(start_deg, IGNITION_GRID_DEG, progress) + delay_deg
    return np.maximum(np.interp(reached, progress, IGNITION_GRID_DEG), start_deg)   # beyond the grid: at once


def main_open_time_ms(p: VirtualEngineParams, doi_main: np.ndarray) -> np.ndarray:
    """Open time at nominal flow ``q_d`` that delivers the main injection's mass [ms].

    Below the first knot, ``soft(doi_main - t_d)``; between the knots the
    slopes ``main_injector_slopes`` divided by their mean (so the map follows
    the nominal one on average); beyond the last knot the slope is 1.
    """
    widths, relative_slopes = _main_injector_segments(tuple(p.main_injector_slopes))
    below = _soft_positive(np.minimum(doi_main, _MAIN_KNOTS[0]) - p.diesel_dead_time_ms, INJECTOR_SMOOTHING_MS)
    within = np.minimum(np.maximum(np.asarray(doi_main)[..., None] - _MAIN_KNOTS[:-1], 0.0), widths) @ relative_slopes
    return below + within + np.maximum(doi_main - _MAIN_KNOTS[-1], 0.0)


_MAIN_KNOTS = np.array(MAIN_INJECTOR_KNOTS_MS)


@functools.lru_cache(maxsize=64)
def _main_injector_segments(slopes: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The widths of the main injector map's segments [ms] and their slopes divided by the slopes' mean."""
    slopes_array = np.array(slopes)
    return np.diff(_MAIN_KNOTS), slopes_array / slopes_array.mean()


def fuel_energy(p: VirtualEngineParams, actuation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Main diesel, pilot diesel and hydrogen energy [J] of an actuation (..., 4)."""
    diesel_j_per_ms = p.lhv_diesel_j_per_mg * p.diesel_flow_mg_per_ms
    main = diesel_j_per_ms * main_open_time_ms(p, actuation[..., 0])
    pilot = np.full_like(main, diesel_j_per_ms * _soft_positive(p.pilot_doi_ms - p.diesel_dead_time_ms,
                                                                INJECTOR_SMOOTHING_MS))
    h2 = p.lhv_h2_j_per_mg * p.h2_flow_mg_per_ms * _soft_positive(
        actuation[..., 3] - p.h2_dead_time_ms, INJECTOR_SMOOTHING_MS)
    return main, pilot, h2


def combustion(p: VirtualEngineParams, actuation: np.ndarray, thermal_j: np.ndarray,
               ca50_deg: np.ndarray | None = None) -> Combustion:
    """The in-cylinder quantities of a cycle with ``actuation`` (..., 4) at thermal state ``thermal_j`` (...) [J].

    ``ca50_deg`` replaces the modelled CA50 where it is finite (the fit uses
    the measured one to fit the efficiency on its own; where none was
    measured, the modelled one stands).
    """
    e_main, e_pilot, e_h2 = fuel_energy(p, actuation)
    energy = e_main + e_pilot + e_h2
    share = 100.0 * e_h2 / energy
    load = energy / p.reference_fuel_energy_j
    thermal_load = thermal_j / p.reference_fuel_energy_j
    p2m_ms, soi = actuation[..., 1] / 1000.0, actuation[..., 2]
    main_deg = CRANK_DEG_PER_MS * e_main / (p.lhv_diesel_j_per_mg * p.diesel_flow_mg_per_ms)
    h2_burnt = p.h2_combustion_efficiency * e_h2 * -np.expm1(
        -(e_main + e_pilot) / p.h2_ignition_energy_j * np.exp(p.h2_ignition_p2m_sensitivity * (p2m_ms - 1.0)))
    premixed = h2_burnt + e_pilot

    # phasing
    main_start = -soi
    wall = np.exp(-p.ignition_delay_wall_sensitivity * (thermal_load - 1.0))
    pilot_ignition = ignition_angle(p, main_start - CRANK_DEG_PER_MS * p2m_ms, p.pilot_ignition_delay_deg * wall)
    main_ignition = ignition_angle(p, main_start, p.main_ignition_delay_deg * wall)
    width = p.start_of_combustion_smoothing_deg
    combustion_start = width * np.logaddexp(main_ignition / width, pilot_ignition / width)
    ignition_delay = combustion_start - main_start
    premixed_centre = p.premixed_burn_deg * np.exp(
        p.premixed_burn_h2_exponent * np.log(np.maximum(h2_burnt, 1e-9) / p.reference_fuel_energy_j))
    main_centre = p.main_burn_deg + p.burn_per_injection_deg * main_deg
    ca50 = combustion_start + (premixed * premixed_centre + e_main * main_centre) / (premixed + e_main)
    if ca50_deg is not None:
        ca50_deg = np.asarray(ca50_deg, dtype=float)
        ca50 = np.where(np.isfinite(ca50_deg), ca50_deg, ca50)
    earlier = REFERENCE_CA50_DEG - ca50

    # IMEP
    efficiency = p.peak_indicated_efficiency * np.exp(-p.efficiency_load_sensitivity * (load - 1.0)) / (
        1.0 + ((ca50 - p.efficiency_optimal_ca50_deg) / p.efficiency_width_deg) ** 2)
    imep = efficiency * (e_main + e_pilot + h2_burnt) / (p.displaced_volume_l * 1e-3) * 1e-5

    # MPRR
    knock = (p.knock_share_per_pct * (share - REFERENCE_SHARE_PCT) + p.knock_load_per_unit * (thermal_load - 1.0)
             + p.knock_phasing_per_deg * earlier - p.knock_threshold)
    fast = (premixed + e_main * ignition_delay / (ignition_delay + main_deg)) / p.reference_fuel_energy_j
    mprr_combustion = (p.mprr_gain_bar_per_deg * fast ** p.mprr_premixed_exponent
                       * np.exp(np.minimum(earlier / p.mprr_phasing_width_deg, 50.0))
                       * (1.0 + p.knock_gain * np.maximum(knock, 0.0) ** 2))
    high = np.maximum(mprr_combustion, p.mprr_motored_bar_per_deg)
    low = np.minimum(mprr_combustion, p.mprr_motored_bar_per_deg)
    exponent = p.mprr_smooth_max_exponent
    mprr = high * (1.0 + (low / high) ** exponent) ** (1.0 / exponent)

    # NOx
    flame = (REFERENCE_FLAME_TEMPERATURE_K
             + p.flame_temperature_load_k * np.log((1.0 - p.thermal_fraction_of_load) * load
                                                   + p.thermal_fraction_of_load * thermal_load)
             + p.flame_temperature_share_k_per_pct * (share - REFERENCE_SHARE_PCT)
             + p.flame_temperature_phasing_k_per_deg * earlier)
    flame = MIN_FLAME_TEMPERATURE_K + _soft_positive(flame - MIN_FLAME_TEMPERATURE_K, 50.0)
    nox = p.nox_ref_ppm * np.exp(ZELDOVICH_ACTIVATION_K * (1.0 / REFERENCE_FLAME_TEMPERATURE_K - 1.0 / flame))

    # soot
    soot = p.soot_ref_mg_m3 * (e_main / p.reference_fuel_energy_j) ** p.soot_main_diesel_exponent * np.exp(np.clip(
        -p.soot_phasing_per_deg * earlier + p.soot_share_per_pct * (share - REFERENCE_SHARE_PCT)
        - p.soot_wall_sensitivity * (thermal_load - 1.0), -50.0, 50.0))

    return Combustion(fuel_energy_j=energy, h2_energy_share_pct=share, ignition_delay_deg=ignition_delay,
                      ca50_deg=ca50, imep_bar=imep, mprr_bar_per_deg=mprr, knock_margin=knock,
                      nox_engine_ppm=nox, soot_engine_mg_m3=soot)


def steady_state(p: VirtualEngineParams, actuation: np.ndarray, saturate: bool = True) -> EngineState:
    """The noise-free outputs once an actuation (..., 4) has been held until every lag has settled.

    ``saturate=False`` skips the actuator bounds, to look at the model's physics beyond them.
    """
    actuation = np.asarray(actuation, dtype=float)
    applied = clip_to_bounds(actuation) if saturate else actuation
    c = combustion(p, applied, sum(fuel_energy(p, applied)))
    outputs = np.stack([c.imep_bar, c.nox_engine_ppm, c.soot_engine_mg_m3, c.mprr_bar_per_deg], axis=-1)
    return EngineState(outputs=outputs, applied=applied, saturated=np.any(applied != actuation, axis=-1),
                       h2_energy_share_pct=c.h2_energy_share_pct, ca50_deg=c.ca50_deg,
                       abnormal_combustion=c.knock_margin > 0.0)


def _keep(time_constant_cycles: float) -> float:
    """``exp(-1 / tau)``: the part of a first-order lag's state kept per cycle (0 for ``tau <= 0``)."""
    return float(np.exp(-1.0 / time_constant_cycles)) if time_constant_cycles > 0.0 else 0.0


def _first_order(x: np.ndarray, keep: float) -> np.ndarray:
    """``y(k) = keep y(k-1) + (1 - keep) x(k)``, starting settled at ``x(0)``."""
    # Imported here: scipy.signal takes 1.4 s to import, which the virtual MABX (it never filters a whole
    # trajectory) would otherwise pay at every start.
    from scipy.signal import lfilter
    return lfilter([1.0 - keep], [1.0, -keep], x, zi=[keep * x[0]])[0]


def _sensor(x: np.ndarray, delay: int, keep: float) -> np.ndarray:
    """A sensor's reading of ``x``: ``delay`` cycles late, through a first-order lag, starting settled."""
    delayed = np.concatenate([np.full(delay, x[0]), x[:len(x) - delay]])
    return _first_order(delayed, keep)


def open_loop(p: VirtualEngineParams, actuation: np.ndarray,
              ca50_deg: np.ndarray | None = None) -> tuple[np.ndarray, Combustion]:
    """The noise-free measured outputs (N, 4) for an actuation sequence (N, 4), and the cycles' combustion.

    The same as stepping a :class:`VirtualEngine` with ``variability_scale = 0``
    reset at the steady state of ``actuation[0]``, vectorised over the
    sequence (the fit calls it many times). ``ca50_deg`` (N,) replaces the
    modelled CA50 where it is finite, as in :func:`combustion`.
    """
    applied = clip_to_bounds(np.asarray(actuation, dtype=float))
    energy = sum(fuel_energy(p, applied))
    thermal = np.concatenate([energy[:1], _first_order(energy, _keep(p.thermal_time_constant_cycles))[:-1]])
    c = combustion(p, applied, thermal, ca50_deg)
    nox = _sensor(c.nox_engine_ppm, p.nox_delay_cycles, _keep(p.nox_sensor_time_constant_cycles))
    soot = _sensor(c.soot_engine_mg_m3, p.soot_delay_cycles, _keep(p.soot_sensor_time_constant_cycles))
    return np.column_stack([c.imep_bar, nox, soot, c.mprr_bar_per_deg]), c


def _finite_actuation(actuation: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``actuation`` as floats of ``shape``; ``ValueError`` for another shape or a non-finite value."""
    actuation = np.asarray(actuation, dtype=float)
    if actuation.shape != shape:
        raise ValueError(f"actuation must have shape {shape} "
                         f"([doi_main ms, p2m us, soi_main deg bTDC, doi_h2 ms] per engine), got {actuation.shape}")
    if not np.all(np.isfinite(actuation)):
        raise ValueError(f"actuation must be finite, got {actuation.tolist()}")
    return actuation


class VirtualEngine:
    """A running virtual engine, or ``batch_size`` independent ones: one :meth:`step` per engine cycle.

    A step applies an actuation for one cycle and returns that cycle's
    measured outputs; the thermal state, the sensors and the variability carry
    over to the next. Seeded: the same seed and actuations give the same outputs.
    """

    def __init__(self, params: VirtualEngineParams | None = None, seed: int = 0, *, batch_size: int = 1) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        self.params = params if params is not None else default_params()
        self.batch_size = batch_size
        self._engines: tuple[int, ...] = (batch_size,) if batch_size > 1 else ()
        """The state's leading shape: none for a single engine, whose arithmetic on scalars costs half of the
        same on arrays of one."""
        self._rng = np.random.default_rng(seed)
        self._variability = np.asarray(self.params.variability_rel) * self.params.variability_scale
        self._autocorrelation = np.asarray(self.params.variability_autocorrelation)
        self._innovation = np.sqrt(1.0 - self._autocorrelation ** 2) * self._variability
        self._keep_thermal = _keep(self.params.thermal_time_constant_cycles)
        self._keep_nox = _keep(self.params.nox_sensor_time_constant_cycles)
        self._keep_soot = _keep(self.params.soot_sensor_time_constant_cycles)
        self.reset()

    def reset(self, seed: int | None = None, actuation: np.ndarray | None = None) -> None:
        """Start again, settled at ``actuation`` ((4,) or (batch_size, 4); default ``signals.BASE_CALIBRATION``).

        A ``seed`` restarts the random generator of the variability; without one it continues.
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        start = np.asarray(BASE_CALIBRATION if actuation is None else actuation, dtype=float)
        start = _finite_actuation(np.broadcast_to(start, (self.batch_size, 4)) if start.shape == (4,) else start,
                                  (self.batch_size, 4)).reshape(self._engines + (4,))
        settled = steady_state(self.params, start)
        self._thermal = sum(fuel_energy(self.params, settled.applied))
        nox, soot = settled.outputs[..., 1], settled.outputs[..., 2]
        self._nox_line = np.repeat(nox[..., None], self.params.nox_delay_cycles + 1, axis=-1)
        self._soot_line = np.repeat(soot[..., None], self.params.soot_delay_cycles + 1, axis=-1)
        self._nox_sensor, self._soot_sensor = nox.copy(), soot.copy()
        self._noise = self._rng.standard_normal(self._engines + (4,)) * self._variability

    def step(self, actuation: np.ndarray) -> EngineState:
        """Run one cycle of a single engine (``batch_size == 1``) with ``actuation`` (4,) in message units."""
        if self.batch_size != 1:
            raise ValueError(f"this engine runs a batch of {self.batch_size}; use step_batch")
        state = self._advance(_finite_actuation(actuation, (4,)))
        return EngineState(outputs=state.outputs, applied=state.applied, saturated=bool(state.saturated),
                           h2_energy_share_pct=float(state.h2_energy_share_pct), ca50_deg=float(state.ca50_deg),
                           abnormal_combustion=bool(state.abnormal_combustion))

    def step_batch(self, actuation: np.ndarray) -> EngineState:
        """Run one cycle of every engine with ``actuation`` (batch_size, 4); the state's arrays are per engine."""
        actuation = _finite_actuation(actuation, (self.batch_size, 4))
        if self._engines:
            return self._advance(actuation)
        state = self._advance(actuation[0])
        return EngineState(**{field.name: np.expand_dims(getattr(state, field.name), 0)
                              for field in dataclasses.fields(EngineState)})

    def _advance(self, actuation: np.ndarray) -> EngineState:
        """One cycle of every engine with a checked ``actuation`` (``_engines`` + (4,))."""
        applied = clip_to_bounds(actuation)
        c = combustion(self.params, applied, self._thermal)
        self._thermal = self._thermal + (1.0 - self._keep_thermal) * (c.fuel_energy_j - self._thermal)

        self._nox_line = np.concatenate([self._nox_line[..., 1:], c.nox_engine_ppm[..., None]], axis=-1)
        self._soot_line = np.concatenate([self._soot_line[..., 1:], c.soot_engine_mg_m3[..., None]], axis=-1)
        self._nox_sensor = self._nox_sensor + (1.0 - self._keep_nox) * (self._nox_line[..., 0] - self._nox_sensor)
        self._soot_sensor = self._soot_sensor + (1.0 - self._keep_soot) * (self._soot_line[..., 0]
                                                                           - self._soot_sensor)

        self._noise = (self._autocorrelation * self._noise
                       + self._innovation * self._rng.standard_normal(self._engines + (4,)))
        mean = np.stack([c.imep_bar, self._nox_sensor, self._soot_sensor, c.mprr_bar_per_deg], axis=-1)
        outputs = mean * np.exp(self._noise - 0.5 * self._variability ** 2)
        return EngineState(outputs=outputs, applied=applied, saturated=np.any(applied != actuation, axis=-1),
                           h2_energy_share_pct=c.h2_energy_share_pct, ca50_deg=c.ca50_deg,
                           abnormal_combustion=c.knock_margin > 0.0)
