"""``h2df plant ...``: fit, evaluate and import plant models."""

from __future__ import annotations

import argparse
import json
import pathlib

from h2df_plant.gru import GruPlant, load_plant, save_plant

from h2df_training.cli import UserError, refuse_existing
from h2df_training.data_files import TEST_502, default_data_dir
from h2df_training.dataset import SPLITS, load_dataset
from h2df_training.matlab_model import evaluate_on_test_file, import_matlab_model
from h2df_training.metrics import format_metrics


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Add the ``plant`` subcommands."""
    add_import_matlab(commands)
    add_fit(commands)
    add_eval(commands)


def add_import_matlab(commands: argparse._SubParsersAction) -> None:
    """``h2df plant import-matlab PAR NORM --out PLANT [--test-file MAT]``."""
    parser = commands.add_parser(
        "import-matlab", help="turn the published MATLAB GRU model into a plant artifact",
        description="Convert a published MATLAB GRU plant model (shared/data/h2df_engine/matlab_reference_model/) "
                    "into an h2df plant artifact, score it on a logged test (Test_502 by default) and store "
                    "the metrics in its spec.")
    parser.add_argument("par", type=pathlib.Path, help="the model, e.g. Par_2024_0008_0008_0271.mat")
    parser.add_argument("norm", type=pathlib.Path, help="its normalisation, 2024_480_to_507_GRU_normalized_post.mat")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="artifact directory to create (must not exist)")
    parser.add_argument("--test-file", type=pathlib.Path, default=None,
                        help=f"logged test to score it on (default: {TEST_502} in $H2DF_DATA_DIR)")
    parser.set_defaults(func=import_matlab_command)


def import_matlab_command(args: argparse.Namespace) -> int:
    """Import, score on the test file, write the artifact, print the metrics."""
    if args.out.exists():
        raise UserError(f"{args.out} exists; a plant artifact is never overwritten: choose another --out")
    test_file = args.test_file or default_data_dir() / TEST_502
    weights, spec = import_matlab_model(args.par, args.norm)
    spec["metrics"] = evaluate_on_test_file(GruPlant(weights, spec), test_file)
    save_plant(args.out, weights, spec)
    metrics = spec["metrics"]
    print(f"wrote {args.out} (from {args.par.name}, {args.norm.name})")
    for part in ("all", "test"):
        print(f"\n{metrics['data']}, {part}: {metrics['samples'][part]} samples, one open-loop run from a zero state")
        print(format_metrics(metrics[part]))
    return 0


def add_fit(commands: argparse._SubParsersAction) -> None:
    """``h2df plant fit --data BAG_DIR [--config FILE] --out RUN_DIR``."""
    parser = commands.add_parser(
        "fit", help="fit the GRU plant model to a bag of engine cycles",
        description="Fit the GRU plant model to a bag of EngineCycle messages (first 80 % train, next 15 % "
                    "validation, last 5 % test) with the paper's training settings, and write the run directory: "
                    "the artifact (RUN_DIR/plant/), metrics.json, config.json, training.json and PNG plots.")
    parser.add_argument("--data", type=pathlib.Path, required=True, metavar="BAG_DIR",
                        help="bag of h2df_msgs/EngineCycle on /h2df/engine_cycle (e.g. from `h2df data import`)")
    parser.add_argument("--config", type=pathlib.Path, default=None, metavar="FILE",
                        help="YAML or JSON file overriding settings of FitConfig (h2df_training.plant_fit)")
    parser.add_argument("--out", type=pathlib.Path, required=True, metavar="RUN_DIR",
                        help="run directory to create (must not exist)")
    parser.set_defaults(func=fit_command)


def fit_command(args: argparse.Namespace) -> int:
    """Fit, write the run directory, print the metrics of each split."""
    from h2df_training.plant_fit import fit_plant, load_config  # torch loads only for fit and eval

    metrics = fit_plant(args.data, load_config(args.config), args.out)
    training = metrics["training"]
    print(f"wrote {args.out}: kept epoch {training['best_epoch']} of {training['epochs']} "
          f"(stopped: {training['stopped_because']}), {training['seconds']:.0f} s")
    for split in ("train", "val", "test"):
        print(f"\n{split}: {metrics['samples'][split]} samples of one open-loop run over the bag")
        print(format_metrics(metrics[split]))
    return 0


def add_eval(commands: argparse._SubParsersAction) -> None:
    """``h2df plant eval --model PLANT --data BAG_DIR [--split ...] [--json OUT.json]``."""
    parser = commands.add_parser(
        "eval", help="score a plant artifact on a bag of engine cycles",
        description="Run the plant open loop over the whole bag from a zero state, fed the measured previous "
                    "IMEP, and print RMSE, RMSPE (relative to the range of the bag's training part) and R^2 "
                    "over one chronological part of it.")
    parser.add_argument("--model", type=pathlib.Path, required=True, metavar="PLANT", help="plant artifact directory")
    parser.add_argument("--data", type=pathlib.Path, required=True, metavar="BAG_DIR", help="bag of EngineCycle")
    parser.add_argument("--split", choices=SPLITS, default="test",
                        help="chronological part of the bag (80/15/5 %%) to score on (default: test)")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json",
                        help="also write the metrics here (must not exist)")
    parser.set_defaults(func=eval_command)


def eval_command(args: argparse.Namespace) -> int:
    """Score, print, and write the JSON."""
    from h2df_training.plant_fit import EVALUATION_METHOD, evaluate  # torch loads only for fit and eval

    if args.json is not None:
        refuse_existing("--json", args.json)
    plant = load_plant(args.model)
    data = load_dataset(args.data)
    _, metrics = evaluate(plant, data, [args.split])[args.split]
    samples = len(data.split(args.split))
    result = {"model": str(args.model), "data": str(args.data), "split": args.split, "samples": samples,
              "method": EVALUATION_METHOD, "metrics": metrics}
    print(f"{args.model} on {args.data}, {args.split}: {samples} samples of one open-loop run over the bag")
    print(format_metrics(metrics))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0
