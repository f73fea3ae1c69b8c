"""Errors of the data layer, in a leaf module (imports nothing from fimp) so that every
adapter, the source registry and the preparation runner can share them without cycles."""

from __future__ import annotations

import os

__all__ = ["SceneError", "DataFileError", "PrepareError", "OutputLockedError"]


class SceneError(ValueError):
    """A scene is malformed. The message always names the scene and the problem."""


class DataFileError(ValueError):
    """One raw file cannot be turned into a scene. ``str()`` names the path and the reason."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):  # picklable across worker processes
        return (DataFileError, (self.path, self.reason))


class PrepareError(RuntimeError):
    """A whole preparation run cannot go on (bad arguments, missing map, strict-mode failure)."""


class OutputLockedError(PrepareError):
    """Another live process is writing the output folder (the message names its pid and command)."""
