"""``h2df rig ...``: drive the test bench (or the virtual one) through the MABX bridge."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

from h2df_training.cli import UserError
from h2df_training.excitation import ExcitationConfig
from h2df_training.sysid import SysidConfig, run_sysid


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Add the ``rig`` subcommands."""
    sysid = commands.add_parser(
        "sysid", help="system identification: excite the rig with pseudo-random holds and record every cycle",
        description="Drive the rig through the MABX bridge with amplitude-modulated pseudo-random holds inside the "
                    "actuator bounds (backing off when an output passes its soft limit) and record every cycle to "
                    "a new MCAP bag that `h2df plant fit --data` takes. Without --mabx-address a virtual MABX runs "
                    "on this machine.")
    defaults = SysidConfig()
    sysid.add_argument("--cycles", type=int, default=defaults.cycles, help="cycles to record (default %(default)s)")
    sysid.add_argument("--out", type=pathlib.Path, required=True, help="bag directory to create (must not exist)")
    sysid.add_argument("--seed", type=int, default=defaults.seed, help="seed of the excitation and virtual engine")
    sysid.add_argument("--mean-hold", type=float, default=ExcitationConfig().mean_hold_cycles,
                       help="average cycles per hold (default %(default)s)")
    sysid.add_argument("--mabx-address", default="", help="a real MABX's IP address (default: a virtual MABX)")
    sysid.add_argument("--mabx-port", type=int, default=defaults.mabx_port, help="a real MABX's UDP port")
    sysid.set_defaults(func=sysid_command)


def sysid_command(args: argparse.Namespace) -> int:
    """Run the identification and print its summary."""
    config = SysidConfig(cycles=args.cycles, seed=args.seed, mabx_address=args.mabx_address,
                         mabx_port=args.mabx_port,
                         excitation=dataclasses.replace(ExcitationConfig(), mean_hold_cycles=args.mean_hold))
    try:
        summary = run_sysid(config, args.out)
    except (ValueError, FileExistsError, TimeoutError) as error:
        raise UserError(str(error)) from None
    print(f"recorded {summary['cycles']} cycles from the {summary['rig']} in {summary['seconds']} s "
          f"({summary['cycles'] / max(summary['seconds'], 1e-9):.0f} cycles/s) into {args.out}")
    print(f"cycle gaps: {summary['gaps']}, range stops: {summary['range_stops']}")
    return 0
