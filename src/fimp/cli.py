"""The ``fimp`` command line: one entry point, one module per command under fimp.commands.

Each command module exposes ``register(subparsers)``, which adds its parser and sets
``func`` (called with the parsed namespace, returns an exit code). Heavy imports (torch,
SUMO, av2) happen inside the command functions so that ``fimp --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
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
        print(f"fimp {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`fimp data inspect ... | head`): stop quietly, like other tools
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except Exception as e:
        if not _is_input_error(e):
            raise
        # a bad file that a command did not catch itself: still one line, never a traceback
        print(f"fimp {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2


def _one_line(e: BaseException) -> str:
    """The message on one line, with anything that could drive a terminal escaped."""
    from fimp.data.errors import printable

    return printable(" ".join(str(e).splitlines()), limit=2000)


def _is_input_error(e: BaseException) -> bool:
    """Errors that describe bad input data (their message names the file / scene)."""
    from fimp.data.errors import DataFileError, PrepareError, SceneError

    kinds: list[type] = [DataFileError, PrepareError, SceneError]
    for module, name in (("fimp.data.cache", "CacheError"), ("fimp.predict", "CheckpointError")):
        mod = sys.modules.get(module)  # only imported when the command used it
        if mod is not None:
            kinds.append(getattr(mod, name))
    return isinstance(e, tuple(kinds))


if __name__ == "__main__":
    sys.exit(main())
