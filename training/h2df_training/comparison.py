"""The shipped policies, the cascade over them and the NMPC on the same load cycle and plant: one table and plots
side by side.

``h2df agent compare --plant PLANT|virtual --reference generated --out RUN_DIR``
validates each controller in ``h2df agent validate``'s closed loop
(:mod:`h2df_training.validation`: the same plant core, load cycle, shield and
seeds for all), the shipped policies and the cascade over them, and the GRU
NMPC at its default formulation, then writes::

    RUN_DIR/ppo/, td3/, ppo_h2/, cascade/, mpc/   each controller's validation run (bag/, metrics.json, ...)
    RUN_DIR/comparison.json              the table (below), the cascade's sources and its goals against the NMPC
    RUN_DIR/comparison.md                the table in Markdown
    RUN_DIR/comparison_imep.png          reference and IMEP of each controller: the whole cycle and a zoom
    RUN_DIR/comparison_limits.png        NOx and MPRR of each controller with their hard and soft limits
    RUN_DIR/config.json                  what was compared

The table, per controller: IMEP RMSE, in steady state (the request
unchanged for 20 cycles), in transients and per load band, the variability
floor (what a perfect controller would still see from the plant's
cycle-to-cycle variability: zero on the GRU), the mean change per cycle of
each actuator (DOI H2 in ms, each as a share of its rate limit), cycles
above any hard and any soft limit, the means of NOx, soot and MPRR, the hydrogen energy share and the fuel
(the mean injection durations; the injected masses and the share where the
plant models them: the virtual engine), and the compute time per cycle (median,
p99) as the closed loop timed each controller call (:data:`COMPUTE_TIME_COVERS`).
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Callable
from dataclasses import dataclass

import matplotlib
import numpy as np
from h2df_agent.agent_core import shipped_policy
from h2df_agent.selector import SelectorConfig
from h2df_common import signals
from h2df_common.topics import BAG_DIR

from h2df_training.report import RunRecord, read_run
from h2df_training.run_files import write_json
from h2df_training.validation import ValidationConfig, plant_kind, validate, validate_cascade, validate_mpc

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)

AGENTS = SelectorConfig().agents
"""The cascade's members, each compared alone too: the shipped policies of the selector's default agents."""
CONTROLLERS = (*AGENTS, "cascade", "mpc")
"""What is compared, in table order: each shipped policy, the cascade over them, the GRU NMPC."""
_AGENT_LABELS = {agent: agent.upper().replace("_", "-") for agent in AGENTS}   # ppo_h2 -> PPO-H2
LABELS = {**_AGENT_LABELS, "cascade": f"cascade ({', '.join(_AGENT_LABELS.values())})", "mpc": "GRU NMPC"}
COLORS = {"ppo": "tab:blue", "td3": "tab:green", "ppo_h2": "tab:cyan", "cascade": "tab:purple", "mpc": "tab:red"}
COMPUTE_TIME_COVERS = (
    "each policy: its evaluation (Policy.act; its GRU observer runs in the loop's plant step, untimed); cascade: every "
    "agent core (GRU observer, observation, policy) and the selector's decision (shield, the batched GRU predictions "
    "of the ranking and of the refinement), one after the other in one process (in the node graph the agents run in "
    "parallel); NMPC: its GRU observer step and its solve.")
"""What the compute time per cycle of each controller covers."""
ZOOM_S = 24.0
"""Length of the zoomed window of the IMEP plot [s], placed around the load cycle's largest step."""


@dataclass(frozen=True)
class Column:
    """One figure of the table: where it lies in a validation run's metrics and how it is printed."""

    key: str
    """Key in a row of ``comparison.json``."""
    header: str
    """Column header in Markdown."""
    get: Callable[[dict], float | int | None]
    """The figure from a validation run's metrics (``None``: the plant does not give it)."""
    digits: int
    """Decimals printed."""


def _band(name: str) -> Callable[[dict], float | None]:
    return lambda m: m["imep_rmse_by_band_bar"][name]


def _travel(actuator: str, key: str) -> Callable[[dict], float]:
    return lambda m: m["actuator_travel"][actuator][key]


