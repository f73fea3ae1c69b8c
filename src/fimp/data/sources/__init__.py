"""Data sources: one small interface that every dataset implements, and a registry.

A *source* knows how to turn one split of a raw dataset into :class:`~fimp.data.scene.Scene`
objects. ``fimp data prepare`` and ``fimp data inspect`` only talk to this interface, so adding a
dataset means adding one module here and one line to :data:`_REGISTRY`:

* :attr:`Source.name`, :attr:`Source.description`;
* :attr:`Source.options`: its command-line options (:class:`Option`), passed around as a plain,
  JSON-able ``dict`` keyed by option name (so they reach worker processes and the resume record);
* :meth:`Source.resolve`: check and complete the options for one root (raise
  :class:`~fimp.data.errors.PrepareError` with a one-line message);
* :meth:`Source.horizons`: (history, future) steps of its scenes;
* :meth:`Source.list_files`: the sorted raw inputs of a split;
* :meth:`Source.load`: one raw input -> its scenes (raise :class:`~fimp.data.errors.DataFileError`
  for a bad input; the runner counts it as a skip);
* :meth:`Source.detect`: the raw inputs under a path, for ``inspect`` (None when not this source's).

``names()`` lists the registered sources; ``get(name)`` returns one (imported on first use, so
that ``fimp --help`` does not import pandas or pyarrow).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from fimp.data.errors import DataFileError, PrepareError

if TYPE_CHECKING:
    from fimp.data.scene import Scene

__all__ = ["Option", "Source", "names", "get", "all_options", "DataFileError", "PrepareError"]


@dataclass(frozen=True)
class Option:
    """One source-specific option: ``--<name with dashes>`` on the command line, ``name`` in the dict."""

    name: str
    help: str
    default: Any = None
    type: Callable[[str], Any] = str
    choices: tuple | None = None

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")


class Source:
    """Base class of a data source; see the module docstring for the contract."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    options: ClassVar[tuple[Option, ...]] = ()
    #: False for sources that are generated rather than prepared from raw files (SUMO)
    preparable: ClassVar[bool] = True

    def defaults(self) -> dict:
        return {o.name: o.default for o in self.options}

    def resolve(self, root: Path, split: str | None, options: dict) -> dict:
        """Checked, completed options for ``root`` (default: the defaults plus the given values)."""
        return {**self.defaults(), **{k: v for k, v in options.items() if v is not None}}

    def resolve_for_inspect(self, path: Path, options: dict) -> tuple[dict, str | None]:
        """Options for summarising raw inputs under ``path`` and an optional note (e.g. "no map")."""
        return self.resolve(path, None, options), None

    def horizons(self, options: dict) -> tuple[int, int]:
        raise NotImplementedError

    def list_files(self, root: Path, split: str | None, options: dict) -> list[Path]:
        raise NotImplementedError

    def load(self, path: Path, options: dict) -> list[Scene]:
        raise NotImplementedError

    def detect(self, path: Path) -> list[Path] | None:
        return None

    def summary_extra(self, options: dict) -> dict:
        """Settings recorded in summary.json and the manifest's ``extra`` (default: the options)."""
        return dict(options)


#: name -> "module:Class"; the order is the order of ``--help`` and of ``inspect``'s detection
_REGISTRY: dict[str, str] = {
    "av1": "fimp.data.sources.argoverse:Argoverse1Source",
    "av2": "fimp.data.sources.argoverse:Argoverse2Source",
    "sumo": "fimp.data.sources.sumo:SumoSource",
    "ethucy": "fimp.data.sources.table:EthUcySource",
    "table": "fimp.data.sources.table:TableSource",
}
_LOADED: dict[str, Source] = {}


def names() -> list[str]:
    """Registered source names."""
    return list(_REGISTRY)


def get(name: str) -> Source:
    """The source called ``name``; :class:`PrepareError` naming the choices for an unknown one."""
    if name not in _REGISTRY:
        raise PrepareError(f"unknown dataset {name!r} (choose from {', '.join(_REGISTRY)})")
    if name not in _LOADED:
        mod, cls = _REGISTRY[name].split(":")
        _LOADED[name] = getattr(importlib.import_module(mod), cls)()
    return _LOADED[name]


def all_options() -> dict[str, tuple[Option, list[str]]]:
    """Every source option by name, with the sources that take it (for the CLI parsers)."""
    out: dict[str, tuple[Option, list[str]]] = {}
    for n in names():
        for o in get(n).options:
            if o.name in out:
                out[o.name][1].append(n)
            else:
                out[o.name] = (o, [n])
    return out
