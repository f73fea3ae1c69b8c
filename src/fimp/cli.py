"""The ``fimp`` command line: one entry point, one module per command under fimp.commands.

Each command module exposes ``register(subparsers)``, which adds its parser and sets
``func`` (called with the parsed namespace, returns an exit code). Heavy imports (torch,
SUMO, av2) happen inside the command functions so that ``fimp --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from fimp import __version__

#: command modules, in the order --help lists them
COMMANDS = ("data", "train", "eval", "predict", "submit", "viz", "bench", "pretrained", "export")


class UserError(Exception):
    """An error caused by the user's input: printed as one line, exit code 2, no traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fimp",
        description="FIMP motion prediction: data preparation, training, evaluation, submission, plots.",
    )
    parser.add_argument("--version", action="version", version=f"fimp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"fimp.commands.{name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        print(f"fimp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
