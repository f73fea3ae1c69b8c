"""State-dict layouts of the FIMP network across checkpoint format versions.

Format 1 (fimp <= commit 75cbeaf) kept every module at the top level of ``FIMP``; format 2
groups them as the paper's figure (``lanes``, ``history``, ``future``, ``head``). The weights
themselves are unchanged, so a format-1 state dict loads after renaming its keys.
"""

from __future__ import annotations

from typing import Any

__all__ = ["STATE_DICT_VERSION", "upgrade_state_dict"]

#: the state-dict layout this fimp writes
STATE_DICT_VERSION = 2

#: first key component of format 1 -> its place in format 2
_V1_TO_V2 = {
    "encoder": "history.motion",
    "lane_encoder": "lanes",
    "history_lane": "history.lane",
    "history_agent": "history.agent",
    "projection": "future.projection",
    "future_lane": "future.lane",
    "gru1": "future.gru1",
    "affinity_feat": "future.matching.feat",
    "affinity_pose": "future.matching.pose",
    "affinity_log_scale": "future.matching.log_scale",
    "future_agent": "future.agent",
    "temporal": "future.temporal",
    "gru2": "future.gru2",
    "head": "head.laplace",
    "confidence": "head.confidence",
}


def upgrade_state_dict(state: dict[str, Any], version: int, prefix: str = "") -> dict[str, Any]:
    """Rename the keys of a FIMP state dict of format ``version`` to the current layout.

    Args:
        state: parameter name -> tensor; keys outside ``prefix`` are kept as they are.
        version: the checkpoint's format version (1 or 2).
        prefix: the network's prefix inside ``state`` (``"model."`` in a Lightning checkpoint).
    Raises:
        ValueError: an unknown version, or a key that format ``version`` never had (the
            message names it).
    """
    if version == STATE_DICT_VERSION:
        return dict(state)
    if version != 1:
        raise ValueError(f"checkpoint format {version} is unknown to this fimp (it reads formats 1 and {STATE_DICT_VERSION})")
    out: dict[str, Any] = {}
    for key, value in state.items():
        if not key.startswith(prefix):
            out[key] = value
            continue
        head, _, rest = key[len(prefix):].partition(".")
        if head not in _V1_TO_V2:
            raise ValueError(
                f"checkpoint format 1 has no parameter {key!r}: its weights cannot be mapped onto this "
                f"fimp's model layout (known format-1 modules: {', '.join(_V1_TO_V2)})"
            )
        out[prefix + _V1_TO_V2[head] + ("." + rest if rest else "")] = value
    return out