COLUMNS = (
    Column("imep_rmse_bar", "IMEP RMSE [bar]", lambda m: m["imep_rmse_bar"], 3),
    Column("imep_rmse_steady_bar", "in steady state [bar]", lambda m: m["imep_rmse_steady_bar"], 3),
    Column("imep_rmse_transient_bar", "in transients [bar]", lambda m: m["imep_rmse_transient_bar"], 3),
    *(Column(f"imep_rmse_{name}", f"{label} [bar]", _band(name), 3)
      for name, label in (("below_4_5_bar", "below 4.5 bar"), ("4_5_to_7_bar", "4.5 to 7 bar"),
                          ("above_7_bar", "above 7 bar"))),
    Column("variability_floor_bar", "variability floor [bar]", lambda m: m["variability_floor"]["imep_rmse_bar"], 3),
    Column("variability_floor_steady_bar", "floor in steady state [bar]",
           lambda m: m["variability_floor"]["imep_rmse_steady_bar"], 3),
    Column("doi_h2_change_ms", "DOI H2 change per cycle [ms]", _travel("doi_h2", "mean_abs_change_per_cycle"), 4),
    *(Column(f"{a.name}_change_share", f"{a.name} change / rate limit", _travel(a.name, "share_of_rate_limit"), 3)
      for a in signals.ACTUATORS),
    Column("cycles_above_hard", "cycles above a hard limit", lambda m: m["cycles_above_any_hard_limit"], 0),
    Column("cycles_above_soft", "cycles above a soft limit", lambda m: m["cycles_above_any_soft_limit"], 0),
    Column("nox_ppm_mean", "NOx mean [ppm]", lambda m: m["nox_ppm_mean"], 0),
    Column("soot_mg_m3_mean", "soot mean [mg/m³]", lambda m: m["soot_mg_m3_mean"], 3),
    Column("mprr_bar_per_deg_mean", "MPRR mean [bar/deg]", lambda m: m["mprr_bar_per_deg_mean"], 2),
    Column("h2_energy_share_pct_mean", "H2 energy share [%]", lambda m: m["h2_energy_share_pct_mean"], 1),
    Column("doi_main_ms_mean", "DOI main mean [ms]", lambda m: m["fuel"]["doi_main_ms_mean"], 3),
    Column("doi_h2_ms_mean", "DOI H2 mean [ms]", lambda m: m["fuel"]["doi_h2_ms_mean"], 3),
    Column("diesel_mg_per_cycle", "diesel [mg/cycle]", lambda m: m["fuel"].get("diesel_mg_per_cycle"), 2),
    Column("h2_mg_per_cycle", "H2 [mg/cycle]", lambda m: m["fuel"].get("h2_mg_per_cycle"), 2),
    Column("compute_us_median", "compute per cycle, median [µs]", lambda m: m["compute_time_us"]["median"], 1),
    Column("compute_us_p99", "compute per cycle, p99 [µs]", lambda m: m["compute_time_us"]["p99"], 1),
)


def validate_controller(name: str, plant: str | pathlib.Path, reference: str | pathlib.Path,
                        config: ValidationConfig, run_dir: pathlib.Path, progress: bool) -> dict:
    """Validate controller ``name`` (one of :data:`CONTROLLERS`) into ``run_dir``; its metrics."""
    if name == "cascade":
        return validate_cascade(plant, reference, config, run_dir, progress=progress)
    if name == "mpc":
        return validate_mpc(plant, reference, config, run_dir, progress=progress)
    return validate(shipped_policy(name), plant, reference, config, run_dir, progress=progress)


GOAL_STEADY_RMSE_BAR = 0.06
"""The cascade's steady-state IMEP RMSE on a GRU plant (where the NMPC's model is exact) at most this [bar]."""
GOAL_FLOOR_FACTOR = 1.25
"""On a plant with cycle-to-cycle variability: the steady-state RMSE at most this times the variability floor."""
GOAL_DOI_H2_CHANGE_MS = 0.03
"""Every shipped policy and the cascade: the mean absolute change of DOI H2 per cycle at most this [ms]."""
GOAL_CASCADE_OVER_BEST_BAR = 0.01
"""The cascade's IMEP RMSE at most its best member's plus this [bar]."""


NOT_JUDGED = "not judged (no steady state in this load cycle)"
"""What a goal of :func:`cascade_goals` that is ``None`` says, in words."""


