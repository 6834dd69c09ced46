"""``h2df agent ...``: train, validate and export RL agents, and plot their learning curves."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

from h2df_agent.observation import LAYOUTS
from h2df_agent.shield import ACTION_MODES

from h2df_training.cli import UserError, refuse_existing
from h2df_training.config import load_config
from h2df_training.config import overridden
from h2df_training.sweep_commands import add_sweep

PLANT_UNDER_TEST_HELP = ("GRU plant artifact directory, 'virtual' for the virtual engine, or a virtual engine's "
                         "parameter file (PARAMS.json of `h2df engine fit`, e.g. fitted to another logged test)")
"""The help of ``--plant`` where a validation runs (``h2df_training.validation.plant_under_test``)."""


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Add the ``agent`` subcommands."""
    add_train(commands)
    add_validate(commands)
    add_compare(commands)
    add_curves(commands)
    add_fit_fallback(commands)
    add_sweep(commands)


def add_train(commands: argparse._SubParsersAction) -> None:
    """``h2df agent train --algo ppo|td3 [--no-augment] --plant PLANT --seed S --out RUN_DIR ...``."""
    parser = commands.add_parser(
        "train", help="train a PPO or TD3 agent on the GRU plant (H2DF-v0) and export its policy",
        description="Train a Stable-Baselines3 PPO or TD3 agent on H2DF-v0 over the GRU plant artifact, with the "
                    "paper's Table 2 defaults, evaluating it on fixed episodes for the learning curve, and write "
                    "the run directory: policy/ (the NumPy policy artifact), learning_curve.json/.png, "
                    "metrics.json, config.json, bag/ (MCAP), sb3_progress.csv (SB3's statistics of each update), "
                    "checkpoints/, best_model.zip (the exported model: the best evaluation) and sb3_model.zip "
                    "(the last).")
    parser.add_argument("--algo", choices=("ppo", "td3"), required=True, help="the algorithm")
    parser.add_argument("--no-augment", action="store_true",
                        help="observe without the GRU's hidden states (8 fewer values)")
    parser.add_argument("--observation", choices=LAYOUTS, default=None,
                        help="observation layout: rate_aware (with the applied actuation; the default) or the "
                             "paper's")
    parser.add_argument("--action-mode", choices=ACTION_MODES, default=None,
                        help="increment (steps of at most the rate limit; the default) or the paper's absolute")
    parser.add_argument("--plant", type=pathlib.Path, default=None, metavar="PLANT",
                        help="GRU plant artifact directory (default: the one shipped with h2df_plant)")
    parser.add_argument("--training-plant", type=pathlib.Path, action="append", default=None, metavar="PLANT",
                        help="another GRU plant artifact to train on beside --plant (repeatable; the engines are "
                             "dealt out over all of them)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default 0, or the config file's)")
    parser.add_argument("--out", type=pathlib.Path, required=True, metavar="RUN_DIR",
                        help="run directory to create (must not exist)")
    parser.add_argument("--config", type=pathlib.Path, default=None, metavar="FILE",
                        help="YAML or JSON file overriding settings of TrainConfig (h2df_training.agent_train); "
                             "nested as in config.json, e.g. {ppo: {n_epochs: 10}, env: {noise_std: [0, 0, 0, 0]}}")
    parser.add_argument("--timesteps", type=int, default=None, metavar="N", help="environment steps to train for")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="stop training after this much wall time")
    parser.add_argument("--tensorboard", action="store_true",
                        help="also log to RUN_DIR/tensorboard (needs the tensorboard package)")
    parser.set_defaults(func=train_command)


