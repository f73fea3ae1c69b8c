"""Scene representation, cache and adapters. See :mod:`fimp.data.scene` first."""

from fimp.data.scene import (
    AgentTracks,
    LaneSegments,
    LaneType,
    ObjectType,
    Scene,
    SceneError,
    TurnDirection,
)

__all__ = ["AgentTracks", "LaneSegments", "LaneType", "ObjectType", "Scene", "SceneError", "TurnDirection"]
