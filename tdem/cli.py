"""The `tdem` command line.

Each feature package contributes its sub-commands through a
``register(subparsers)`` function; a sub-command sets ``func`` (taking the
parsed arguments, returning an exit status) with ``set_defaults``. This module
only owns the shared behaviour: ``--debug``, user errors as one line and exit
status 2, Ctrl-C as exit status 130.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from tdem.errors import TdemError

# Modules that add sub-commands, in the order they appear in --help.
COMMAND_MODULES = (
    "tdem.run",
    "tdem.viewer.cli",
    "tdem.doe.cli",
    "tdem.measure.cli",
    "tdem.loop.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tdem",
        description="Bonded-particle DEM of crop stalks: run, view, calibrate, compare with measurements.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except TdemError as err:
        if args.debug:
            raise
        print(f"tdem: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("tdem: interrupted", file=sys.stderr)
        return 130
