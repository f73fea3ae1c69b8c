"""Argoverse-sized synthetic scenes for tests, the latency benchmark and the first demo.

These are *not* a dataset (the embedded dataset comes from the SUMO simulator,
:mod:`fimp.data.simtraffic`); they only have realistic sizes and plausible geometry: a grid
of straight two-way roads cut into lane segments, agents driving along them at constant
speed with a little curvature, some agents entering late or leaving early.
"""

from __future__ import annotations

import numpy as np

from fimp.data.scene import AgentTracks, LaneSegments, ObjectType, Scene, TurnDirection

__all__ = ["make_synthetic_scene"]


def _grid_polylines(rng: np.random.Generator, num_segments: int, radius: float, seg_len: float):
    """Straight lanes on a grid around the origin until ``num_segments`` segments exist."""
    polylines, inter, turn = [], [], []
    spacing = 20.0
    total = 0
    k = 0
    while total < num_segments:
        offset = (k // 4 - 2) * spacing + rng.uniform(-2, 2)
        direction = k % 4  # east, west, north, south
        t = np.arange(-radius, radius + 1e-6, seg_len)
        if direction in (0, 1):
            line = np.stack([t, np.full_like(t, offset + (1.75 if direction == 0 else -1.75))], -1)
        else:
            line = np.stack([np.full_like(t, offset + (1.75 if direction == 2 else -1.75)), t], -1)
        if direction in (1, 3):
            line = line[::-1]
        need = num_segments - total
        line = line[: need + 1]
        polylines.append(line)
        inter.append(bool(rng.random() < 0.3))
        turn.append(int(rng.choice([TurnDirection.NONE, TurnDirection.LEFT, TurnDirection.RIGHT], p=[0.8, 0.1, 0.1])))
        total += len(line) - 1
        k += 1
    return polylines, inter, turn


def make_synthetic_scene(
    num_agents: int = 30,
    num_lanes: int = 400,
    num_history: int = 20,
    num_future: int = 30,
    radius: float = 50.0,
    seed: int = 0,
    scene_id: str | None = None,
    dt: float = 0.1,
    with_heading: bool = False,
    origin: tuple[float, float] = (0.0, 0.0),
    partial_fraction: float = 0.1,
) -> Scene:
    """One synthetic scene with ``num_agents`` agents and ``num_lanes`` lane segments.

    Agent 0 is the focal agent (observed at every step), agent 1 the AV. Coordinates are in a
    world frame centred on ``origin``.
    """
    rng = np.random.default_rng(seed)
    steps = num_history + num_future
    # agents are placed on grid lanes, so build at least one even for a lane-less scene
    polylines, inter, turn = _grid_polylines(rng, max(num_lanes, 1), radius, seg_len=radius / 10)
    lanes = LaneSegments.from_polylines(
        polylines, [f"lane{k}" for k in range(len(polylines))], inter, None, turn, None
    ) if num_lanes > 0 else LaneSegments.empty()
    pos = np.zeros((num_agents, steps, 2))
    heading = np.zeros((num_agents, steps), np.float32)
    valid = np.ones((num_agents, steps), bool)
    t = np.arange(steps) * dt
    for i in range(num_agents):
        k = rng.integers(len(polylines))
        line = polylines[k]
        d = line[-1] - line[0]
        yaw0 = np.arctan2(d[1], d[0])
        start = line[0] + rng.uniform(0.1, 0.6) * d
        speed = rng.uniform(0.0, 15.0) if i != 0 else rng.uniform(3.0, 15.0)
        yaw_rate = rng.normal(0.0, 0.05)
        yaw = yaw0 + yaw_rate * t
        vel = speed * np.stack([np.cos(yaw), np.sin(yaw)], -1)
        pos[i] = start + np.cumsum(vel * dt, axis=0) - vel[0] * dt
        pos[i] += rng.normal(0.0, 0.02, size=(steps, 2))
        heading[i] = yaw.astype(np.float32)
        if i >= 2 and rng.random() < partial_fraction:
            if rng.random() < 0.5:
                valid[i, : rng.integers(1, num_history)] = False  # enters late
            else:
                valid[i, rng.integers(num_history, steps) :] = False  # leaves early
    pos += np.asarray(origin, np.float64)
    pos[~valid] = 0.0
    lanes.start += np.asarray(origin)
    lanes.end += np.asarray(origin)
    types = np.full(num_agents, ObjectType.VEHICLE, np.int8)
    types[2:] = rng.choice([ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST], size=max(0, num_agents - 2), p=[0.8, 0.1, 0.1])
    is_focal = np.zeros(num_agents, bool)
    is_focal[0] = True
    is_av = np.zeros(num_agents, bool)
    if num_agents > 1:
        is_av[1] = True
    agents = AgentTracks(
        track_id=np.asarray([f"{i}" for i in range(num_agents)]),
        object_type=types,
        is_focal=is_focal,
        is_scored=is_focal.copy(),
        is_av=is_av,
        position=pos,
        heading=np.where(valid, heading, 0.0).astype(np.float32),
        heading_valid=valid.copy() if with_heading else np.zeros_like(valid),
        valid=valid,
    )
    return Scene(
        scene_id=scene_id or f"synthetic-{seed}",
        source="synthetic",
        city="synthetic",
        dt=dt,
        num_history=num_history,
        num_future=num_future,
        agents=agents,
        lanes=lanes,
    ).validate()
