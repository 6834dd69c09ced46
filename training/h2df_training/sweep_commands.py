"""``h2df agent sweep``: the command line of :mod:`h2df_training.sweep` (docs/sweeps.md)."""

from __future__ import annotations

import argparse
import os
import pathlib

from h2df_training.cli import UserError


def add_sweep(commands: argparse._SubParsersAction) -> None:
    """``h2df agent sweep --config SWEEP.yaml --out SWEEP_DIR [--storage ROOT] [--address ADDR]``, or
    ``h2df agent sweep --resume SWEEP_DIR``."""
    parser = commands.add_parser(
        "sweep", help="train and validate agents over a grid or an Optuna search of training settings on Ray Tune",
        description="Run `h2df agent train` for every trial of a sweep file (a grid over training settings, or "
                    "trials drawn by Optuna; ASHA stops bad trials early on their learning curves), validate each "
                    "policy on the sweep's load cycles (the generated one and the bench-shaped one by default) and "
                    "write SWEEP_DIR: trials/ (the run directories), results.csv and summary.md (best first), "
                    "scores.png and learning_curves.png. Ray runs embedded on this machine, one trial per core, "
                    "unless --address or RAY_ADDRESS names a cluster. The sweep file is checked before Ray starts. "
                    "See docs/sweeps.md.")
    parser.add_argument("--config", type=pathlib.Path, default=None, metavar="SWEEP.yaml",
                        help="the sweep file (YAML or JSON; docs/sweeps/ has examples)")
    parser.add_argument("--out", type=pathlib.Path, default=None, metavar="SWEEP_DIR",
                        help="sweep directory to create (must not exist); with --resume, the one to resume")
    parser.add_argument("--resume", nargs="?", const=True, default=None, metavar="SWEEP_DIR",
                        help="go on with an interrupted sweep: the trials not finished run, the finished ones are "
                             "kept (SWEEP_DIR here or as --out)")
    parser.add_argument("--storage", type=pathlib.Path, default=None, metavar="ROOT",
                        help="put the trials and Ray Tune's state in ROOT/<name of SWEEP_DIR> (a path every worker of "
                             "the cluster mounts, e.g. NFS) instead of in SWEEP_DIR")
    parser.add_argument("--address", default=None, metavar="ray://HOST:PORT",
                        help="the Ray cluster to run on (default: RAY_ADDRESS if set, else Ray embedded here)")
    parser.set_defaults(func=sweep_command)


def sweep_dir_of(args: argparse.Namespace) -> tuple[pathlib.Path, bool]:
    """The sweep directory of the command line and whether it is resumed; ``UserError`` for a contradiction."""
    resume_dir = None if args.resume in (None, True) else args.resume
    if args.resume is None:
        if args.config is None or args.out is None:
            raise UserError("give --config SWEEP.yaml and --out SWEEP_DIR (or --resume SWEEP_DIR)")
        return args.out, False
    if args.config is not None or args.storage is not None:
        raise UserError("--resume goes on with the sweep and storage recorded in SWEEP_DIR/sweep.json: leave out "
                        "--config and --storage")
    if resume_dir is not None and args.out is not None and pathlib.Path(resume_dir) != args.out:
        raise UserError(f"--resume {resume_dir} and --out {args.out} name two sweep directories: give one")
    if resume_dir is None and args.out is None:
        raise UserError("--resume needs the sweep directory: --resume SWEEP_DIR")
    return pathlib.Path(resume_dir or args.out), True


def sweep_command(args: argparse.Namespace) -> int:
    """Check the sweep, run or resume it, print where the results lie; exit 130 if it was interrupted."""
    from h2df_training import sweep as sweeps
    from h2df_training.sweep_config import read_sweep

    sweep_dir, resume = sweep_dir_of(args)
    if args.storage is not None and "://" in str(args.storage):
        raise UserError(f"--storage {args.storage}: give a filesystem path that every worker mounts (NFS or the "
                        "like); URIs are not supported")
    try:
        if resume:
            sweep, root = sweeps.read_sweep_dir(sweep_dir)
        else:
            sweep = read_sweep(args.config)
            root = sweeps.storage_root(sweep_dir, args.storage)
            sweeps.create_sweep_dir(sweep, args.config, sweep_dir, root)
    except (ValueError, FileExistsError) as error:
        raise UserError(str(error)) from None
    address = args.address or os.environ.get("RAY_ADDRESS") or None
    print(f"sweep {sweep.source}: {sweep.trial_count} trials, metric {sweep.metric} ({sweep.mode}); "
          f"Ray {'at ' + address if address else 'embedded here, ' + str(os.cpu_count()) + ' CPUs'}; "
          f"trials in {root}", flush=True)
    outcome = sweeps.run_sweep(sweep, sweep_dir, root, address, resume)
    print(f"{outcome['finished']} trials finished, {outcome['stopped early']} stopped early, {outcome['error']} "
          f"failed, {outcome['unfinished']} unfinished of {outcome['trials']}")
    print(f"wrote {sweep_dir / 'results.csv'}, summary.md, scores.png and learning_curves.png")
    if outcome["interrupted"]:
        print(f"interrupted: `h2df agent sweep --resume {sweep_dir}` runs the trials still to run")
        return 130
    return 0 if outcome["finished"] else 1