def cascade_goals(rows: dict[str, dict]) -> dict[str, bool | None]:
    """The control-quality goals on this load cycle and plant: the cascade against the NMPC and its members, the
    steady state against its limit, the actuator travel of every agent. The steady-state goal is ``None`` (not
    judged) on a load cycle that never holds its request long enough to count as steady."""
    cascade, mpc = rows["cascade"], rows["mpc"]
    members = [rows[name] for name in AGENTS]
    steady_rmse = cascade["imep_rmse_steady_bar"]
    if steady_rmse is None:
        steady_met = None
    elif cascade["variability_floor_bar"] > 0.0:
        steady_met = steady_rmse <= GOAL_FLOOR_FACTOR * cascade["variability_floor_steady_bar"]
    else:
        steady_met = steady_rmse <= GOAL_STEADY_RMSE_BAR
    return {"imep_rmse_at_most_the_nmpcs": cascade["imep_rmse_bar"] <= mpc["imep_rmse_bar"],
            "steady_state_rmse_within_its_limit": steady_met,
            "at_most_the_best_member_plus_0_01_bar":
                cascade["imep_rmse_bar"] <= min(m["imep_rmse_bar"] for m in members) + GOAL_CASCADE_OVER_BEST_BAR,
            "doi_h2_change_at_most_0_03_ms": all(row["doi_h2_change_ms"] <= GOAL_DOI_H2_CHANGE_MS
                                                 for row in (*members, cascade)),
            "zero_cycles_above_a_hard_limit": all(row["cycles_above_hard"] == 0 for row in rows.values())}


def compare(plant: str | pathlib.Path, reference: str | pathlib.Path, config: ValidationConfig,
            run_dir: str | pathlib.Path, progress: bool = True) -> dict:
    """Validate every controller of :data:`CONTROLLERS` on ``plant`` over ``reference`` and write ``run_dir``.

    ``plant`` is what :func:`h2df_training.validation.plant_under_test` takes, ``reference`` ``"generated"``
    or a CSV load cycle (as for :func:`h2df_training.validation.validate`).
    Returns what ``comparison.json`` holds. Raises ``FileExistsError`` if
    ``run_dir`` exists.
    """
    run_dir = pathlib.Path(run_dir)
    if run_dir.exists():
        raise FileExistsError(f"{run_dir} exists; a run directory is never overwritten: choose another --out")
    run_dir.mkdir(parents=True)
    metrics = {name: validate_controller(name, plant, reference, config, run_dir / name, progress)
               for name in CONTROLLERS}
    rows = {name: {column.key: column.get(m) for column in COLUMNS} for name, m in metrics.items()}
    comparison = {"plant": str(plant), "reference": str(reference), "cycles": metrics["ppo"]["cycles"],
                  "validation": dataclasses.asdict(config), "controllers": rows,
                  "cascade_share_per_source": metrics["cascade"]["cascade"]["share_per_source"],
                  "cascade_goals": cascade_goals(rows), "compute_time_covers": COMPUTE_TIME_COVERS}
    write_json(run_dir / "config.json", {"plant": str(plant), "reference": str(reference),
                                         "validation": dataclasses.asdict(config), "controllers": list(CONTROLLERS)})
    write_json(run_dir / "comparison.json", comparison)
    (run_dir / "comparison.md").write_text(markdown_table(comparison))
    records = {name: read_run(run_dir / name / BAG_DIR) for name in CONTROLLERS}
    where = plant_name(plant)
    plot_imep(run_dir / "comparison_imep.png", records, f"Reference and IMEP on {where}")
    plot_limits(run_dir / "comparison_limits.png", records, f"NOx and MPRR on {where}")
    return comparison


def plant_name(plant: str | pathlib.Path) -> str:
    """``plant`` in words, for titles."""
    kind = plant_kind(plant)
    if kind == "virtual":
        return "the virtual engine"
    return f"the {'virtual engine' if kind == 'params' else 'GRU plant'} {pathlib.Path(plant).name}"


def _cell(value: float | int | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:,.{digits}f}"


SECOND_TABLE_FROM = "cycles_above_hard"
"""The key of the first column of the second table: the columns before it (tracking, actuator travel) form the first."""


