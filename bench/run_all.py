"""Every figure the project promises, measured in one run, each with its goal and the machine it ran on.

``make bench`` runs this and writes ``bench/results.json`` and ``bench/results.md`` (a Markdown table: figure,
value, goal, met?, the paper's or the published MATLAB model's figure, machine, command; the latest run's, not
committed), then keeps the full run's as ``docs/bench/results.{json,md}`` (committed) and writes the README's results
from them (``bench/readme_results.py``). Each figure comes from the benchmark script that measures it, through that
script's measuring function:

    policy evaluation vs the NMPC solve   bench_nmpc.measure: both in validation's closed loop on the shipped GRU plant
    NumPy GRU core, single and batched    bench_gru_core.measure: the shipped plant
    NumPy policy runtime                  bench_policy.measure: the shipped PPO policy, one observation per call
    agent and selector turnaround         bench_graph.realtime: a real-time graph run (0.08 s cycles), from its bag
    lockstep graph cycles per second      bench_graph.lockstep: the whole graph with the GRU plant, and over UDP;
                                          each as a ratio to its limit, bench_relay.measure: a bare rclpy relay
                                          with the graph's topology, the same executor, in the same run
    lockstep through the bridge           bench_mabx.lockstep_through_bridge: virtual MABX, bridge, one answering node
    env throughput, single and batched    bench_env.measure: H2DF-v0 on one core
    plant fit time and accuracy           docs/plant_test502/metrics.json, as ``make plant-model`` recorded it
                                          (a 10-minute fit: taken, not re-run)
    85,000 sysid cycles                   h2df rig sysid (h2df_training.sysid.run_sysid) of fewer cycles, extrapolated
    codec fuzz                            bench_fuzz.measure: datagrams through the bridge's receive path

``--quick`` measures every figure on short runs (about a minute) so that a test can check the suite produces
them; its values are not the project's figures. ``--out DIR`` writes the two files elsewhere.

    python bench/run_all.py [--quick] [--out DIR]
"""

from __future__ import annotations

import bench_env  # noqa: I001  (first: it sets one BLAS thread before NumPy loads)

import argparse
import json
import math
import os
import pathlib
import tempfile
import time
from dataclasses import asdict, dataclass, field

import bench_fuzz
import bench_graph
import bench_gru_core
import bench_mabx
import bench_nmpc
import bench_policy
import bench_relay
from h2df_agent.agent_core import shipped_policy
from h2df_agent.policy import load_policy
from h2df_common.bag import read_messages
from h2df_common.dds import loopback_environment
from h2df_plant.gru import DEFAULT_PLANT_DIR, load_plant
from h2df_common.signals import CYCLE_TIME_S
from h2df_common.topics import ENGINE_CYCLE_TOPIC
from h2df_training.sysid import SysidConfig, run_sysid
from timing import machine
from tqdm import tqdm

REPOSITORY = pathlib.Path(__file__).resolve().parent.parent
PLANT_FIT_METRICS = REPOSITORY / "docs" / "plant_test502" / "metrics.json"
"""What ``make plant-model`` recorded of the shipped plant's fit."""
PUBLISHED_MODEL_TEST_RMSE = {"imep": 0.152, "nox": 25.7, "soot": 0.086, "mprr": 1.13}
"""The published MATLAB model 0271's RMSE on the same last 5 % of Test_502 (the fit's goal)."""
PUBLISHED_MODEL_TEST_RMSPE = {"imep": 1.96, "nox": 2.47, "soot": 3.92, "mprr": 3.38}
"""Its RMSPE there [%] (``h2df plant eval`` of the imported model)."""
PAPER_RMSPE_PCT = 4.6
"""The paper's claim: every output's RMSPE below this."""
FIT_GOAL_S = 600.0
"""The goal: the full default fit in at most 10 minutes (the published MATLAB training took 73)."""
SYSID_CYCLES = 85_000
"""The paper's system-identification run."""
SYSID_GOAL_S = 60.0
"""The goal: the 85,000 cycles in at most a minute (1,417 cycles/s over UDP and DDS)."""
FUZZ_GOAL_INPUTS = 1_000_000
"""The goal: a million datagrams through the codec and the receive path."""


