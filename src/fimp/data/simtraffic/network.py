"""Random road networks with ``netgenerate``: grid, spider and random ("organic") layouts.

Every shard draws one :class:`NetSpec` from its own random generator, so the network, and
with it the whole shard, is a pure function of the shard seed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fimp.data.simtraffic.sumo_env import binary, run

__all__ = ["NetSpec", "random_net_spec", "netgenerate_args", "build_network"]

SPEEDS = (11.11, 13.89, 16.67)  # 40, 50, 60 km/h


@dataclass(frozen=True)
class NetSpec:
    """Everything netgenerate is told about one network."""

    kind: str  # grid | spider | rand
    lanes: int  # 1..3 lanes per direction
    speed: float  # m/s
    control: str  # tls (every junction signalised) | mixed (priority + guessed lights)
    actuated: bool
    peds_bikes: bool  # sidewalks, crossings and bike lanes
    seed: int
    # layout
    grid_n: int = 5
    grid_length: float = 150.0
    spider_arms: int = 5
    spider_circles: int = 4
    spider_radius: float = 140.0
    rand_iterations: int = 80
    rand_max_distance: float = 230.0

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def extent(self) -> float:
        """Rough width + height of the network in metres (for demand sizing)."""
        if self.kind == "grid":
            return 2 * (self.grid_n - 1) * self.grid_length + 400
        if self.kind == "spider":
            return 4 * self.spider_circles * self.spider_radius
        return 2 * 150.0 * np.sqrt(self.rand_iterations)


def random_net_spec(rng: np.random.Generator, seed: int, size: str = "normal", peds_bikes_share: float = 0.2) -> NetSpec:
    """Draw a network specification.

    Args:
        rng: the shard's generator.
        seed: netgenerate ``--seed``.
        size: ``normal`` (Argoverse-like neighbourhoods of a few km of road), ``dense`` (busier
            urban networks for the dense benchmark: 2-3 lanes per direction, mostly signalised,
            shorter blocks, so that more vehicles share each square metre) or ``tiny`` (tests).
        peds_bikes_share: probability of sidewalks, crossings and bike lanes (and thus
            pedestrians and cyclists in the demand).
    """
    kind = str(rng.choice(["grid", "spider", "rand"], p=[0.4, 0.3, 0.3]))
    lanes = int(rng.choice([1, 2, 3], p=[0.25, 0.5, 0.25]))
    speed = float(rng.choice(SPEEDS))
    control = str(rng.choice(["tls", "mixed"], p=[0.6, 0.4]))
    actuated = bool(rng.random() < 0.4)
    peds = bool(rng.random() < peds_bikes_share)
    if size not in ("normal", "dense", "tiny"):
        raise ValueError(f"unknown network size {size!r}; choose normal, dense or tiny")
    if size == "tiny":
        return NetSpec("grid", lanes=min(lanes, 2), speed=speed, control="tls", actuated=actuated, peds_bikes=peds,
                       seed=seed, grid_n=3, grid_length=float(rng.uniform(110, 140)))
    if size == "dense":
        # drawn after the common fields, so normal and dense networks of one seed share kind and speed
        lanes = int(rng.choice([2, 3], p=[0.5, 0.5]))
        control = str(rng.choice(["tls", "mixed"], p=[0.75, 0.25]))
        return NetSpec(
            kind=kind, lanes=lanes, speed=speed, control=control, actuated=actuated, peds_bikes=peds, seed=seed,
            grid_n=int(rng.integers(4, 7)),
            grid_length=float(np.round(rng.uniform(100, 150), 1)),
            spider_arms=int(rng.integers(5, 8)),
            spider_circles=int(rng.integers(3, 5)),
            spider_radius=float(np.round(rng.uniform(90, 140), 1)),
            rand_iterations=int(rng.integers(50, 90)),
            rand_max_distance=float(np.round(rng.uniform(180, 220), 1)),
        )
    return NetSpec(
        kind=kind,
        lanes=lanes,
        speed=speed,
        control=control,
        actuated=actuated,
        peds_bikes=peds,
        seed=seed,
        grid_n=int(rng.integers(4, 7)),
        grid_length=float(np.round(rng.uniform(120, 200), 1)),
        spider_arms=int(rng.integers(4, 8)),
        spider_circles=int(rng.integers(3, 5)),
        spider_radius=float(np.round(rng.uniform(100, 180), 1)),
        rand_iterations=int(rng.integers(40, 80)),
        rand_max_distance=float(np.round(rng.uniform(220, 250), 1)),
    )


def netgenerate_args(spec: NetSpec, out: Path) -> list[str]:
    """The netgenerate command line for ``spec`` (documented in docs/simtraffic.md)."""
    a: list[str] = [str(binary("netgenerate")), "--seed", str(spec.seed)]
    if spec.kind == "grid":
        a += ["--grid", "--grid.x-number", str(spec.grid_n), "--grid.y-number", str(spec.grid_n),
              "--grid.x-length", f"{spec.grid_length}", "--grid.y-length", f"{spec.grid_length}",
              "--grid.attach-length", "100", "--perturb-x", "10", "--perturb-y", "10"]
    elif spec.kind == "spider":
        a += ["--spider", "--spider.arm-number", str(spec.spider_arms), "--spider.circle-number",
              str(spec.spider_circles), "--spider.space-radius", f"{spec.spider_radius}", "--spider.omit-center"]
    elif spec.kind == "rand":
        a += ["--rand", "--rand.iterations", str(spec.rand_iterations), "--rand.min-distance", "80",
              "--rand.max-distance", f"{spec.rand_max_distance}", "--rand.min-angle", "45",
              "--rand.connectivity", "0.9"]
    else:
        raise ValueError(f"unknown network kind {spec.kind!r}")
    a += ["-L", str(spec.lanes), "-S", f"{spec.speed}", "--no-turnarounds.except-deadend",
          "--junctions.corner-detail", "5"]
    if spec.control == "tls":
        a += ["-j", "traffic_light"]
    else:
        a += ["-j", "priority", "--tls.guess", "--random-priority", "--default.priority", "3"]
    if spec.actuated:
        a += ["--tls.default-type", "actuated"]
    if spec.lanes >= 2:
        a += ["--turn-lanes", "1", "--turn-lanes.length", "40", "--random-lanenumber"]
    if spec.peds_bikes:
        a += ["--sidewalks.guess", "--sidewalks.guess.max-speed", "20", "--crossings.guess",
              "--bikelanes.guess", "--bikelanes.guess.max-speed", "20"]
    a += ["--no-warnings", "-o", str(out)]
    return a


def build_network(spec: NetSpec, workdir: Path, what: str = "netgenerate") -> Path:
    """Generate ``workdir/net.net.xml`` for ``spec``."""
    out = (workdir / "net.net.xml").resolve()
    run(netgenerate_args(spec, out), what, cwd=workdir)
    if not out.is_file():
        raise FileNotFoundError(f"{what}: netgenerate wrote no network {out}")
    return out
