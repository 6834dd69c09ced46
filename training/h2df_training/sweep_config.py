"""A sweep file: the training-config fields a sweep varies and how, the validation that scores its trials, the
score it optimises, and the checks that refuse a bad file before anything starts (no Ray here).

A sweep file is YAML 1.2 or JSON (``docs/sweeps.md`` shows one in full)::

    train: {algo: ppo, timesteps: 200000}        # TrainConfig overrides for every trial, as `h2df agent train --config`
    grid:                                        # every combination once ...
      seed: [0, 1, 2]
      env.objective.c_change: [[0.05, 0.01, 0.01, 0.05], [0.2, 0.01, 0.01, 0.2]]
    search:                                      # ... or `samples` trials drawn by Optuna
      learning_rate: {loguniform: [1.0e-5, 1.0e-3]}
      ppo.n_epochs: {randint: [3, 10]}
      env.observation: {choice: [rate_aware, paper]}
    samples: 16
    metric: bench_imep_rmse_bar                  # <reference>_<score> or a training score
    mode: min
    early_stopping: {grace_steps: 100000, reduction_factor: 2}
    validation: {plant: virtual, references: {generated: generated, bench: docs/load_cycles/bench_cycle.csv},
                 config: {n_cycles: 5000}}
    plant: null                                  # the GRU plant trained on (default: the shipped one)
    resources: {cpus_per_trial: 1, max_concurrent_trials: null}

Paths in the file are taken relative to the directory the command runs in, and stored absolute.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import re
from dataclasses import dataclass

from h2df_agent.reference import read_load_cycle_csv
from h2df_plant.gru import DEFAULT_PLANT_DIR
from h2df_common.yaml12 import read_yaml_file

from h2df_training.agent_train import TrainConfig
from h2df_training.config import overridden
from h2df_training.validation import ValidationConfig

BENCH_CYCLE = pathlib.Path(__file__).resolve().parents[2] / "docs" / "load_cycles" / "bench_cycle.csv"
"""The bench-shaped validation load cycle of the repository (``bench/make_load_cycles.py``)."""
DEFAULT_REFERENCES = {"generated": "generated", "bench": str(BENCH_CYCLE)}
VALIDATION_SCORES = ("imep_rmse_bar", "imep_rmse_steady_bar", "imep_rmse_transient_bar", "doi_h2_travel",
                     "cycles_above_any_hard_limit")
"""Scores of each validation run (``<reference>_<score>``); ``doi_h2_travel`` is the hydrogen injection's mean
change per cycle as a share of its rate limit."""
TRAINING_SCORES = ("final_mean_return", "best_mean_return", "env_steps", "training_s")
"""Scores of the training run: the learning curve's last and best mean return, its steps and wall time."""
RANGES = ("uniform", "loguniform", "randint")
"""Search dimensions over an interval [low, high] (``randint``: whole numbers, both ends included)."""
SECTIONS = ("train", "grid", "search", "samples", "metric", "mode", "early_stopping", "validation", "plant",
            "resources")


@dataclass(frozen=True)
class Dimension:
    """One varied field: its dotted path in the training config and the values it takes."""

    path: str
    """E.g. ``env.objective.c_change``."""
    kind: str
    """``grid``, ``choice`` (one of ``values``) or one of :data:`RANGES` (``values`` is (low, high))."""
    values: tuple

    @property
    def categorical(self) -> bool:
        """Whether the field takes one of listed values (grid or choice), not a number from a range."""
        return self.kind not in RANGES


@dataclass(frozen=True)
class EarlyStopping:
    """ASHA on the learning curve's mean return: at ``grace_steps`` x ``reduction_factor``^k environment steps,
    only the best 1 / ``reduction_factor`` of the trials that got there go on."""

    grace_steps: int
    reduction_factor: float
    max_steps: int
    """The longest trial's environment steps (ASHA's last rung lies below it)."""