def train_command(args: argparse.Namespace) -> int:
    """Train, export, print the outcome."""
    from h2df_training.agent_train import TrainConfig, train_agent   # torch loads only here
    from h2df_plant.gru import DEFAULT_PLANT_DIR

    config = load_config(TrainConfig(algo=args.algo), args.config)
    cli = {"algo": args.algo, "seed": args.seed, "timesteps": args.timesteps, "time_limit_s": args.time_limit}
    try:
        config = overridden(config, {k: v for k, v in cli.items() if v is not None}, "command line")
        env = {"augment": False if args.no_augment else None, "observation": args.observation,
               "action": args.action_mode}
        config = overridden(config, {"env": {k: v for k, v in env.items() if v is not None}}, "command line")
        if args.training_plant:
            config = dataclasses.replace(config, training_plants=tuple(str(p) for p in args.training_plant))
        metrics = train_agent(args.plant or DEFAULT_PLANT_DIR, config, args.out, tensorboard=args.tensorboard)
    except ModuleNotFoundError as error:
        raise UserError(str(error)) from None
    selected, baseline = metrics["selected_evaluation"], metrics["random_policy"]
    print(f"wrote {args.out}: {metrics['env_steps']:,} environment steps in {metrics['training_s']:.0f} s "
          f"(stopped: {metrics['stopped_because']})")
    print(f"exported the model of {selected['env_steps']:,} steps: on the evaluation episodes mean return "
          f"{selected['mean_return']:.2f} (random actions {baseline['mean_return']:.2f}), IMEP RMSE "
          f"{selected['imep_rmse_bar_mean']:.3f} bar, {selected['cycles_above_any_hard_limit']} cycles above a hard "
          f"limit; policy in {args.out / 'policy'}")
    return 0


def add_validate(commands: argparse._SubParsersAction) -> None:
    """``h2df agent validate [--controller policy|mpc|cascade] --policy POLICY --plant PLANT ...``."""
    parser = commands.add_parser(
        "validate", help="run a policy, the GRU NMPC or the cascade closed loop over a long load cycle on the GRU "
                         "plant or the virtual engine",
        description="Run the NumPy policy (observation builder, GRU observer, shield as in training), the GRU "
                    "NMPC (h2df_agent.nmpc, through the same shield) or the cascade (the shipped PPO, TD3 and PPO-H2 "
                    "through their agent cores and the selector core with its default configuration and the "
                    "shipped fallback map, as the node graph runs them) closed loop over a load cycle: the "
                    "generated 5,000-cycle validation cycle or a CSV (one column imep_ref_bar, one row per cycle). "
                    "Writes the run directory: bag/ (MCAP, cycle by cycle), metrics.json (with the compute time "
                    "per cycle; for the cascade the share of cycles per source), config.json and validation.png.")
    parser.add_argument("--controller", choices=("policy", "mpc", "cascade"), default="policy",
                        help="what drives the loop: the policy artifact of --policy (default), the GRU NMPC or the "
                             "cascade over the shipped policies")
    parser.add_argument("--policy", type=pathlib.Path, default=None, metavar="POLICY",
                        help="policy artifact (with --controller policy)")
    parser.add_argument("--plant", required=True, metavar="PLANT|virtual|PARAMS.json",
                        help=PLANT_UNDER_TEST_HELP)
    parser.add_argument("--reference", default="generated", metavar="REF.csv|generated",
                        help="load cycle: 'generated' (default) or a CSV file")
    parser.add_argument("--observer", type=pathlib.Path, default=None, metavar="PLANT",
                        help="the plant artifact the policy was trained on, if it no longer lies where its spec says; "
                             "with --controller mpc the GRU artifact the NMPC predicts with, with --controller cascade "
                             "the one the selector predicts with (default: the shipped plant)")
    parser.add_argument("--config", type=pathlib.Path, default=None, metavar="FILE",
                        help="YAML or JSON file overriding settings of ValidationConfig (h2df_training.validation)")
    parser.add_argument("--nmpc-config", type=pathlib.Path, default=None, metavar="FILE",
                        help="with --controller mpc: YAML or JSON file overriding settings of NmpcConfig "
                             "(h2df_agent.nmpc; default: the public H2DF NMPC's formulation)")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json",
                        help="also write the metrics here (must not exist)")
    parser.add_argument("--out", type=pathlib.Path, required=True, metavar="RUN_DIR",
                        help="run directory to create (must not exist)")
    parser.set_defaults(func=validate_command)


