"""Errors of the data layer, in a leaf module (imports nothing from fimp) so that every
adapter, the source registry and the preparation runner can share them without cycles."""

from __future__ import annotations

import os

__all__ = ["SceneError", "DataFileError", "PrepareError", "OutputLockedError", "printable"]

_MAX_MESSAGE = 500


def printable(text: str, limit: int = _MAX_MESSAGE) -> str:
    """``text`` safe for a terminal: every non-printable character (ANSI escapes, control codes,
    raw bytes decoded from a broken file) written as a Python escape, the length capped. Messages
    quote values from input files; the file must not be able to drive the user's terminal."""
    out = "".join(ch if ch.isprintable() else ch.encode("unicode_escape", "backslashreplace").decode("ascii")
                  for ch in str(text))
    return out if len(out) <= limit else out[:limit] + " ..."


class SceneError(ValueError):
    """A scene is malformed. The message always names the scene and the problem."""

    def __init__(self, message: str = "") -> None:
        super().__init__(printable(message))


class DataFileError(ValueError):
    """One raw file cannot be turned into a scene. ``str()`` names the path and the reason."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        self.path = printable(str(path))
        self.reason = printable(reason)
        super().__init__(f"{self.path}: {self.reason}")

    def __reduce__(self):  # picklable across worker processes
        return (DataFileError, (self.path, self.reason))


class PrepareError(RuntimeError):
    """A whole preparation run cannot go on (bad arguments, missing map, strict-mode failure)."""


class OutputLockedError(PrepareError):
    """Another live process is writing the output folder (the message names its pid and command)."""