@dataclass(frozen=True)
class Sweep:
    """A checked sweep file, paths absolute."""

    source: str
    """The file it was read from."""
    train: dict
    """Overrides of :class:`TrainConfig` shared by every trial (nested, as in ``config.json``)."""
    dimensions: tuple[Dimension, ...]
    search: bool
    """Optuna draws ``samples`` trials (else every combination of the grid runs once)."""
    samples: int
    metric: str
    mode: str
    early_stopping: EarlyStopping | None
    plant: str
    validation_plant: str | None
    """``None``: each trial's policy is validated on the plant it was trained on."""
    references: dict[str, str]
    """Name -> ``generated`` or a CSV load cycle; each name prefixes its scores."""
    validation: dict
    """Overrides of :class:`ValidationConfig`."""
    cpus_per_trial: float
    max_concurrent_trials: int | None

    @property
    def trial_count(self) -> int:
        """How many trials the sweep runs."""
        if self.search:
            return self.samples
        count = 1
        for dimension in self.dimensions:
            count *= len(dimension.values)
        return count

    @property
    def score_names(self) -> list[str]:
        """Every score of a trial of this sweep."""
        return score_names(self.references)

    def values(self, tune_config: dict) -> dict:
        """The varied fields' values of a trial from its Tune config (categorical values travel as JSON text)."""
        values = {}
        for d in self.dimensions:
            value = tune_config[d.path]
            values[d.path] = (json.loads(value) if d.categorical else int(value) if d.kind == "randint"
                              else float(value))
        return values

    def train_config(self, values: dict) -> TrainConfig:
        """The training config of a trial with ``values`` (dotted path -> value)."""
        return overridden(TrainConfig(), merged(self.train, nested(values)), "sweep trial")

    def validation_config(self) -> ValidationConfig:
        """The validation config of every trial."""
        return overridden(ValidationConfig(), self.validation, f"{self.source}: validation.config")

    def to_json(self) -> dict:
        """The sweep as plain data (``sweep.json``); :func:`sweep_from_json` reads it back."""
        return dataclasses.asdict(self)


def sweep_from_json(data: dict) -> Sweep:
    """The :class:`Sweep` of :meth:`Sweep.to_json`."""
    data = dict(data)
    data["dimensions"] = tuple(Dimension(d["path"], d["kind"], tuple(d["values"])) for d in data["dimensions"])
    if data["early_stopping"] is not None:
        data["early_stopping"] = EarlyStopping(**data["early_stopping"])
    return Sweep(**data)


def score_names(references) -> list[str]:
    """Every score of a trial validated on ``references`` (names): ``<reference>_<score>``, then the training's."""
    return [f"{name}_{score}" for name in references for score in VALIDATION_SCORES] + list(TRAINING_SCORES)


def nested(values: dict) -> dict:
    """``{"env.objective.c_change": v}`` as ``{"env": {"objective": {"c_change": v}}}``."""
    tree: dict = {}
    for path, value in values.items():
        *parents, leaf = path.split(".")
        node = tree
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def merged(base: dict, changes: dict) -> dict:
    """``base`` with ``changes`` laid over it, mappings merged key by key."""
    result = dict(base)
    for key, value in changes.items():
        both_mappings = isinstance(value, dict) and isinstance(result.get(key), dict)
        result[key] = merged(result[key], value) if both_mappings else value
    return result


def check_path(path: object, where: str) -> str:
    """``path`` if it names a field of :class:`TrainConfig` (dotted for nested ones); ``ValueError`` otherwise."""
    node = TrainConfig()
    parts = str(path).split(".")
    for depth, part in enumerate(parts):
        names = [f.name for f in dataclasses.fields(node)] if dataclasses.is_dataclass(node) else []
        if part not in names:
            at = ".".join(parts[:depth]) or "the training config"
            known = ", ".join(names) if names else f"none: {at} is a value, not a group of settings"
            raise ValueError(f"{where}: {path} is not a training setting ({part!r} unknown in {at}; known: {known})")
        node = getattr(node, part)
    return str(path)