def markdown_table(comparison: dict) -> str:
    """``comparison.md``: one line saying what ran, two tables with a row per controller (tracking and actuator
    travel; limits, emissions, fuel and compute), the cascade's sources."""
    columns = [c for c in COLUMNS if any(row[c.key] is not None for row in comparison["controllers"].values())]
    lines = [f"{comparison['cycles']:,} cycles of the {comparison['reference']} load cycle on "
             f"{plant_name(comparison['plant'])}; n/a: not modelled by this plant."]
    split = [c.key for c in columns].index(SECOND_TABLE_FROM)
    for part in (columns[:split], columns[split:]):
        lines += ["", "| controller | " + " | ".join(c.header for c in part) + " |", "|---|" + "---|" * len(part)]
        for name, row in comparison["controllers"].items():
            lines.append(f"| {LABELS[name]} | " + " | ".join(_cell(row[c.key], c.digits) for c in part) + " |")
    shares = ", ".join(f"{source} {share:.1%}" for source, share in comparison["cascade_share_per_source"].items())
    lines += ["", f"The cascade applied: {shares}.", "", f"Compute time per cycle: {COMPUTE_TIME_COVERS}"]
    return "\n".join(lines) + "\n"


def zoom_window(reference: np.ndarray) -> slice:
    """The cycles of the zoomed window: :data:`ZOOM_S` seconds starting a little before the largest request step."""
    width = int(round(ZOOM_S / signals.CYCLE_TIME_S))
    step = int(np.argmax(np.abs(np.diff(reference)))) if len(reference) > 1 else 0
    start = int(np.clip(step - width // 6, 0, max(len(reference) - width, 0)))
    return slice(start, start + width)


def _closed_loop(record: RunRecord) -> slice:
    return slice(record.loop_start, None)


def plot_imep(path: pathlib.Path, records: dict[str, RunRecord], title: str) -> None:
    """Per controller a row: reference and IMEP over the whole load cycle and, beside it, a zoom on a step."""
    figure, axes = plt.subplots(len(records), 2, figsize=(15, 2.3 * len(records)), sharey=True, squeeze=False,
                                gridspec_kw={"width_ratios": (3, 1)})
    first = next(iter(records.values()))
    zoom = zoom_window(first.reference[_closed_loop(first)])
    for (name, record), (whole, detail) in zip(records.items(), axes):
        loop = _closed_loop(record)
        time_s, reference, imep = (record.cycle[loop] * signals.CYCLE_TIME_S, record.reference[loop],
                                   record.outputs[loop, 0])
        rmse = float(np.sqrt(np.mean((imep - reference) ** 2)))
        for ax, window in ((whole, slice(None)), (detail, zoom)):
            ax.plot(time_s[window], reference[window], color="k", lw=1.0, ls="--", label="reference")
            ax.plot(time_s[window], imep[window], color=COLORS[name], lw=0.8, label="IMEP")
        whole.set_ylabel(f"IMEP [{signals.output('imep').unit}]")
        whole.set_title(f"{LABELS[name]}: IMEP RMSE {rmse:.3f} bar", loc="left", fontsize=10)
        whole.legend(loc="upper right", ncol=2, fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s] (zoom)")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def plot_limits(path: pathlib.Path, records: dict[str, RunRecord], title: str) -> None:
    """Per controller a row: NOx and MPRR over the load cycle with their hard and soft limits."""
    names = ("nox", "mprr")
    figure, axes = plt.subplots(len(records), len(names), figsize=(15, 2.3 * len(records)), sharex=True,
                                sharey="col", squeeze=False)
    for (name, record), row in zip(records.items(), axes):
        loop = _closed_loop(record)
        time_s = record.cycle[loop] * signals.CYCLE_TIME_S
        for ax, output_name in zip(row, names):
            o = signals.output(output_name)
            values = record.outputs[loop, signals.OUTPUT_NAMES.index(output_name)]
            ax.plot(time_s, values, color=COLORS[name], lw=0.6)
            ax.axhline(o.hard_limit, color="tab:red", lw=1.0, label="hard limit")
            ax.axhline(o.soft_limit, color="tab:orange", lw=1.0, ls="--", label="soft limit")
            ax.set_ylabel(f"{output_name} [{o.unit}]")
            ax.set_title(f"{LABELS[name]}: mean {values.mean():.4g}, max {values.max():.4g} {o.unit}", loc="left",
                         fontsize=10)
        row[-1].legend(loc="upper right", ncol=2, fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
