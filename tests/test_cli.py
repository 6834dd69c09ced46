"""The ``h2df`` command's help, for every group and command, and how it prints a note."""

from __future__ import annotations

import argparse

from h2df_training import cli
from h2df_training.engine_data import LoggedTestNote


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


def test_h2df_notes_print_as_one_line_and_other_warnings_as_python_prints_them():
    note = cli.format_warning(LoggedTestNote("Test_1.mat: MPRR multiplied by 10"), LoggedTestNote, "engine_data.py", 9)
    assert note == "note: Test_1.mat: MPRR multiplied by 10\n"
    other = cli.format_warning(UserWarning("from a library"), UserWarning, "lib.py", 3)
    assert "lib.py:3: UserWarning: from a library" in other