@dataclass(frozen=True)
class SuiteConfig:
    """The sizes of every measurement."""

    nmpc_cycles: int = 5_000
    """Cycles of the validation load cycle the NMPC and the policy each run."""
    gru_core: bench_gru_core.BenchConfig = field(default_factory=bench_gru_core.BenchConfig)
    """bench_gru_core's sizes."""
    policy: bench_policy.BenchConfig = field(default_factory=bench_policy.BenchConfig)
    """bench_policy's sizes."""
    graph: bench_graph.BenchConfig = field(default_factory=bench_graph.BenchConfig)
    """bench_graph's sizes (lockstep and real-time cycles)."""
    relay: bench_relay.RelayConfig = field(default_factory=bench_relay.RelayConfig)
    """bench_relay's sizes: the limit of the lockstep graph."""
    bridge_cycles: int = 10_000
    """Lockstep cycles through the bridge alone (bench_mabx)."""
    env: bench_env.BenchConfig = field(default_factory=bench_env.BenchConfig)
    """bench_env's sizes."""
    sysid_cycles: int = 5_000
    """Cycles of the sysid run the 85,000 are extrapolated from."""
    fuzz_inputs: int = 1_000_000
    """Datagrams fuzzed."""


FIGURES = ("policy_vs_nmpc", "agent_step_vs_nmpc_step", "policy_runtime", "agent_turnaround", "selector_turnaround",
           "loop_latency", "lockstep_relay", "lockstep_gru", "lockstep_mabx", "lockstep_cpu", "lockstep_bridge",
           "env_single",
           "env_batched", "gru_core_single", "gru_core_batched", "plant_fit_time", "plant_fit_accuracy", "sysid",
           "codec_fuzz")
"""Every figure's key in ``results.json``, in table order."""

QUICK = SuiteConfig(
    nmpc_cycles=40, gru_core=bench_gru_core.BenchConfig(single_steps=500, batch_steps=50, repeats=1),
    policy=bench_policy.BenchConfig(single_actions=500, batch_calls=50, repeats=1),
    graph=bench_graph.BenchConfig(lockstep_cycles=60, realtime_cycles=25), relay=bench_relay.QUICK, bridge_cycles=100,
    env=bench_env.BenchConfig(single_episodes=1, batch_sizes=(16,), repeats=1), sysid_cycles=150, fuzz_inputs=2_000)
"""``--quick``: every figure from runs of seconds."""


@dataclass
class Figure:
    """One row of the results table."""

    figure: str
    """What is measured, in words."""
    value: float
    """The figure, in ``unit``."""
    unit: str
    """Its unit."""
    text: str
    """The value as the table prints it, with what it is made of."""
    goal: str
    """The goal, in words ("" where there is none)."""
    met: bool | None
    """Whether the goal is met (``None`` where there is none)."""
    command: str
    """The command that measures this figure alone."""
    how: str
    """measured, recorded (taken from a file) or extrapolated, and from what."""
    beside: str = ""
    """The paper's or the published MATLAB model's figure for the same thing, what it measured and on what."""
    machine: dict | None = field(default_factory=machine)
    """``timing.machine()`` right after the measurement; ``None`` for a recorded figure (see ``how``)."""


def _us(value: float) -> str:
    return f"{value / 1000:.2f} ms" if value >= 1000 else f"{value:.1f} µs"


