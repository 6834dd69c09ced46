"""``h2df engine ...``: fit and evaluate the virtual engine."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import numpy as np
from h2df_common.artifact import file_sha256, provenance
from h2df_plant.virtual_engine import DEFAULT_PARAMS_FILE, VirtualEngineParams

from h2df_training.cli import refuse_existing
from h2df_training.data_files import TEST_502, default_data_dir
from h2df_training.dataset import SPLITS, Cycles, load_dataset, split_chronological
from h2df_training.engine_data import as_cycles, read_test_file
from h2df_training.engine_fit import (
    EVALUATION_METHOD,
    FitConfig,
    fit_engine,
    plot_evaluation,
    run_open_loop,
)
from h2df_training.metrics import finite_range, fit_metrics, format_metrics


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Add the ``engine`` subcommands."""
    fit = commands.add_parser(
        "fit", help="fit the virtual engine's parameters to a logged test",
        description="Fit the virtual engine (h2df_plant.virtual_engine) to the first 80 % of a logged test by "
                    "staged least squares, and write its parameters as JSON with provenance and the metrics of "
                    "the last 5 %.")
    fit.add_argument("--data-file", type=pathlib.Path, default=None, metavar="MAT",
                     help=f"logged test (default: {TEST_502} in $H2DF_DATA_DIR)")
    fit.add_argument("--out", type=pathlib.Path, required=True, metavar="PARAMS.json",
                     help="parameter file to write (must not exist)")
    fit.add_argument("--max-evaluations", type=int, default=FitConfig.max_evaluations,
                     help=f"model evaluations per least-squares stage (default {FitConfig.max_evaluations})")
    fit.add_argument("--no-joint", action="store_true",
                     help="skip the joint refinement of all parameters (faster, a little less accurate)")
    fit.set_defaults(func=fit_command)

    evaluate = commands.add_parser(
        "eval", help="score the virtual engine on recorded engine cycles",
        description="Run the virtual engine open loop over the recorded actuation of a split, once with the "
                    "variability off (the deterministic mean response) and once with it on (seeded), and report "
                    "RMSE, RMSPE (relative to the range of the training part's targets) and R^2 of each. "
                    "Writes OUT.json and a plot OUT.png beside it (neither may exist).")
    source = evaluate.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", type=pathlib.Path, metavar="BAG_DIR", help="bag of EngineCycle messages")
    source.add_argument("--data-file", type=pathlib.Path, metavar="MAT", help="logged test, e.g. Test_502_NoPress.mat")
    evaluate.add_argument("--params", type=pathlib.Path, default=DEFAULT_PARAMS_FILE, metavar="PARAMS.json",
                          help="parameter file (default: the parameters fitted to Test_502, shipped)")
    evaluate.add_argument("--split", choices=SPLITS, default="test",
                          help="chronological part (80/15/5 %%) to score on (default: test)")
    evaluate.add_argument("--json", type=pathlib.Path, required=True, metavar="OUT.json",
                          help="metrics file to write (must not exist)")
    evaluate.add_argument("--seed", type=int, default=0, help="seed of the run with variability (default 0)")
    evaluate.add_argument("--warmup", type=int, default=200,
                          help="unscored cycles run before the split, so that its start is not a cold start")
    evaluate.set_defaults(func=eval_command)


def fit_command(args: argparse.Namespace) -> int:
    """Fit, write the parameter file, print the test metrics."""
    refuse_existing("--out", args.out)
    data_file = args.data_file or default_data_dir() / TEST_502
    config = FitConfig(max_evaluations=args.max_evaluations, joint_refinement=not args.no_joint)
    aligned = read_test_file(data_file)
    params, stages = fit_engine(aligned, config, progress=True)

    cycles = as_cycles(aligned)
    train, val, test = split_chronological(cycles)
    train_range = finite_range(train.outputs)
    start = len(train) + len(val)
    evaluation = run_open_loop(params, cycles.actuation, start, len(cycles))
    metrics = fit_metrics(evaluation.deterministic, test.outputs, train_range)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    params.save(args.out, provenance(
        {data_file.name: file_sha256(data_file), "samples": cycles.sha256()}, dataclasses.asdict(config), None,
        fitted_on=f"first {len(train)} of {len(cycles)} aligned samples (train part)",
        stage_rms_scaled_residual=stages, test_metrics_deterministic=metrics))
    print(f"wrote {args.out}")
    print(f"\n{data_file.name}, test: {len(test)} samples, open loop, variability off")
    print(format_metrics(metrics))
    return 0


