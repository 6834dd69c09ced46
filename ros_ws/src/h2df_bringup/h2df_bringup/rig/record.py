"""The run directory of a rig run, the same whoever starts the graph (the runner, ``rig.launch.py``) (pure: no
rclpy, no process)::

    RUN_DIR/bag/              the recorder's bag
    RUN_DIR/config.json       the run's choices and, per node, its command line, parameters and exit status
    RUN_DIR/logs/<node>.log   each node's output
    RUN_DIR/parameters.yaml   a launch's run: what it sets on each node after the parameter file (the runner
                              gives the same on each node's command line)

:func:`make_run_dir` creates it (never over another run), :func:`write_config` writes ``config.json``, as often
as what it holds changes; :func:`write_parameters` writes ``parameters.yaml``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

from h2df_bringup.processes import parameter_text
from h2df_bringup.rig.plan import GraphPlan, NodeLaunch

LOG_DIR = "logs"
CONFIG_FILE = "config.json"
PARAMETERS_FILE = "parameters.yaml"


def make_run_dir(run_dir: pathlib.Path) -> None:
    """Create ``run_dir`` and its ``logs/``; ``FileExistsError`` if it exists (a run never overwrites another)."""
    if run_dir.exists():
        raise FileExistsError(f"{run_dir} exists; a run never overwrites another: choose another run directory")
    (run_dir / LOG_DIR).mkdir(parents=True)


def log_path(plan: GraphPlan, name: str) -> pathlib.Path:
    """``RUN_DIR/logs/<name>.log``."""
    return plan.run_dir / LOG_DIR / f"{name}.log"


def node_entry(launch: NodeLaunch, command: list[str], parameters: dict[str, object], exit_status: int | None,
               **more) -> dict:
    """One node's entry of ``config.json``: what it is, how it was started, its parameters, its exit status, and
    ``more`` (the runner's kills and deaths)."""
    return {"package": launch.package, "executable": launch.executable, "role": launch.role.value,
            "command": command, "parameters": parameters, "exit_status": exit_status, **more}


def write_config(plan: GraphPlan, nodes: dict[str, dict], started_by: str) -> None:
    """``RUN_DIR/config.json``: the run's choices (``rig``), cycles, parameter file, source, ``started_by`` and
    ``nodes`` (name -> :func:`node_entry`)."""
    config = {"rig": dataclasses.asdict(plan.config), "cycles": plan.cycles, "params_file": str(plan.params_file),
              "source": plan.source, "started_by": started_by, "nodes": nodes}
    (plan.run_dir / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")


def write_parameters(plan: GraphPlan, parameters: dict[str, dict[str, object]]) -> pathlib.Path:
    """``RUN_DIR/parameters.yaml``, a ROS 2 parameter file of ``parameters`` (node name -> what the run sets on it),
    one ``/**/<node>`` section each (so it holds in any namespace), every value as ``-p`` takes it
    (:func:`~h2df_bringup.processes.parameter_text`); its path.

    A launch file passes it after the run's parameter file. launch_ros would write a dict of parameters into a
    file of its own with PyYAML, strings unquoted, and rcl reads an unquoted ``nan`` or ``1e5`` as a number: an
    agent given ``fault:=nan`` then refused its string parameter and exited."""
    lines = ["# What this run sets on each node, after the parameter file (config.json has both)."]
    for name, values in parameters.items():
        if values:
            lines += [f"/**/{name}:", "  ros__parameters:",
                      *(f"    {key}: {parameter_text(value)}" for key, value in values.items())]
    path = plan.run_dir / PARAMETERS_FILE
    path.write_text("\n".join(lines) + "\n")
    return path
