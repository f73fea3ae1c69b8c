"""Traffic demand: a distribution of IDM vehicle types and capped random trips.

Vehicle types are drawn here with numpy (the distributions of SUMO's
``createVehTypeDistribution.py`` recipe in docs/sumo.md section 7) so their lengths are known
exactly when positions are shifted from the front bumper to the vehicle centre.

Demand is sized *closed loop*: about twice the trips the network can hold, with the number of
vehicles in the network capped at ``rho`` vehicles per passenger lane-km
(``sumo --max-num-vehicles``), which keeps every network away from gridlock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from fimp.data.scene import ObjectType
from fimp.data.simtraffic.network import NetSpec
from fimp.data.simtraffic.sumo_env import SimError, python_tool

__all__ = ["VType", "Demand", "random_vtypes", "write_vtypes", "build_demand", "PED_TYPE"]

#: SUMO's default pedestrian type (randomTrips --pedestrians uses it)
PED_TYPE = "DEFAULT_PEDTYPE"
PED_LENGTH = 0.215
_VCLASS_TO_TYPE = {
    "passenger": ObjectType.VEHICLE,
    "delivery": ObjectType.VEHICLE,
    "truck": ObjectType.VEHICLE,
    "bus": ObjectType.BUS,
    "motorcycle": ObjectType.MOTORCYCLIST,
    "bicycle": ObjectType.CYCLIST,
    "pedestrian": ObjectType.PEDESTRIAN,
}


@dataclass(frozen=True)
class VType:
    id: str
    vclass: str
    length: float
    attrs: dict = field(default_factory=dict)  # further vType attributes (strings)

    @property
    def object_type(self) -> int:
        return int(_VCLASS_TO_TYPE.get(self.vclass, ObjectType.UNKNOWN))


def _clip_normal(rng: np.random.Generator, mean: float, sd: float, lo: float, hi: float) -> float:
    return float(np.clip(rng.normal(mean, sd), lo, hi))


def random_vtypes(rng: np.random.Generator, n_cars: int = 20) -> list[VType]:
    """``n_cars`` IDM passenger types (carDist0..), a few delivery vans and one bicycle type."""
    out = []
    for i in range(n_cars):
        delivery = i >= n_cars - 2  # two longer, slower types
        length = _clip_normal(rng, 6.5, 0.6, 5.5, 7.5) if delivery else _clip_normal(rng, 4.6, 0.5, 3.5, 6.0)
        attrs = {
            "carFollowModel": "IDM",
            "tau": f"{_clip_normal(rng, 1.2, 0.3, 0.6, 2.2):.3f}",
            "accel": f"{_clip_normal(rng, 2.6 if not delivery else 1.8, 0.5, 1.2, 4.0):.3f}",
            "decel": f"{_clip_normal(rng, 4.5, 0.6, 3.0, 6.0):.3f}",
            "speedFactor": f"{_clip_normal(rng, 1.0, 0.1, 0.75, 1.3):.3f}",
            "speedDev": "0",
            "minGap": f"{_clip_normal(rng, 2.5, 0.5, 1.0, 4.0):.3f}",
            "delta": "4",
            "stepping": "0.25",
            "lcAssertive": f"{rng.uniform(0.8, 1.8):.3f}",
            "lcSpeedGain": f"{rng.uniform(0.5, 2.0):.3f}",
            "impatience": f"{rng.uniform(0.0, 0.6):.3f}",
        }
        out.append(VType(f"carDist{i}", "delivery" if delivery else "passenger", round(length, 3), attrs))
    out.append(VType("bike", "bicycle", 1.6, {"carFollowModel": "IDM", "maxSpeed": "5.5", "accel": "1.2",
                                               "decel": "3.0", "speedFactor": "1.0", "speedDev": "0.1",
                                               "minGap": "0.5", "tau": "1.0"}))
    return out


def write_vtypes(vtypes: list[VType], path: Path) -> Path:
    """Write ``vtypes`` as a SUMO additional file with a ``carDist`` vTypeDistribution."""
    lines = ['<additional>', '    <vTypeDistribution id="carDist">']
    for v in vtypes:
        if v.vclass == "bicycle":
            continue
        extra = " ".join(f"{k}={quoteattr(str(x))}" for k, x in v.attrs.items())
        lines.append(f'        <vType id="{v.id}" vClass="{v.vclass}" length="{v.length}" {extra} probability="1"/>')
    lines.append("    </vTypeDistribution>")
    for v in vtypes:
        if v.vclass == "bicycle":
            extra = " ".join(f"{k}={quoteattr(str(x))}" for k, x in v.attrs.items())
            lines.append(f'    <vType id="{v.id}" vClass="bicycle" length="{v.length}" {extra}/>')
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass(frozen=True)
class Demand:
    """Files and caps of one shard's demand."""

    vtypes_file: Path
    route_files: list[Path]
    max_vehicles: int
    max_persons: int
    vtypes: list[VType]