def validate_command(args: argparse.Namespace) -> int:
    """Validate, write the run directory, print the main figures."""
    from h2df_agent.nmpc import NmpcConfig
    from h2df_training.run_files import write_json
    from h2df_training.validation import ValidationConfig, validate, validate_cascade, validate_mpc

    config = load_config(ValidationConfig(), args.config)
    if args.controller == "policy" and args.policy is None:
        raise UserError("--policy POLICY is needed to validate a policy (or choose --controller mpc or cascade)")
    if args.controller != "mpc" and args.nmpc_config is not None:
        raise UserError("--nmpc-config configures the NMPC: use it with --controller mpc")
    if args.controller != "policy" and args.policy is not None:
        raise UserError(f"--controller {args.controller} validates "
                        f"{'the NMPC' if args.controller == 'mpc' else 'the cascade over the shipped policies'}, "
                        "not a policy: leave out --policy")
    if args.json is not None:
        refuse_existing("--json", args.json)
    if args.controller == "mpc":
        nmpc_config = load_config(NmpcConfig(), args.nmpc_config)
        metrics = validate_mpc(args.plant, args.reference, config, args.out, nmpc_config, model=args.observer)
    elif args.controller == "cascade":
        metrics = validate_cascade(args.plant, args.reference, config, args.out, model=args.observer)
    else:
        metrics = validate(args.policy, args.plant, args.reference, config, args.out, observer=args.observer)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.json, metrics)
    limits = ", ".join(f"{name} {m['cycles_above_hard']}" for name, m in metrics["limits"].items())
    print(f"wrote {args.out}: {metrics['cycles']} cycles, IMEP RMSE {metrics['imep_rmse_bar']:.3f} bar "
          f"(largest error {metrics['imep_max_abs_error_bar']:.2f} bar); cycles above the hard limits: {limits}; "
          f"compute time per cycle {metrics['compute_time_us']['median']:.0f} us median, "
          f"{metrics['compute_time_us']['p99']:.0f} us p99")
    if args.controller == "cascade":
        print("sources: " + ", ".join(f"{source} {share:.1%}"
                                      for source, share in metrics["cascade"]["share_per_source"].items()))
    return 0


def add_compare(commands: argparse._SubParsersAction) -> None:
    """``h2df agent compare --plant PLANT [--reference generated|REF.csv] [--config FILE] --out RUN_DIR``."""
    parser = commands.add_parser(
        "compare", help="validate PPO, TD3, PPO-H2, the cascade and the GRU NMPC on the same load cycle and plant, and "
                        "tabulate and plot them side by side",
        description="Run `h2df agent validate` for the shipped PPO, TD3 and PPO-H2 policies, the cascade over them "
                    "and the GRU NMPC (default formulation) on the same plant and load cycle, then write the run "
                    "directory: one validation run per controller (ppo/, td3/, ppo_h2/, cascade/, mpc/), "
                    "comparison.json and "
                    "comparison.md (IMEP RMSE, cycles above the hard and soft limits, NOx, soot and MPRR means, "
                    "hydrogen share, fuel, compute time per cycle median and p99), comparison_imep.png and "
                    "comparison_limits.png.")
    parser.add_argument("--plant", required=True, metavar="PLANT|virtual|PARAMS.json",
                        help=PLANT_UNDER_TEST_HELP)
    parser.add_argument("--reference", default="generated", metavar="REF.csv|generated",
                        help="load cycle: 'generated' (default) or a CSV file")
    parser.add_argument("--config", type=pathlib.Path, default=None, metavar="FILE",
                        help="YAML or JSON file overriding settings of ValidationConfig (h2df_training.validation)")
    parser.add_argument("--out", type=pathlib.Path, required=True, metavar="RUN_DIR",
                        help="run directory to create (must not exist)")
    parser.set_defaults(func=compare_command)


def compare_command(args: argparse.Namespace) -> int:
    """Validate each controller, write the comparison, print its table."""
    from h2df_training.comparison import NOT_JUDGED, compare
    from h2df_training.validation import ValidationConfig

    config = load_config(ValidationConfig(), args.config)
    comparison = compare(args.plant, args.reference, config, args.out)
    print((args.out / "comparison.md").read_text(), end="")
    verdicts = {True: "yes", False: "no", None: NOT_JUDGED}
    goals = ", ".join(f"{goal.replace('_', ' ')}: {verdicts[met]}" for goal, met in comparison["cascade_goals"].items())
    print(f"the cascade against the NMPC: {goals}")
    print(f"wrote {args.out}")
    return 0