@dataclasses.dataclass(frozen=True)
class _Recording:
    """Recorded cycles to evaluate on: all of them in time order, the split's range, and the training range."""

    cycles: Cycles
    """All recorded samples, in time order."""
    start: int
    """First sample of the split."""
    stop: int
    """One past its last sample."""
    train_range: np.ndarray
    """(4,) max - min of the training part's outputs, for the RMSPE."""
    context: dict[str, np.ndarray]
    """The logged hydrogen share and CA50 of the split, where the source logs them (a logged test)."""
    sha256: str
    """Hash of the source: the file's bytes, or a bag's samples (:meth:`Cycles.sha256`)."""


def _recording(args: argparse.Namespace) -> _Recording:
    """The recording named by ``--data`` or ``--data-file``, with the range of ``--split``."""
    if args.data is not None:
        dataset = load_dataset(args.data)
        cycles, parts, context = dataset.split("all"), (dataset.train, dataset.val, dataset.test), {}
        sha256 = dataset.sha256
    else:
        aligned = read_test_file(args.data_file)
        cycles = as_cycles(aligned)
        parts = split_chronological(cycles)
        context = {name: values for name, values in (("h2_energy_share_pct", aligned.h2_energy_share_pct),
                                                      ("ca50_deg", aligned.ca50_deg)) if np.isfinite(values).any()}
        sha256 = file_sha256(args.data_file)
    bounds = np.cumsum([0] + [len(p) for p in parts])
    start, stop = {"train": bounds[0:2], "val": bounds[1:3], "test": bounds[2:4], "all": (0, bounds[3])}[args.split]
    return _Recording(cycles, int(start), int(stop), finite_range(parts[0].outputs),
                      {name: values[start:stop] for name, values in context.items()}, sha256)


def eval_command(args: argparse.Namespace) -> int:
    """Run open loop over the split, print and write the metrics, plot."""
    plot = args.json.with_suffix(".png")
    refuse_existing("--json", args.json, plot)
    params = VirtualEngineParams.load(args.params)
    recording = _recording(args)
    measured = recording.cycles.outputs[recording.start:recording.stop]
    evaluation = run_open_loop(params, recording.cycles.actuation, recording.start, recording.stop,
                               args.warmup, args.seed)
    result = {
        "params": args.params.name, "params_sha256": file_sha256(args.params),
        "data": str(args.data or args.data_file), "data_sha256": recording.sha256, "split": args.split,
        "samples": len(measured), "method": EVALUATION_METHOD, "warmup": args.warmup, "seed": args.seed,
        "deterministic": fit_metrics(evaluation.deterministic, measured, recording.train_range),
        "with_variability": fit_metrics(evaluation.with_variability, measured, recording.train_range),
    }
    for name, logged in recording.context.items():
        simulated = getattr(evaluation, name)
        valid = np.isfinite(logged)
        result[f"{name}_rmse"] = float(np.sqrt(np.mean((simulated[valid] - logged[valid]) ** 2)))
    result["plot"] = plot.name
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    cycle = recording.cycles.cycle[recording.start:recording.stop]
    plot_evaluation(plot, cycle, measured, evaluation,
                    f"virtual engine on {pathlib.Path(result['data']).name}, {args.split} part, open loop")

    print(f"{result['params']} on {result['data']}, {args.split}: {len(measured)} samples, open loop")
    for run in ("deterministic", "with_variability"):
        print(f"\n{run.replace('_', ' ')}:")
        print(format_metrics(result[run]))
    for name in recording.context:
        print(f"{name}: RMSE {result[f'{name}_rmse']:.3g} against the logged values")
    print(f"\nwrote {args.json} and {plot}")
    return 0