def nmpc_figures(config: SuiteConfig) -> tuple[dict[str, Figure], dict]:
    """Policy evaluation against the NMPC's solve, and the whole agent step against the NMPC's step."""
    result = bench_nmpc.measure(bench_nmpc.BenchConfig(cycles=config.nmpc_cycles))
    agent, ratios = result["config"]["agent"], result["ratios_of_medians"]
    solve, act = result["nmpc"]["solve_us"], result[agent]["act_us"]
    step, agent_step = result["nmpc"]["step_us"], result[agent]["agent_step_us"]
    command = f"python bench/bench_nmpc.py --cycles {config.nmpc_cycles}"
    how = (f"measured: both in `h2df agent validate`'s closed loop, {config.nmpc_cycles:,} cycles of the generated "
           "validation cycle on the shipped GRU plant, the NMPC at its default (public) formulation")
    figures = {
        "policy_vs_nmpc": Figure(
            f"NMPC solve time over {agent.upper()} policy evaluation (medians)",
            ratios["nmpc_solve_over_policy_act"], "x",
            f"{ratios['nmpc_solve_over_policy_act']:.0f}x (solve {_us(solve['median'])}, p99 {_us(solve['p99'])}; "
            f"policy {_us(act['median'])}, p99 {_us(act['p99'])})",
            f">= {bench_nmpc.GOAL_RATIO:.0f}x", result["goal_met"], command, how,
            "the paper: the policy needs 6x less computation than a GRU-based MPC"),
        "agent_step_vs_nmpc_step": Figure(
            f"NMPC step (observer + solve) over the whole {agent.upper()} agent step (medians)",
            ratios["nmpc_step_over_agent_step"], "x",
            f"{ratios['nmpc_step_over_agent_step']:.0f}x (NMPC {_us(step['median'])}; agent core "
            f"{_us(agent_step['median'])}: GRU observer, observation, policy, bookkeeping)", "", None, command, how),
    }
    return figures, result


def gru_core_figures(config: SuiteConfig) -> tuple[dict[str, Figure], dict]:
    """The NumPy GRU plant core: single steps per second, and batched plants against single steps."""
    result = bench_gru_core.measure(load_plant(DEFAULT_PLANT_DIR), config.gru_core)
    goals, n = result["goals"], config.gru_core.batch_size
    command = "python bench/bench_gru_core.py --plant ros_ws/src/h2df_plant/h2df_plant/data/plant_test502"
    how = f"measured: best of {config.gru_core.repeats} repeats, the shipped plant"
    return {
        "gru_core_single": Figure(
            "NumPy GRU plant core, single steps", result["single_steps_per_s"], "steps/s",
            f"{result['single_steps_per_s']:,.0f} steps/s = {result['single_over_limit']:.2f} x the limit, the same "
            f"arithmetic as one NumPy expression ({result['limit_single_steps_per_s']:,.0f})",
            f">= {goals['single_steps_per_s']:,} steps/s",
            result["single_steps_per_s"] >= goals["single_steps_per_s"], command, how),
        "gru_core_batched": Figure(
            f"NumPy GRU plant core, {n} plants batched, over single steps", result["batched_over_single"], "x",
            f"{result['batched_over_single']:.1f}x ({result['batched_plant_steps_per_s']:,.0f} plant-steps/s)",
            f">= {goals['batched_over_single']:.0f}x", result["batched_over_single"] >= goals["batched_over_single"],
            command, how),
    }, result


def policy_figures(config: SuiteConfig) -> tuple[dict[str, Figure], dict]:
    """The NumPy policy runtime per action, the shipped PPO policy."""
    result = bench_policy.measure(load_policy(shipped_policy("ppo")), config.policy)
    return {"policy_runtime": Figure(
        "NumPy policy runtime, shipped PPO, one observation per call", result["single_us_per_action"], "µs",
        f"{result['single_us_per_action']:.1f} µs per action ({result['batched_us_per_action']:.2f} µs batched by "
        f"{config.policy.batch_size}); the limit, its layers as one fused expression: "
        f"{result['limit_us_per_action']:.1f} µs = {result['limit_over_policy']:.2f} of the policy's time",
        f"<= {bench_policy.GOAL_US:.0f} µs", result["goal_met"],
        "python bench/bench_policy.py --policy ros_ws/src/h2df_agent/h2df_agent/data/policies/ppo",
        f"measured: best of {config.policy.repeats} repeats")}, result


