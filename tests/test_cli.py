"""The ``h2df`` command's help: what a user reads first, for every group and command."""

from __future__ import annotations

import argparse

from h2df_training import cli


def every_parser(parser: argparse.ArgumentParser, prog: str = "h2df"):
    """``(command line, parser)`` of ``parser`` and of every subcommand below it."""
    yield prog, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from every_parser(sub, f"{prog} {name}")


def test_every_command_prints_its_help_as_written():
    parsers = dict(every_parser(cli.build_parser()))
    assert {"h2df data import", "h2df plant fit", "h2df engine fit", "h2df rig run", "h2df report"} <= set(parsers)
    for command, parser in parsers.items():
        text = parser.format_help()   # a help string's stray % would raise here, at the user's --help
        assert text.startswith(f"usage: {command}"), command
        assert "%%" not in text, f"`{command} --help` shows a doubled percent sign"
