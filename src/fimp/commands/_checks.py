"""Argument checks shared by the commands: run them before any long work starts.

* :func:`positive_int` / :func:`positive_float`: argparse types (``--limit -1`` is a usage error).
* :func:`check_output_file`: the file can be created (its folder is created; the probe is a
  fresh ``O_EXCL`` temporary name, so a planted symlink is never followed), so that a command
  does not fail only after its whole run.
* :func:`safe_file_name`: a file name derived from data (a scene id) that stays in its folder.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
from pathlib import Path

__all__ = ["positive_int", "positive_float", "check_output_file", "safe_file_name"]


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