def density_rho(spec: NetSpec, rng: np.random.Generator) -> float:
    """Vehicles per passenger lane-km that the network can carry without jamming (docs/sumo.md §2)."""
    if spec.lanes >= 2 and spec.control == "tls":
        return float(rng.uniform(8.0, 14.0))
    if spec.lanes >= 2:
        return float(rng.uniform(7.0, 11.0))
    return float(rng.uniform(5.0, 8.0))


def build_demand(
    spec: NetSpec,
    net_file: Path,
    lane_km: float,
    end_s: float,
    workdir: Path,
    rng: np.random.Generator,
    seed: int,
    demand_scale: float = 1.0,
    max_vehicles: int | None = None,
    density_scale: float = 1.0,
) -> Demand:
    """Vehicle types plus randomTrips car (and bike, pedestrian) trips until ``end_s``.

    ``density_scale`` multiplies the vehicles per lane-km of :func:`density_rho` (a preset's
    busier traffic); ``demand_scale`` scales both that and ``max_vehicles`` (the gridlock retry).
    """
    vtypes = random_vtypes(rng)
    vt_file = write_vtypes(vtypes, (workdir / "vtypes.add.xml").resolve())
    rho = density_rho(spec, rng) * demand_scale * density_scale
    cap = max(5, int(round(rho * lane_km)))
    if max_vehicles is not None:
        cap = min(cap, int(max_vehicles * demand_scale))
    est_trip_s = 0.6 * spec.extent / (0.5 * spec.speed)
    period = max(0.05, 0.5 * est_trip_s / cap)
    files = []
    common = ["-n", str(net_file), "-a", str(vt_file), "-b", "0", "-e", f"{end_s:.1f}", "--validate",
              "--fringe-factor", "10"]
    min_dist = f"{min(250.0, 0.3 * spec.extent):.0f}"
    cars = (workdir / "cars.trips.xml").resolve()
    python_tool("randomTrips.py", [*common, "-o", str(cars), "-p", f"{period:.4f}", "--seed", str(seed),
                                   "--min-distance", min_dist, "--prefix", "c",
                                   "--trip-attributes", 'type="carDist" departLane="best" departSpeed="max"'],
                "randomTrips (cars)", cwd=workdir)
    files.append(cars)
    max_persons = 0
    if spec.peds_bikes:
        bikes = (workdir / "bikes.trips.xml").resolve()
        python_tool("randomTrips.py", [*common, "-o", str(bikes), "-p", f"{10 * period:.4f}", "--seed", str(seed + 1),
                                       "--vclass", "bicycle", "--prefix", "b", "--min-distance", min_dist,
                                       "--trip-attributes", 'type="bike" departLane="best"'],
                    "randomTrips (bikes)", cwd=workdir)
        peds = (workdir / "peds.trips.xml").resolve()
        python_tool("randomTrips.py", ["-n", str(net_file), "-b", "0", "-e", f"{end_s:.1f}", "--pedestrians",
                                       "--prefix", "p", "--max-distance", "600", "-p", f"{3 * period:.4f}",
                                       "--seed", str(seed + 2), "-o", str(peds)],
                    "randomTrips (pedestrians)", cwd=workdir)
        files += [f for f in (bikes, peds) if f.is_file()]
        max_persons = max(5, cap // 3)
    for f in files:
        if not f.is_file():
            raise SimError(f"randomTrips wrote no trips {f}")
    return Demand(vt_file, files, cap, max_persons, vtypes)