def graph_figures(config: SuiteConfig, runs: pathlib.Path) -> tuple[dict[str, Figure], dict]:
    """Agent and selector turnaround in real time, and lockstep cycles per second (GRU plant; bridge over UDP), each
    lockstep figure as a ratio to its limit: the bare relay with the graph's executor, the GRU-plant graph."""
    relay = bench_relay.measure(config.relay)
    result = bench_graph.measure(config.graph, runs) | {"relay": relay}
    real, goals = result["realtime"], bench_graph.GOALS
    agents = real["agent_turnaround_us"]
    worst = max(figures["p99"] for figures in agents.values())
    selector, loop = real["selector_turnaround_us"], real["loop_latency_us"]
    command = "python bench/bench_graph.py"
    how = (f"measured: the stamps of a real-time graph run ({config.graph.realtime_cycles} cycles of 0.08 s, GRU "
           f"plant, the agents {', '.join(agents)}, selector, recorder)")
    figures = {
        "agent_turnaround": Figure(
            "agent node turnaround p99, real time (engine cycle received to candidate published)", worst, "µs",
            ", ".join(f"{agent} p99 {_us(f['p99'])} (median {_us(f['median'])})" for agent, f in agents.items()),
            f"p99 <= {_us(goals['agent_turnaround_p99_us'])}", result["goals_met"]["agent_turnaround_p99_us"],
            command, how, "the paper: 1 ms turnaround, the policy on a Raspberry Pi 400 over UDP to the MABX"),
        "selector_turnaround": Figure(
            "selector node turnaround p99, real time (its last awaited input received to actuation published)",
            selector["p99"], "µs", f"p99 {_us(selector['p99'])} (median {_us(selector['median'])}, max "
                                   f"{_us(selector['max'])})",
            f"p99 <= {_us(goals['selector_turnaround_p99_us'])}", result["goals_met"]["selector_turnaround_p99_us"],
            command, how),
        "loop_latency": Figure(
            "loop latency p99, real time (engine cycle received by the selector to actuation published)",
            loop["p99"], "µs", f"p99 {_us(loop['p99'])} (median {_us(loop['median'])}, max {_us(loop['max'])})", "",
            None, command, how),
    }
    graph_agents = str(bench_relay.GRAPH_AGENTS)
    relays = {executor: by_agents[graph_agents] for executor, by_agents in relay["relay"].items()
              if graph_agents in by_agents}
    limit = relays[bench_relay.GRAPH_EXECUTOR]["cycles_per_s"]
    figures["lockstep_relay"] = Figure(
        f"the limit: a bare rclpy relay with the graph's topology (source, {graph_agents} agents, selector, recorder): "
        "cycles per second", limit, "cycles/s", ", ".join(
            f"{executor} executor {figures_['cycles_per_s']:,.0f} cycles/s" for executor, figures_ in relays.items())
        + f"; every cycle recorded: {all(figures_['every_cycle_recorded'] for figures_ in relays.values())}", "",
        None, "python bench/bench_relay.py", f"measured: {config.relay.cycles:,} cycles per relay, "
        f"{int(graph_agents) + 3} processes, reliable QoS, nothing but the relaying")
    limits = {"gru": (limit, "the bare relay", bench_relay.GOAL_GRAPH_OVER_RELAY),
              "mabx": (result["lockstep"]["gru"]["cycles_per_s"], "the GRU-plant graph",
                       bench_relay.GOAL_MABX_OVER_GRAPH)}
    for plant, what in (("gru", "GRU plant node"), ("mabx", "bridge and virtual MABX over UDP")):
        run = result["lockstep"][plant]
        over, name, goal = limits[plant]
        ratio = run["cycles_per_s"] / over
        figures[f"lockstep_{plant}"] = Figure(
            f"lockstep graph, {what}: cycles per second", run["cycles_per_s"], "cycles/s",
            f"{run['cycles_per_s']:,.0f} cycles/s = {ratio:.2f} of {name} ({over:,.0f}), {run['missing_cycles']} "
            f"cycles missing of {run['cycles']:,}", f"every cycle in the bag, >= {goal} of {name}",
            run["every_cycle_recorded"] and run["missing_cycles"] == 0 and ratio >= goal, command,
            f"measured: {config.graph.lockstep_cycles:,} lockstep cycles of the whole graph (agents, selector, "
            "reference, recorder)")
    gru = result["lockstep"]["gru"]
    cpu, waits = gru["cpu_ms_per_cycle"], gru["waits_per_cycle"]
    by_node = ", ".join(f"{name} {cpu[name]:.2f} ({waits[name]:.1f} waits)" for name in sorted(cpu, key=cpu.get,
                                                                                          reverse=True))
    figures["lockstep_cpu"] = Figure(
        "lockstep graph, GRU plant node: CPU time per cycle, node by node (user and system), and its threads' waits "
        "per cycle", gru["cpu_ms_per_cycle_total"], "ms", f"{by_node}; all {gru['cpu_ms_per_cycle_total']:.1f} ms",
        "", None, command, "measured: each node's /proc/PID/stat and its threads' voluntary context switches (Fast "
        "DDS's excluded) from a tenth of the lockstep run above to the latest of its five to nine tenths at which "
        "every node still ran its cycles; both cores busy, so the rate is about 2 / the sum")
    return figures, result