def read_sweep(path: str | pathlib.Path) -> Sweep:
    """The checked sweep of the file ``path``: ``ValueError`` naming the section and field of anything wrong
    (an unknown field, an empty search space, a bad value, an unknown metric), ``FileNotFoundError`` for a
    missing file or a missing path in it."""
    data = read_yaml_file(path) or {}
    source = str(path)
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a mapping of sections ({', '.join(SECTIONS)})")
    unknown = sorted(set(data) - set(SECTIONS), key=str)
    if unknown:
        raise ValueError(f"{source}: unknown section(s) {', '.join(map(str, unknown))}; known: {', '.join(SECTIONS)}")
    train = section(data, "train", source)
    if "training_plants" in train:
        train["training_plants"] = absolute_paths(train["training_plants"])
    base = overridden(TrainConfig(), train, f"{source}: train")
    dimensions, search = read_dimensions(data, source)
    configs = [base] + [trial_config(train, d, value, source) for d in dimensions
                        for value in checked_values(d, source)]

    validation = section(data, "validation", source)
    extra = sorted(set(validation) - {"plant", "references", "config"}, key=str)
    if extra:
        raise ValueError(f"{source}: validation: unknown field(s) {', '.join(map(str, extra))}; known: plant, "
                         "references, config")
    references = read_references(validation.get("references"), source)
    metric, mode = data.get("metric"), data.get("mode", "min")
    if metric not in score_names(references):
        raise ValueError(f"{source}: metric {metric!r} is not a score of this sweep; choose one of "
                         f"{', '.join(score_names(references))}")
    if mode not in ("min", "max"):
        raise ValueError(f"{source}: mode must be min or max (of {metric}), got {mode!r}")
    samples = data.get("samples", 8)
    if "samples" in data and not search:
        raise ValueError(f"{source}: samples counts the trials Optuna draws: give a search section, or leave "
                         "samples out (a grid runs every combination once)")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"{source}: samples must be a whole number of at least 1, got {samples!r}")
    validation_plant = validation.get("plant")
    sweep = Sweep(
        source=str(pathlib.Path(path).resolve()), train=train, dimensions=dimensions, search=search, samples=samples,
        metric=metric, mode=mode,
        early_stopping=read_early_stopping(data, max(c.total_timesteps for c in configs), source),
        plant=existing_path(data.get("plant") or DEFAULT_PLANT_DIR, "plant", source),
        validation_plant=(validation_plant if validation_plant in (None, "virtual")
                          else existing_path(validation_plant, "validation.plant", source)),
        references=references, validation=section(validation, "config", f"{source}: validation"),
        **read_resources(data, source))
    sweep.validation_config()
    return sweep


def section(data: dict, name: str, where: str) -> dict:
    """The mapping ``data[name]`` (empty when absent); ``ValueError`` if it is something else."""
    value = data.get(name) or {}
    if not isinstance(value, dict):
        raise ValueError(f"{where}: {name} must be a mapping, got {value!r}")
    return dict(value)


def read_dimensions(data: dict, source: str) -> tuple[tuple[Dimension, ...], bool]:
    """The varied fields of the ``grid`` or the ``search`` section, and whether it is a search."""
    grid, search = section(data, "grid", source), section(data, "search", source)
    if grid and search:
        raise ValueError(f"{source}: give a grid or a search, not both (Optuna draws every trial of a search: put "
                         "the grid's fields under search as {choice: [...]})")
    if not grid and not search:
        raise ValueError(f"{source}: the search space is empty: give a grid (field: [values]) or a search "
                         "(field: {choice|uniform|loguniform|randint: ...})")
    dimensions = []
    for path, spec in grid.items():
        where = f"{source}: grid.{path}"
        check_path(path, f"{source}: grid")
        if not isinstance(spec, list) or not spec:
            raise ValueError(f"{where}: the search space is empty: give a non-empty list of values")
        dimensions.append(Dimension(str(path), "grid", resolved_values(str(path), spec)))
    for path, spec in search.items():
        where = f"{source}: search.{path}"
        check_path(path, f"{source}: search")
        if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in ("choice", *RANGES):
            raise ValueError(f"{where}: give one of {{choice: [values]}}, {{uniform: [low, high]}}, "
                             f"{{loguniform: [low, high]}}, {{randint: [low, high]}}; got {spec!r}")
        kind, values = next(iter(spec.items()))
        values = values if isinstance(values, list) else [values]
        dimensions.append(Dimension(str(path), kind, resolved_values(str(path), values) if kind == "choice"
                                    else tuple(values)))
    return tuple(dimensions), bool(search)


def resolved_values(path: str, values: list) -> tuple:
    """The listed values of the field ``path``, each list of plant paths made absolute for ``training_plants``."""
    return tuple(absolute_paths(v) for v in values) if path == "training_plants" else tuple(values)


def checked_values(dimension: Dimension, source: str) -> tuple:
    """The values of ``dimension`` to try against the training config (a range: its ends), checked for shape."""
    where = f"{source}: {'grid' if dimension.kind == 'grid' else 'search'}.{dimension.path}"
    if dimension.categorical:
        if not dimension.values:
            raise ValueError(f"{where}: the search space is empty: give a non-empty list of values")
        return dimension.values
    low, high = dimension.values if len(dimension.values) == 2 else (None, None)
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (low, high))
    whole = dimension.kind != "randint" or all(isinstance(v, int) for v in (low, high))
    if not numbers or not whole or not low < high or (dimension.kind == "loguniform" and low <= 0):
        rule = {"uniform": "two numbers, low < high", "loguniform": "two numbers, 0 < low < high",
                "randint": "two whole numbers, low < high"}[dimension.kind]
        raise ValueError(f"{where}: {dimension.kind} needs [low, high] of {rule} (an empty or one-point range is "
                         f"no search space), got {list(dimension.values)}")
    return low, high


