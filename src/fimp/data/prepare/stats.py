"""Mergeable per-scene statistics of ``prepare`` and ``inspect`` (keys documented in docs/data.md)."""

from __future__ import annotations

from collections import Counter

from fimp.data.scene import ObjectType, Scene

__all__ = ["SceneStats"]


class SceneStats:
    """Mergeable per-scene counters (no per-scene lists, so memory stays bounded)."""

    def __init__(self) -> None:
        self.num_scenes = 0
        self.agents_sum = 0
        self.agents_max = 0
        self.agents_min: int | None = None
        self.lanes_sum = 0
        self.lanes_max = 0
        self.polylines_sum = 0
        self.polylines_max = 0
        self.roles: Counter = Counter()
        self.object_types: Counter = Counter()
        self.cities: Counter = Counter()
        self.sources: Counter = Counter()
        self.horizons: Counter = Counter()
        self.with_future = 0

    def add(self, scene: Scene) -> None:
        a = scene.agents
        n, nl, npl = len(a), len(scene.lanes), len(scene.lanes.polyline_id)
        self.num_scenes += 1
        self.agents_sum += n
        self.agents_max = max(self.agents_max, n)
        self.agents_min = n if self.agents_min is None else min(self.agents_min, n)
        self.lanes_sum += nl
        self.lanes_max = max(self.lanes_max, nl)
        self.polylines_sum += npl
        self.polylines_max = max(self.polylines_max, npl)
        pred = scene.predictable()
        self.roles.update(
            {
                "focal": int(a.is_focal.sum()),
                "scored": int(a.is_scored.sum()),
                "av": int(a.is_av.sum()),
                "context": int((~(a.is_focal | a.is_scored | a.is_av)).sum()),
                "predictable": int(pred.sum()),
            }
        )
        for t, k in Counter(a.object_type.tolist()).items():
            try:
                name = ObjectType(int(t)).name
            except ValueError:
                name = f"type_{int(t)}"
            self.object_types[name] += k
        self.cities[scene.city] += 1
        self.sources[scene.source] += 1
        self.horizons[f"{scene.num_history}/{scene.num_future}"] += 1
        self.with_future += int(scene.has_future)

    def merge(self, other: SceneStats) -> None:
        self.num_scenes += other.num_scenes
        self.agents_sum += other.agents_sum
        self.agents_max = max(self.agents_max, other.agents_max)
        if other.agents_min is not None:
            self.agents_min = other.agents_min if self.agents_min is None else min(self.agents_min, other.agents_min)
        self.lanes_sum += other.lanes_sum
        self.lanes_max = max(self.lanes_max, other.lanes_max)
        self.polylines_sum += other.polylines_sum
        self.polylines_max = max(self.polylines_max, other.polylines_max)
        for k in ("roles", "object_types", "cities", "sources", "horizons"):
            getattr(self, k).update(getattr(other, k))
        self.with_future += other.with_future

    def to_state(self) -> dict:
        return {k: (dict(v) if isinstance(v, Counter) else v) for k, v in vars(self).items()}

    @classmethod
    def from_state(cls, d: dict) -> SceneStats:
        s = cls()
        for k, v in d.items():
            setattr(s, k, Counter(v) if isinstance(getattr(s, k, None), Counter) else v)
        return s

    def summary(self) -> dict:
        """The public summary (keys documented in ``docs/data.md``)."""
        ns = max(self.num_scenes, 1)
        steps = sorted(self.horizons)
        return {
            "num_scenes": self.num_scenes,
            "agents_per_scene": {
                "mean": round(self.agents_sum / ns, 3),
                "max": self.agents_max,
                "min": self.agents_min or 0,
            },
            "lanes_per_scene": {"mean": round(self.lanes_sum / ns, 3), "max": self.lanes_max},
            "lane_polylines_per_scene": {"mean": round(self.polylines_sum / ns, 3), "max": self.polylines_max},
            "roles": dict(sorted(self.roles.items())),
            "object_types": dict(sorted(self.object_types.items())),
            "num_history": sorted({int(h.split("/")[0]) for h in steps}),
            "num_future": sorted({int(h.split("/")[1]) for h in steps}),
            "scenes_with_future": self.with_future,
            "cities": dict(sorted(self.cities.items())),
            "sources": dict(sorted(self.sources.items())),
        }