def bridge_figures(config: SuiteConfig, runs: pathlib.Path) -> tuple[dict[str, Figure], dict]:
    """Lockstep cycles per second of the virtual MABX, the bridge node and one node answering each cycle."""
    result = bench_mabx.lockstep_through_bridge(bench_mabx.BenchConfig(cycles=config.bridge_cycles), runs)
    return {"lockstep_bridge": Figure(
        "lockstep over UDP through the bridge node alone: cycles per second", result["cycles_per_s"], "cycles/s",
        f"{result['cycles_per_s']:,.0f} cycles/s over {result['cycles']:,} cycles, in order: {result['contiguous']}, "
        f"without the host's command: {result['cycles_without_host_command']}",
        f">= {bench_mabx.GOALS['lockstep_cycles_per_s']:,} cycles/s, none lost", bench_mabx.lockstep_goal_met(result),
        "python bench/bench_mabx.py", f"measured: {config.bridge_cycles:,} cycles; the virtual MABX and the bridge "
        "as processes, this process the ROS node answering each cycle")}, result


def env_figures(config: SuiteConfig) -> tuple[dict[str, Figure], dict]:
    """H2DF-v0 throughput on one core: one env, and the batched VecEnv (with state augmentation)."""
    affinity = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(affinity)})   # one core, as bench_env runs
    try:
        result = bench_env.measure(load_plant(DEFAULT_PLANT_DIR), config.env)
    finally:
        os.sched_setaffinity(0, affinity)
    augmented, goals = result["augmented"], bench_env.GOALS
    batched = {n: augmented[f"batched_{n}_env_steps_per_s"] for n in config.env.batch_sizes}
    best = max(batched, key=batched.get)
    command = "python bench/bench_env.py"
    how = f"measured: best of {config.env.repeats} repeats of whole episodes, one core, state augmentation"
    return {
        "env_single": Figure(
            "env throughput, one H2DF-v0 env", augmented["single_steps_per_s"], "steps/s",
            f"{augmented['single_steps_per_s']:,.0f} steps/s = {result['single_over_gru_core']:.2f} of the limit, the "
            f"bare GRU core's steps ({result['gru_core_steps_per_s']:,.0f}); without augmentation "
            f"{result['not_augmented']['single_steps_per_s']:,.0f}",
            f">= {goals['single_steps_per_s']:,} steps/s and >= {goals['single_over_gru_core']} of the limit",
            result["goals_met"]["single_steps_per_s"] and result["goals_met"]["single_over_gru_core"], command, how),
        "env_batched": Figure(
            "env throughput, batched VecEnv", batched[best], "env-steps/s",
            ", ".join(f"{n} plants {rate:,.0f}" for n, rate in batched.items()) + " env-steps/s",
            f">= {goals['batched_env_steps_per_s']:,} env-steps/s (16 or more plants)",
            result["goals_met"]["batched_env_steps_per_s"], command, how),
    }, result