def trial_config(train: dict, dimension: Dimension, value: object, source: str) -> TrainConfig:
    """The training config with one varied field at ``value``; ``ValueError`` naming the field if it is refused."""
    try:
        return overridden(TrainConfig(), merged(train, nested({dimension.path: value})), "sweep")
    except ValueError as error:
        raise ValueError(f"{source}: {dimension.path} = {value!r} is refused: {error}") from None


def absolute_paths(paths: object) -> object:
    """A list of paths made absolute (anything else as it is, for the config's own check to name)."""
    return [str(pathlib.Path(p).resolve()) for p in paths] if isinstance(paths, list) else paths


def existing_path(path: object, name: str, source: str) -> str:
    """``path`` made absolute, if it exists; ``FileNotFoundError`` naming the field otherwise."""
    resolved = pathlib.Path(str(path)).resolve()
    if not resolved.exists():
        raise FileNotFoundError(f"{source}: {name}: {path} does not exist")
    return str(resolved)


def read_references(references: object, source: str) -> dict[str, str]:
    """The checked load cycles of the validation (default: the generated one and the bench-shaped one)."""
    references = DEFAULT_REFERENCES if references is None else references
    if not isinstance(references, dict) or not references:
        raise ValueError(f"{source}: validation.references must map names to load cycles (generated or a CSV), "
                         f"got {references!r}")
    checked = {}
    for name, cycle in references.items():
        if not re.fullmatch(r"[a-z][a-z0-9_]*", str(name)):
            raise ValueError(f"{source}: validation.references: name {name!r} must be lower-case letters, digits and "
                             "_ (it prefixes the scores)")
        if cycle == "generated":
            checked[name] = cycle
            continue
        checked[name] = existing_path(cycle, f"validation.references.{name}", source)
        try:
            read_load_cycle_csv(checked[name])
        except ValueError as error:
            raise ValueError(f"{source}: validation.references.{name}: {error}") from None
    return checked


def read_early_stopping(data: dict, max_steps: int, source: str) -> EarlyStopping | None:
    """ASHA's settings, or ``None`` without an ``early_stopping`` section."""
    if data.get("early_stopping") is None:
        return None
    spec = section(data, "early_stopping", source)
    extra = sorted(set(spec) - {"grace_steps", "reduction_factor"}, key=str)
    grace, factor = spec.get("grace_steps"), spec.get("reduction_factor", 2)
    if extra:
        raise ValueError(f"{source}: early_stopping: unknown field(s) {', '.join(map(str, extra))}; known: "
                         "grace_steps, reduction_factor")
    if isinstance(grace, bool) or not isinstance(grace, int) or grace < 1:
        raise ValueError(f"{source}: early_stopping.grace_steps must be a whole number of environment steps of at "
                         f"least 1, got {grace!r}")
    if isinstance(factor, bool) or not isinstance(factor, (int, float)) or factor <= 1:
        raise ValueError(f"{source}: early_stopping.reduction_factor must be a number above 1, got {factor!r}")
    return EarlyStopping(grace, float(factor), max_steps)


def read_resources(data: dict, source: str) -> dict:
    """``cpus_per_trial`` (default 1: one trial per core) and ``max_concurrent_trials`` (default: as many as fit)."""
    spec = section(data, "resources", source)
    extra = sorted(set(spec) - {"cpus_per_trial", "max_concurrent_trials"}, key=str)
    if extra:
        raise ValueError(f"{source}: resources: unknown field(s) {', '.join(map(str, extra))}; known: "
                         "cpus_per_trial, max_concurrent_trials")
    cpus, limit = spec.get("cpus_per_trial", 1), spec.get("max_concurrent_trials")
    if isinstance(cpus, bool) or not isinstance(cpus, (int, float)) or cpus <= 0:
        raise ValueError(f"{source}: resources.cpus_per_trial must be a number above 0, got {cpus!r}")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ValueError(f"{source}: resources.max_concurrent_trials must be a whole number of at least 1 or empty, "
                         f"got {limit!r}")
    return {"cpus_per_trial": float(cpus), "max_concurrent_trials": limit}
