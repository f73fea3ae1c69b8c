"""Lane centerlines of a SUMO network as Argoverse-like lane segments with attributes.

* Every normal and internal (junction) lane that cars or bikes may use becomes one polyline
  (sidewalks, crossings and walking areas are left out), resampled so that no segment is
  longer than ``max_segment_length`` and cut into its consecutive point pairs.
* ``is_intersection``: internal lanes of *real* junctions, i.e. nodes with at least 3
  neighbouring nodes. ``--turn-lanes`` splits every approach 40 m before a junction and the
  split point becomes a 2-neighbour "priority" junction whose internal lanes are plain road.
* ``has_traffic_control``: internal lanes whose connection is signalised, internal lanes of
  all-way / priority stop junctions, and approach lanes with a signalised outgoing connection.
* ``turn_direction``: from the connection's ``dir`` (l, L, t -> LEFT; r, R -> RIGHT), on every
  internal piece of a turn that SUMO splits into several internal lanes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fimp.data.scene import LaneSegments, LaneType, TurnDirection

__all__ = ["NetLanes", "extract_lanes", "resample_polyline", "DIR_TO_TURN"]

DIR_TO_TURN = {"l": TurnDirection.LEFT, "L": TurnDirection.LEFT, "t": TurnDirection.LEFT,
               "r": TurnDirection.RIGHT, "R": TurnDirection.RIGHT}
_STOP_JUNCTIONS = {"allway_stop", "priority_stop"}


@dataclass(eq=False)
class NetLanes:
    """All lane segments of one network plus the lane table they were cut from."""

    segments: LaneSegments
    midpoints: np.ndarray  # float64 [L, 2]
    passenger_lane_km: float  # length of normal lanes open to cars (demand sizing)
    junction_points: np.ndarray  # float64 [J, 2], centres of real junctions

    def select(self, index: np.ndarray) -> LaneSegments:
        """Segments ``index`` (sorted) as a LaneSegments with its own compact polyline table."""
        index = np.sort(np.asarray(index, np.int64))
        s = self.segments
        used, inverse = np.unique(s.polyline_index[index], return_inverse=True)
        return LaneSegments(
            start=s.start[index],
            end=s.end[index],
            is_intersection=s.is_intersection[index],
            has_traffic_control=s.has_traffic_control[index],
            turn_direction=s.turn_direction[index],
            lane_type=s.lane_type[index],
            polyline_index=inverse.astype(np.int32),
            polyline_id=s.polyline_id[used],
        )


def resample_polyline(points: np.ndarray, max_len: float) -> np.ndarray:
    """Split every piece of ``points`` [P, 2] longer than ``max_len`` into equal parts."""
    pts = np.asarray(points, np.float64)[:, :2]
    if len(pts) < 2:
        return pts
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:], strict=False):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / max_len - 1e-9)))
        t = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
        out.append(a + t * (b - a))
    res = np.concatenate(out)
    # drop zero-length pieces (SUMO repeats points at some joins)
    keep = np.concatenate([[True], np.hypot(*np.diff(res, axis=0).T) > 1e-6])
    return res[keep]


def _lane_type(lane) -> int | None:
    if lane.allows("passenger"):
        return int(LaneType.VEHICLE)
    if lane.allows("bus"):
        return int(LaneType.BUS)
    if lane.allows("bicycle"):
        return int(LaneType.BIKE)
    return None  # sidewalk, rail, ...


def extract_lanes(net_file: str | Path, max_segment_length: float = 5.0) -> NetLanes:
    """Read ``net_file`` with sumolib and build the lane segments of the whole network."""
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=True)
    real = {n.getID() for n in net.getNodes() if len({m.getID() for m in n.getNeighboringNodes()} - {n.getID()}) >= 3}
    # attributes of internal lanes, from the connections of normal lanes (then along split turns)
    via_attr: dict[str, tuple[int, bool]] = {}
    approach_tl: set[str] = set()
    lanes_by_id = {}
    for edge in net.getEdges():
        for lane in edge.getLanes():
            lanes_by_id[lane.getID()] = lane
    for edge in net.getEdges():
        if edge.getFunction() != "":
            continue
        for lane in edge.getLanes():
            for c in lane.getOutgoing():
                tl = bool(c.getTLSID())
                if tl:
                    approach_tl.add(lane.getID())
                turn = int(DIR_TO_TURN.get(c.getDirection(), TurnDirection.NONE))
                via = c.getViaLaneID()
                seen = set()
                while via and via not in seen:
                    seen.add(via)
                    prev = via_attr.get(via)
                    # a piece shared by several connections keeps a turn if any of them turns
                    if prev is None or (prev[0] == TurnDirection.NONE and turn != TurnDirection.NONE):
                        via_attr[via] = (turn, tl or (prev[1] if prev else False))
                    nxt = lanes_by_id.get(via)
                    vias = [o.getViaLaneID() for o in nxt.getOutgoing()] if nxt is not None else []
                    via = vias[0] if vias else ""
    polylines, ids, inter, htc, turns, types = [], [], [], [], [], []
    lane_km = 0.0
    for edge in net.getEdges():
        func = edge.getFunction()
        if func not in ("", "internal"):
            continue
        node = edge.getFromNode() if func == "internal" else None
        for lane in edge.getLanes():
            ltype = _lane_type(lane)
            if ltype is None:
                continue
            lid = lane.getID()
            if func == "":
                if ltype == LaneType.VEHICLE:
                    lane_km += lane.getLength() / 1000.0
                is_int, tl, turn = False, lid in approach_tl, int(TurnDirection.NONE)
            else:
                turn, tl = via_attr.get(lid, (int(TurnDirection.NONE), False))
                jid = node.getID() if node is not None else ""
                is_int = jid in real
                if node is not None and node.getType() in _STOP_JUNCTIONS:
                    tl = True
            shape = resample_polyline(np.asarray(lane.getShape(), np.float64), max_segment_length)
            if len(shape) < 2:
                continue
            polylines.append(shape)
            ids.append(lid)
            inter.append(is_int)
            htc.append(tl)
            turns.append(turn)
            types.append(ltype)
    segs = LaneSegments.from_polylines(polylines, ids, inter, htc, turns, types)
    mids = 0.5 * (segs.start + segs.end)
    jpts = np.asarray([net.getNode(j).getCoord()[:2] for j in sorted(real)], np.float64).reshape(-1, 2)
    return NetLanes(segments=segs, midpoints=mids, passenger_lane_km=lane_km, junction_points=jpts)
