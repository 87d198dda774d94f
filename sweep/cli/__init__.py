"""The ``sweep`` command.

Each group of subcommands lives in its own module with a ``register(subparsers)`` function that adds
its parsers and sets ``func`` (called with the parsed arguments, returning an exit code). Exit codes:
0 success, 2 bad input (one line naming the field and what is allowed), 1 anything else.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from sweep.errors import InputError, SweepError

__all__ = ["main", "build_parser"]

COMMAND_MODULES = [
    "sweep.cli.point",      # point
    "sweep.cli.campaign",   # run, resume, status, show, verify
    "sweep.cli.simulate",   # simulate
    "sweep.cli.plot",       # plot, paper
    "sweep.cli.serve",      # serve, submit, campaigns, watch, cancel
    "sweep.cli.boundaries", # boundaries
    "sweep.cli.extend",     # extend
    "sweep.cli.validation", # validate
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse prints usage + message and exits 2; keep it to one line
        raise InputError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sweep", description=__doc__.splitlines()[0])
    from workers import __version__

    parser.add_argument("--version", action="version", version=f"sweep {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SweepError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130

