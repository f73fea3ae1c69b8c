"""Argument checks shared by the commands: run them before any long work starts.

* :func:`positive_int` / :func:`positive_float` / :func:`unit_float`: argparse types (``--limit -1``
  is a usage error).
* :func:`check_output_file`: the file can be created (its folder is created; the probe is a
  fresh ``O_EXCL`` temporary name, so a planted symlink is never followed), so that a command
  does not fail only after its whole run.
* :func:`safe_file_name`: a file name derived from data (a scene id) that stays in its folder.
* :func:`add_map_prior_argument`: the ``--map-prior`` option of every command that runs a model.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
from pathlib import Path

__all__ = ["positive_int", "positive_float", "unit_float", "check_output_file", "safe_file_name",
           "add_map_prior_argument"]


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return v


def unit_float(text: str) -> float:
    """A number in [0, 1] (NaN refused)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return v


def check_output_file(path: str | os.PathLike | None, option: str) -> None:
    """Raise :class:`~fimp.cli.UserError` unless ``path`` can be written (None / '-' pass)."""
    from fimp.cli import UserError

    if path is None or str(path) == "-":
        return
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{option} {p} is a folder; give a file name")
    parent = p.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"{option} {p}: cannot create the folder {parent} ({e.strerror or e})") from None
    if p.exists() and not os.access(p, os.W_OK):
        raise UserError(f"{option} {p} exists and is not writable")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".fimp-write-test-", dir=parent)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise UserError(f"{option} {p}: cannot write in {parent} ({e.strerror or e})") from None


def safe_file_name(text: str, suffix: str, limit: int = 120) -> str:
    """``text`` as one file name: only letters, digits, ``.``, ``_`` and ``-`` (others become ``_``),
    no leading dot, at most ``limit`` characters, then ``suffix``. A scene id such as
    ``../../etc/x`` or ``/tmp/y`` can therefore never place the file outside its folder."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", str(text)).lstrip(".")[:limit]
    return (name or "scene") + suffix


def add_map_prior_argument(p: argparse.ArgumentParser) -> None:
    """The ``--map-prior`` option of the commands that run a model on scenes."""
    p.add_argument("--map-prior", type=unit_float, metavar="WEIGHT", default=None,
                   help="multiply the probability of every mode whose endpoint is more than 2.5 m from every "
                        "lane centerline by WEIGHT in [0, 1] and renormalise (0: modes on the map rank first); "
                        "trajectories are unchanged; default: off (docs/usage.md, 'Map prior')")