def plant_fit_figures() -> tuple[dict[str, Figure], dict]:
    """The shipped plant's fit time and its accuracy on Test_502's last 5 %, as recorded by ``make plant-model``."""
    recorded = json.loads(PLANT_FIT_METRICS.read_text())
    test, training = recorded["test"], recorded["training"]
    how = (f"recorded by `make plant-model` ({PLANT_FIT_METRICS.relative_to(REPOSITORY)}): a 10-minute fit, taken "
           "as recorded, not re-run by make bench")
    worst = max(test, key=lambda name: test[name]["rmspe"])
    below_published = all(test[name]["rmse"] <= PUBLISHED_MODEL_TEST_RMSE[name] for name in PUBLISHED_MODEL_TEST_RMSE)
    return {
        "plant_fit_time": Figure(
            "GRU plant fit, training time (default config, 1 thread)", training["seconds"], "s",
            f"{training['seconds']:.0f} s ({training['epochs']} epochs, stopped by {training['stopped_because']})",
            f"<= {FIT_GOAL_S:.0f} s", training["seconds"] <= FIT_GOAL_S,
            "make plant-model", how, "the published MATLAB training: 73 min", None),
        "plant_fit_accuracy": Figure(
            f"GRU plant, largest RMSPE on Test_502's last 5 % ({recorded['samples']['test']:,} cycles)",
            test[worst]["rmspe"], "%",
            f"{test[worst]['rmspe']:.2f} % ({worst}); RMSE " + ", ".join(
                f"{name} {test[name]['rmse']:.3g} (published {PUBLISHED_MODEL_TEST_RMSE[name]})" for name in test),
            f"every RMSPE < {PAPER_RMSPE_PCT} % (the paper) and RMSE <= the published model's",
            test[worst]["rmspe"] < PAPER_RMSPE_PCT and below_published,
            "h2df plant eval --model ros_ws/src/h2df_plant/h2df_plant/data/plant_test502 --data BAG --split test",
            how, "the published MATLAB model 0271 on the same cycles (it was trained on them): RMSE " + ", ".join(
                f"{name} {value}" for name, value in PUBLISHED_MODEL_TEST_RMSE.items()) + ", largest RMSPE "
            f"{max(PUBLISHED_MODEL_TEST_RMSPE.values())} %; the paper: every RMSPE below {PAPER_RMSPE_PCT} %", None),
    }, recorded


def sysid_figures(config: SuiteConfig, runs: pathlib.Path) -> tuple[dict[str, Figure], dict]:
    """The time to record 85,000 sysid cycles, extrapolated from a shorter ``h2df rig sysid`` run: its start and
    end (the virtual MABX started, the link bound, the bag closed) once, and the cycles at the rate it recorded them
    (from the bag's log times)."""
    bag = runs / "sysid_bag"
    summary = run_sysid(SysidConfig(cycles=config.sysid_cycles), bag, runs)
    logged_ns = [stamp for _, stamp, _ in read_messages(bag, [ENGINE_CYCLE_TOPIC])]
    span_s = (logged_ns[-1] - logged_ns[0]) / 1e9
    rate = (len(logged_ns) - 1) / span_s
    overhead_s = summary["seconds"] - span_s
    extrapolated = overhead_s + (SYSID_CYCLES - 1) / rate
    return {"sysid": Figure(
        f"time to record {SYSID_CYCLES:,} sysid cycles (virtual MABX, lockstep over UDP, into MCAP)", extrapolated,
        "s", f"{extrapolated:.0f} s ({rate:,.0f} cycles/s, and {overhead_s:.1f} s to start and stop; "
             f"{summary['cycles']:,} cycles in {summary['seconds']:.1f} s)",
        f"<= {SYSID_GOAL_S:.0f} s ({SYSID_CYCLES / SYSID_GOAL_S:,.0f} cycles/s)",
        extrapolated <= SYSID_GOAL_S, f"h2df rig sysid --cycles {config.sysid_cycles} --out BAG",
        f"extrapolated: the start and stop of a {config.sysid_cycles:,}-cycle run (its time less the span of its "
        f"cycles in the bag) and {SYSID_CYCLES:,} cycles at the rate it recorded them",
        f"the paper: {SYSID_CYCLES:,} cycles on the engine, in real time {SYSID_CYCLES * CYCLE_TIME_S:,.0f} s",
    )}, summary


