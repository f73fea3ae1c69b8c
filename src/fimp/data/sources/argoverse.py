"""Argoverse 1 (CSV + vector-map XML) and Argoverse 2 (parquet + map JSON) as sources.

The readers themselves live in :mod:`fimp.data.argoverse1` / :mod:`fimp.data.argoverse2`; this
module only says where a split's files are and which options each reader takes.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from fimp.data.errors import PrepareError
from fimp.data.sources import Option, Source

if TYPE_CHECKING:
    from fimp.data.scene import Scene

#: the readers of fimp.data.argoverse2.READERS (kept here so that the CLI need not import pandas)
AV2_READERS = ("fast", "av2")


# the readers import pandas/pyarrow: only when a file is listed or read, not for `fimp --help`
def _a1() -> ModuleType:
    from fimp.data import argoverse1

    return argoverse1


def _a2() -> ModuleType:
    from fimp.data import argoverse2

    return argoverse2

__all__ = ["Argoverse1Source", "Argoverse2Source"]


def _av1_sort_key(p: Path):
    return (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.stem)


class Argoverse1Source(Source):
    name = "av1"
    description = "Argoverse 1 motion forecasting (<root>/{train,val}/data/*.csv, test_obs/; map_files/)"
    options = (Option("map_dir", "AV1 map_files folder (default: found under --root or its parents)"),)

    def resolve(self, root: Path, split: str | None, options: dict) -> dict:
        try:
            return {"map_dir": str(_a1().find_map_dir(root, options.get("map_dir")))}
        except _a1().MapError as e:
            raise PrepareError(str(e)) from None

    def resolve_for_inspect(self, path: Path, options: dict) -> tuple[dict, str | None]:
        try:
            return self.resolve(path if path.is_dir() else path.parent, None, options), None
        except PrepareError:
            return {"map_dir": None}, "no map_files found: lane counts are 0 (pass --map-dir)"

    def horizons(self, options: dict) -> tuple[int, int]:
        return _a1().NUM_HISTORY, _a1().NUM_FUTURE

    def list_files(self, root: Path, split: str | None, options: dict) -> list[Path]:
        cands = []
        if split:
            cands += [root / _a1().split_dir(split) / "data", root / split / "data"]
        if not split or root.name in (split, _a1().split_dir(split)):  # --root is the split folder itself
            cands += [root / "data", root]
        for d in cands:
            if d.is_dir():
                files = [p for p in d.glob("*.csv") if p.is_file()]
                if files:
                    return sorted(files, key=_av1_sort_key)
        raise PrepareError(
            f"no Argoverse 1 CSV files for split {split!r} under {root} "
            f"(expected {root}/{_a1().split_dir(split or 'train')}/data/*.csv)"
        )

    def load(self, path: Path, options: dict) -> list[Scene]:
        return [_a1().load_sequence(path, options.get("map_dir"))]

    def detect(self, path: Path) -> list[Path] | None:
        if path.is_file():
            return [path] if path.suffix == ".csv" else None
        for pattern in ("*.csv", "data/*.csv", "*/data/*.csv"):
            files = [p for p in path.glob(pattern) if p.is_file()]
            if files:
                return sorted(files, key=lambda p: (str(p.parent), _av1_sort_key(p)))
        return None

    def summary_extra(self, options: dict) -> dict:
        return {
            "map_dir": options.get("map_dir"),
            "lane_radius": {"agents_m": _a1().AGENT_LANE_RADIUS, "focal_and_av_m": _a1().FOCAL_LANE_RADIUS},
        }


class Argoverse2Source(Source):
    name = "av2"
    description = "Argoverse 2 motion forecasting (<root>/<split>/<id>/scenario_<id>.parquet + log_map_archive_<id>.json)"
    options = (
        Option(
            "centerline",
            "AV2 lane centerline: the map JSON's (default, as QCNet) or av2's 10-point boundary midpoints",
            default="json",
            choices=("json", "midpoint"),
        ),
        Option(
            "reader",
            "AV2 reader: direct pyarrow/json (default, faster) or the av2 package's official loaders (same scenes)",
            default="fast",
            choices=AV2_READERS,
        ),
    )

    def resolve(self, root: Path, split: str | None, options: dict) -> dict:
        opts = super().resolve(root, split, options)
        if opts["reader"] not in _a2().READERS:
            raise PrepareError(f"unknown reader {opts['reader']!r} (choose from {', '.join(_a2().READERS)})")
        if opts["centerline"] not in ("json", "midpoint"):
            raise PrepareError(f"unknown centerline {opts['centerline']!r} (choose from json, midpoint)")
        if opts["centerline"] == "midpoint" or opts["reader"] == "av2":
            try:
                _a2().require_av2()
            except ImportError as e:
                raise PrepareError(str(e)) from None
        return opts

    def horizons(self, options: dict) -> tuple[int, int]:
        return _a2().NUM_HISTORY, _a2().NUM_FUTURE

    def list_files(self, root: Path, split: str | None, options: dict) -> list[Path]:
        # ROOT/SPLIT (the dataset layout) first; else ROOT itself when it holds the scenario folders (a
        # folder of downloaded scenarios, e.g. ../shared/data/argoverse2), or is one scenario folder
        if any(root.glob("scenario_*.parquet")) and not (split and (root / split).is_dir()):
            return [root]
        cands = ([root / split] if split else []) + [root]
        for d in cands:
            if d.is_dir():
                # one stat per scenario (a glob per folder is slow over 200 000 folders)
                subs = [e for e in os.scandir(d) if e.is_dir() and not e.name.startswith(".")]
                dirs = [
                    Path(e.path)
                    for e in subs
                    if os.path.exists(os.path.join(e.path, f"scenario_{e.name}.parquet"))
                    or any(Path(e.path).glob("scenario_*.parquet"))
                ]
                if dirs:
                    # the other folders of a split are listed too: the loader reports each as a
                    # skipped file ("found 0 parquet"), instead of dropping them without notice
                    return sorted((Path(e.path) for e in subs), key=lambda p: p.name)
        raise PrepareError(
            f"no Argoverse 2 scenarios for split {split!r} under {root} "
            f"(expected {root}/{split or 'train'}/<scenario_id>/scenario_<scenario_id>.parquet, "
            f"{root}/<scenario_id>/scenario_<scenario_id>.parquet or {root}/scenario_<id>.parquet)"
        )

    def load(self, path: Path, options: dict) -> list[Scene]:
        return [_a2().load_scenario(path, centerline=options.get("centerline", "json"), reader=options.get("reader", "fast"))]

    def detect(self, path: Path) -> list[Path] | None:
        if path.is_file():
            return [path] if path.suffix == ".parquet" else None
        for pattern in ("scenario_*.parquet", "*/scenario_*.parquet", "*/*/scenario_*.parquet"):
            files = sorted(path.glob(pattern))
            if files:
                return sorted({p.parent for p in files})
        return None