def add_curves(commands: argparse._SubParsersAction) -> None:
    """``h2df agent curves RUN_DIR... --out FIG.png``."""
    parser = commands.add_parser(
        "curves", help="plot learning curves of training runs, grouped by algorithm and augmentation",
        description="Plot the mean evaluation return against environment steps of training runs, grouped by "
                    "algorithm and state augmentation: the mean over seeds and the band from worst to best. "
                    "Also writes the plotted figures as FIG.json.")
    parser.add_argument("run_dirs", type=pathlib.Path, nargs="+", metavar="RUN_DIR", help="`h2df agent train` runs")
    parser.add_argument("--out", type=pathlib.Path, required=True, metavar="FIG.png", help="figure to write")
    parser.set_defaults(func=curves_command)


def curves_command(args: argparse.Namespace) -> int:
    """Plot, and write the figures beside the plot."""
    from h2df_training.learning_curves import plot_curves
    from h2df_training.run_files import write_json

    summary = plot_curves(args.run_dirs, args.out)
    write_json(args.out.with_suffix(".json"), summary)
    for label, group in summary.items():
        print(f"{label}: seeds {group['seeds']}, final mean return {group['mean_return'][-1]:.2f} "
              f"(worst {group['min_return'][-1]:.2f}, best {group['max_return'][-1]:.2f}) "
              f"after {group['env_steps'][-1]:,} steps")
    print(f"wrote {args.out}")
    return 0


def add_fit_fallback(commands: argparse._SubParsersAction) -> None:
    """``h2df agent fit-fallback --data MAT|BAG_DIR [--plant PLANT] [--config FILE] --out RUN_DIR``."""
    parser = commands.add_parser(
        "fit-fallback", help="fit the selector's fallback map (load request -> safe actuation) from engine data",
        description="Fit the fallback map from engine data (settled cycles well under the soft limits, binned by "
                    "IMEP, per-bin medians of the actuation), then verify and correct it with the GRU plant held in "
                    "steady state at each knot (doi_main searched so that the IMEP meets the request with every "
                    "output at most (1 - margin) x its hard limit). Writes the run directory: fallback_map/ (the "
                    "artifact, its spec with what the map achieves per knot), fallback_map.png and config.json.")
    parser.add_argument("--data", type=pathlib.Path, required=True, metavar="MAT|BAG_DIR",
                        help="a logged test file (e.g. $H2DF_DATA_DIR/Test_502_NoPress.mat) or a bag of EngineCycle "
                             "messages (e.g. from `h2df data import`)")
    parser.add_argument("--plant", type=pathlib.Path, default=None, metavar="PLANT",
                        help="GRU plant artifact to verify with (default: the one shipped with h2df_plant)")
    parser.add_argument("--config", type=pathlib.Path, default=None, metavar="FILE",
                        help="YAML or JSON file overriding settings of FallbackFitConfig (h2df_training.fallback_fit)")
    parser.add_argument("--out", type=pathlib.Path, required=True, metavar="RUN_DIR",
                        help="run directory to create (must not exist)")
    parser.set_defaults(func=fit_fallback_command)


def fit_fallback_command(args: argparse.Namespace) -> int:
    """Fit, write the run directory, print what the map achieves."""
    from h2df_plant.gru import DEFAULT_PLANT_DIR
    from h2df_training.fallback_fit import ARTIFACT_DIR, FallbackFitConfig, fit_fallback_map

    config = load_config(FallbackFitConfig(), args.config)
    spec = fit_fallback_map(args.data, args.plant or DEFAULT_PLANT_DIR, config, args.out)
    result = spec["verification"]["summary"]
    margins = ", ".join(f"{name} {value:.2f}" for name, value in result["min_margin_to_hard"].items())
    beyond = spec["fit"]["beyond_reach"]
    left_out = (f" (left out, beyond the safe reach: the bins at {', '.join(f'{r:.4g}' for r in beyond)} bar)"
                if beyond else "")
    print(f"wrote {args.out / ARTIFACT_DIR}: {spec['knots']} knots from {spec['fit']['cycles_kept']} of "
          f"{spec['fit']['data_cycles']} cycles{left_out}; steady-state IMEP error at the knots RMS "
          f"{result['knots_rms_imep_error_bar']:.3f} bar, largest {result['knots_max_abs_imep_error_bar']:.3f} bar; "
          f"smallest margin to the hard limits: {margins} (required {result['required_margin']}); "
          f"all safe: {result['all_safe']}")
    return 0
