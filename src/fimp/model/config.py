"""FIMPConfig: every hyperparameter of the network and the loss in one dataclass.

Presets (``FIMPConfig.preset(name)``):

* ``paper``: the paper's Table "Model and training hyperparameters" (C = 128, 8 heads,
  1 agent-lane layer, 3 agent-agent layers, 4 temporal layers, radii 50/50/100 m, k = 10,
  Z = 5, dropout 0.1) for Argoverse 1 (20 history, 30 future steps).
* ``small``: the same network at C = 64 (CPU preset, the size of HiVT-64).
* ``paper-av2`` / ``small-av2``: the same with Argoverse 2 horizons (50 history, 60 future).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

__all__ = ["FIMPConfig", "LANE_FEATURES", "MATCHING_STRATEGIES", "OFFROAD_MODES", "PRESETS", "check_offroad_modes", "zone_end_steps"]

#: future agent-agent matching strategies (paper Table II)
MATCHING_STRATEGIES = ("affinity", "nearest", "radius", "none")
#: lane embedding inputs (``FIMPConfig.lane_features``): Eq. 7 on raw metres, or distance-scaled
LANE_FEATURES = ("raw", "scaled")
#: which modes carry the optional off-road penalty (``offroad_modes``; fimp.train.loss.offroad_loss)
OFFROAD_MODES = ("all", "probability", "ranking", "ranking_only")


def check_offroad_modes(modes: str, what: str = "offroad_modes") -> None:
    """Raise ValueError unless ``modes`` is one of :data:`OFFROAD_MODES` (``what`` names it in the message)."""
    if modes not in OFFROAD_MODES:
        raise ValueError(f"{what} must be one of {', '.join(map(repr, OFFROAD_MODES))}, got {modes!r}")


def _divisors(n: int) -> list[int]:
    return [d for d in range(1, n + 1) if n % d == 0]


def zone_end_steps(num_future: int, num_zones: int) -> list[int]:
    """0-based future step that ends each interaction zone: ``(z + 1) * (T / Z) - 1``.

    The one definition used by the auxiliary affinity loss, the plots and the top-k analysis
    (each zone's partners are judged at the zone's last step).

    Raises:
        ValueError: ``num_zones`` does not divide ``num_future``.
    """
    if num_zones < 1 or num_future % num_zones != 0:
        raise ValueError(f"{num_zones} zones do not divide the {num_future} future steps")
    size = num_future // num_zones
    return [(z + 1) * size - 1 for z in range(num_zones)]


@dataclass(frozen=True)
class FIMPConfig:
    """Hyperparameters of :class:`fimp.model.FIMP`. Defaults are the ``paper`` preset."""

    # horizons
    num_history: int = 20
    num_future: int = 30
    # widths
    hidden: int = 128
    heads: int = 8
    ffn_ratio: int = 4
    dropout: float = 0.1
    num_modes: int = 6
    num_zones: int = 5
    # depths
    encoder_layers: int = 4
    history_lane_layers: int = 1
    history_agent_layers: int = 3
    future_lane_layers: int = 1
    future_agent_layers: int = 3
    temporal_layers: int = 4
    # neighbourhoods (metres)
    agent_radius: float = 50.0
    lane_radius: float = 50.0
    future_lane_radius: float = 100.0
    #: centre of the future lane region, metres ahead of the agent along its heading
    #: (0 = a plain disc; > 0 = the forward-shifted disc the paper hints at)
    future_lane_shift: float = 0.0
    # ablation switches: False removes the module (no parameters are created)
    history_agent_lane: bool = True
    history_agent_agent: bool = True
    future_agent_lane: bool = True
    future_agent_agent: bool = True
    # future agent-agent matching
    matching: str = "affinity"
    top_k: int = 10
    match_radius: float = 50.0
    #: add the (scaled) affinity as a bias to the attention logits of the selected pairs so
    #: the AV-frame projection MLPs are trained by the forecasting loss
    affinity_bias: bool = True
    #: weight of the optional auxiliary affinity loss (0 = off, the paper's training): a listwise
    #: cross-entropy that teaches the affinity of i's winning mode to rank the other agents by their
    #: ground-truth distance to i at the end of each zone (see fimp.train.loss.affinity_aux_loss)
    affinity_aux_weight: float = 0.0
    #: metres: the target distribution over partners j is softmax(-distance_ij / temperature)
    affinity_aux_temperature: float = 5.0
    # lane representation (opt-in; the defaults are the paper's Eq. 7 and plain agent-lane attention,
    # so they add no parameter and change no function; docs/model.md "Lane options")
    #: "raw": Eq. 7, MLP([l_start, l_end - l_start, attr]) on metres in the agent frame; "scaled": the
    #: segment's bearing and heading as unit vectors plus log-scaled distances and length, so that
    #: direction and attributes stay distinguishable far from the agent
    lane_features: str = "raw"
    #: add -softplus(w_h) * distance / lane_distance_scale to the agent-lane attention logits (one
    #: learned w_h per head and block; history and future agent-lane), so near lanes get attention
    #: without the model having to learn it from coordinates
    lane_distance_bias: bool = False
    #: metres: the distance unit of the scaled lane features and of the distance bias
    lane_distance_scale: float = 10.0
    #: append to every segment's features where its lane leads, from the segment chains of the scene
    #: (consecutive segments joined end to start with equal attributes): the log-scaled distance to
    #: the chain's end, the chain's end heading relative to the segment, and which turn directions
    #: the chains starting at that end point carry (fimp.model.lanes.lane_context_features)
    lane_context: bool = False
    # inputs
    #: add a learned embedding of the agent's object type to its motion token (paper: no)
    agent_type_embedding: bool = False
    num_agent_types: int = 7
    # head
    min_scale: float = 1e-3
    #: the confidence d^m also sees how far mode m's endpoint lies from the nearest lane centerline of
    #: the scene (not in the paper): d^m = softplus(MLP(F~^{m,T}) + g sum_r w_r relu(dist - r)) over the
    #: knots r of fimp.model.head.LANE_DISTANCE_KNOTS, the weights w zero at the start (the paper's
    #: head exactly) and the distance detached (it ranks the modes, it does not move them)
    confidence_lane_distance: bool = False
    #: "position": the head outputs each step's location (paper); "delta": it outputs per-step
    #: displacements that are summed over the horizon, which learns far faster on short budgets
    loc_parametrization: str = "position"
    # loss weights (paper: equal)
    reg_weight: float = 1.0
    cls_weight: float = 1.0
    #: share of the regression loss taken over joint worlds (0 = the paper's per-agent
    #: winner-takes-all): with w > 0, reg = (1 - w) * per-agent WTA + w * scene WTA, where the scene
    #: WTA picks one mode per scene (lowest summed ADE of its agents) for every agent of the scene,
    #: so that mode m of all agents is trained as one joint world (fimp.train.loss.fimp_loss)
    joint_weight: float = 0.0
    #: weight of the optional collision penalty (0 = off, the paper's training): predicted agents
    #: of the same mode closer than collision_radius (m) are pushed apart, except where the ground
    #: truth itself is that close (fimp.train.loss.collision_loss)
    collision_weight: float = 0.0
    collision_radius: float = 0.5
    #: weight of the optional off-road penalty (0 = off, the paper's training): every mode's location
    #: at the zones' last steps farther than offroad_margin (m) from every lane centerline of the
    #: scene is pulled back, except where the ground truth itself is that far
    #: (fimp.train.loss.offroad_loss)
    offroad_weight: float = 0.0
    offroad_margin: float = 1.5
    #: which modes carry it: "all" (each mode alike) or "probability" (each mode's penalty weighted
    #: by its detached probability: the expected excess under the predicted mode distribution, so
    #: the modes the model ranks low stay free to cover other futures) or "ranking" (the same with the
    #: probabilities attached: the term also moves probability onto the modes that stay on the lanes)
    #: or "ranking_only" (the same value with the locations detached: it moves only probability and
    #: leaves the trajectories to the paper's regression, a learned form of the inference map prior)
    offroad_modes: str = "all"

    def __post_init__(self) -> None:
        if self.num_history < 2 or self.num_future < 1:
            raise ValueError(f"need num_history >= 2 and num_future >= 1, got {self.num_history}, {self.num_future}")
        if self.num_zones < 1 or self.num_future % self.num_zones != 0:
            raise ValueError(
                f"num_zones={self.num_zones} must divide num_future={self.num_future}; "
                f"choose one of {_divisors(self.num_future)}"
            )
        if not 0.0 <= self.joint_weight <= 1.0:
            raise ValueError(f"joint_weight must lie in [0, 1] (share of the scene-level WTA loss), got {self.joint_weight}")
        if self.collision_weight < 0 or self.collision_radius <= 0:
            raise ValueError(f"need collision_weight >= 0 and collision_radius > 0 (metres), got "
                             f"{self.collision_weight}, {self.collision_radius}")
        if self.offroad_weight < 0 or self.offroad_margin < 0:
            raise ValueError(f"need offroad_weight >= 0 and offroad_margin >= 0 (metres), got "
                             f"{self.offroad_weight}, {self.offroad_margin}")
        check_offroad_modes(self.offroad_modes)
        if self.hidden % self.heads != 0:
            raise ValueError(f"hidden={self.hidden} must be divisible by heads={self.heads}")
        if self.matching not in MATCHING_STRATEGIES:
            raise ValueError(f"matching={self.matching!r} is not one of {MATCHING_STRATEGIES}")
        if self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")
        if self.loc_parametrization not in ("position", "delta"):
            raise ValueError(f"loc_parametrization must be 'position' or 'delta', got {self.loc_parametrization!r}")
        if self.affinity_aux_weight < 0 or self.affinity_aux_temperature <= 0:
            raise ValueError(
                f"need affinity_aux_weight >= 0 and affinity_aux_temperature > 0, got "
                f"{self.affinity_aux_weight}, {self.affinity_aux_temperature}"
            )
        if self.affinity_aux_weight > 0 and not (self.future_agent_agent and self.matching == "affinity"):
            raise ValueError(
                "affinity_aux_weight > 0 trains the learned affinity, which exists only with "
                f"future_agent_agent=True and matching='affinity' (got future_agent_agent={self.future_agent_agent}, "
                f"matching={self.matching!r}); set affinity_aux_weight=0"
            )
        if self.lane_features not in LANE_FEATURES:
            raise ValueError(f"lane_features={self.lane_features!r} is not one of {LANE_FEATURES}")
        for name in ("lane_distance_bias", "lane_context", "confidence_lane_distance"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        scale = self.lane_distance_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale < float("inf"):
            raise ValueError(f"lane_distance_scale must be a finite number of metres > 0, got {scale!r}")
        if self.num_modes < 1:
            raise ValueError(f"num_modes must be >= 1, got {self.num_modes}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        for name in ("agent_radius", "lane_radius", "future_lane_radius", "match_radius"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    @property
    def steps_per_zone(self) -> int:
        return self.num_future // self.num_zones

    def zone_end_steps(self) -> list[int]:
        """The last future step of every zone (see :func:`zone_end_steps`)."""
        return zone_end_steps(self.num_future, self.num_zones)

    @property
    def uses_future_agent_agent(self) -> bool:
        """Future agent-agent interaction exists (switch on and a matching strategy chosen)."""
        return self.future_agent_agent and self.matching != "none"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (for checkpoints and yaml files)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FIMPConfig:
        """Inverse of :meth:`to_dict`; unknown keys are refused (a typo must not pass silently)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown FIMPConfig keys: {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return cls(**d)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> FIMPConfig:
        """A named preset (see the module docstring), optionally with fields overridden."""
        if name not in PRESETS:
            raise ValueError(f"unknown FIMP preset {name!r}; choose one of {', '.join(PRESETS)}")
        return cls.from_dict({**PRESETS[name], **overrides})


_AV2 = {"num_history": 50, "num_future": 60}

#: preset name -> field overrides of the defaults
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {"hidden": 64},
    "paper-av2": dict(_AV2),
    "small-av2": {"hidden": 64, **_AV2},
}
