"""The ``h2df`` command: one entry point, one subcommand group per part of the workflow.

Each group lives in its own module with ``add_commands(subparsers)``, which
adds its subcommands, or, for a group that is one command (``h2df report
RUN_DIR``), ``add_arguments(parser)``; each (sub)command sets
``func(args) -> int`` (the exit status). Errors a user can fix (a missing
file, a bad value, an output that exists, a rig that does not answer) are
printed as one line, exit status 2: :class:`UserError` raised by the commands
themselves, and the ``ValueError``, ``FileNotFoundError``, ``FileExistsError``
and ``TimeoutError`` of the cores, whose messages say what to do.
"""

from __future__ import annotations

import argparse
import importlib
import pathlib
import sys
import warnings

GROUPS = {
    "data": ("h2df_training.data_commands", "import and inspect engine data"),
    "plant": ("h2df_training.plant_commands", "fit, evaluate and import plant models"),
    "agent": ("h2df_training.agent_commands", "train, validate and export RL agents"),
    "engine": ("h2df_training.engine_commands", "fit and evaluate the virtual engine"),
    "rig": ("h2df_training.rig_commands", "drive the test bench or the virtual one through the MABX bridge"),
    "report": ("h2df_training.report_commands", "turn a run's bag into metrics.json and plots"),
    "live": ("h2df_training.live_commands", "serve the running graph to Foxglove over WebSocket"),
}
"""Subcommand group -> (module that adds its commands, one-line help)."""


class UserError(Exception):
    """A problem the user can fix; its message says what to do."""


def refuse_existing(option: str, *paths: pathlib.Path) -> None:
    """``UserError`` if one of ``paths``, the files that ``option`` names, exists: an output is never overwritten."""
    for path in paths:
        if path.exists():
            raise UserError(f"{path} exists; choose another {option} or remove it (an output is never overwritten)")


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``h2df`` with every group's subcommands."""
    parser = argparse.ArgumentParser(
        prog="h2df", description="Safe RL control of hydrogen-diesel dual-fuel engines: data to plant model "
                                 "to agents to the ROS 2 node graph. Run `source env.sh` first.")
    groups = parser.add_subparsers(dest="group", metavar="GROUP", required=True)
    for name, (module_name, help_text) in GROUPS.items():
        group = groups.add_parser(name, help=help_text, description=help_text)
        module = importlib.import_module(module_name)
        if hasattr(module, "add_arguments"):   # a group that is one command
            module.add_arguments(group)
            group.set_defaults(command=None)
        else:
            module.add_commands(group.add_subparsers(dest="command", metavar="COMMAND", required=True))
    return parser


_python_format_warning = warnings.formatwarning


def format_warning(message, category, filename, lineno, line=None) -> str:
    """h2df's own warnings (what a command changed in its input, say) as one line, ``note: ...``; others as Python
    prints them."""
    if category.__module__.startswith("h2df"):
        return f"note: {message}\n"
    return _python_format_warning(message, category, filename, lineno, line)


def main(argv: list[str] | None = None) -> int:
    """Run ``h2df`` with ``argv`` (default: the command line); return the exit status."""
    warnings.formatwarning = format_warning
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (UserError, ValueError, FileNotFoundError, FileExistsError, TimeoutError) as error:
        print(f"h2df {' '.join(filter(None, (args.group, args.command)))}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