def fuzz_figures(config: SuiteConfig) -> tuple[dict[str, Figure], dict]:
    """Datagrams fuzzed through the codec and the bridge's receive path, crashes and misfiled ones."""
    result = bench_fuzz.measure(bench_fuzz.FuzzConfig(inputs=config.fuzz_inputs))
    fuzz = result["fuzz"]
    return {"codec_fuzz": Figure(
        "codec and receive-path fuzz: datagrams", fuzz["inputs"], "datagrams",
        f"{fuzz['inputs']:,} datagrams: {fuzz['crashes']} crashes, {fuzz['misfiled']} misfiled, "
        f"{fuzz['rejected']:,} of {fuzz['invalid']:,} invalid rejected ({fuzz['inputs_per_s']:,.0f} per s)",
        f"{FUZZ_GOAL_INPUTS:,} datagrams, zero crashes, every invalid one rejected and counted",
        result["goals_met"] and fuzz["inputs"] >= FUZZ_GOAL_INPUTS, f"python bench/bench_fuzz.py --inputs "
        f"{config.fuzz_inputs}", f"measured: {config.fuzz_inputs:,} datagrams of every kind bench_fuzz makes, seed 0",
    )}, result


def markdown(results: dict) -> str:
    """``results.md``: what ran, the table (figure, value, goal, met?, the paper's or the published model's figure,
    machine, command) and how each figure was got."""
    rows = ["| figure | value | goal | met? | the paper / the published model | machine | command |",
            "|---|---|---|---|---|---|---|"]
    notes: dict[str, int] = {}   # how a figure was got -> its note's number
    for figure in results["figures"].values():
        i = notes.setdefault(figure["how"], len(notes) + 1)
        m = figure["machine"]
        where = ("as recorded" if m is None
                 else f"{m['processor']}, {m['cpus']} CPUs, load {m['load_average_1min']:.1f}")
        met = {True: "yes", False: "**no**", None: "-"}[figure["met"]]
        rows.append(f"| {figure['figure']} [{i}] | {figure['text']} | {figure['goal'] or '-'} | {met} | "
                    f"{figure['beside'] or '-'} | {where} | `{figure['command']}` |")
    m = results["machine"]
    head = (f"{'Quick run (short runs, not the figures)' if results['quick'] else 'Full run'} of `python "
            f"bench/run_all.py{' --quick' if results['quick'] else ''}`, {results['started']}, "
            f"{results['seconds']:.0f} s; Python {m['python']}, NumPy {m['numpy']}, {m['cpus']} CPUs.")
    return "\n".join([head, "", *rows, "", *(f"[{i}] {how}." for how, i in notes.items())]) + "\n"


def run(config: SuiteConfig, quick: bool, runs: pathlib.Path) -> dict:
    """Measure every figure (runs and bags under ``runs``); the results as ``results.json`` holds them."""
    started, start = time.strftime("%Y-%m-%d %H:%M:%S %z"), time.monotonic()
    steps = {"nmpc": lambda: nmpc_figures(config), "policy": lambda: policy_figures(config),
             "gru_core": lambda: gru_core_figures(config),
             "env": lambda: env_figures(config), "graph": lambda: graph_figures(config, runs),
             "bridge": lambda: bridge_figures(config, runs),
             "sysid": lambda: sysid_figures(config, runs), "fuzz": lambda: fuzz_figures(config),
             "plant_fit": plant_fit_figures}
    figures, details = {}, {}
    for name, step in tqdm(steps.items(), desc="bench suite", unit="measurement", disable=None):
        new, details[name] = step()
        figures.update(new)
    return {"quick": quick, "started": started, "seconds": time.monotonic() - start, "config": asdict(config),
            "machine": machine(), "figures": {key: asdict(figures[key]) for key in FIGURES}, "details": details}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs (about a minute): checks the suite works")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).resolve().parent,
                        help="folder for results.json and results.md (default: bench/)")
    args = parser.parse_args()
    os.environ.update(loopback_environment())   # DDS on loopback, as env.sh puts it
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))   # apart from other runs on this machine
    with tempfile.TemporaryDirectory(prefix="bench_runs_") as runs:
        results = run(QUICK if args.quick else SuiteConfig(), args.quick, pathlib.Path(runs))
    bad = [key for key, figure in results["figures"].items() if not math.isfinite(figure["value"])]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.out / "results.md").write_text(markdown(results))
    print(markdown(results))
    print(f"wrote {args.out / 'results.json'} and {args.out / 'results.md'}")
    if bad:
        raise SystemExit(f"no finite value for: {', '.join(bad)}")


if __name__ == "__main__":
    main()
