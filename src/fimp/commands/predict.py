"""Placeholder until its issue lands; replaced by the module's owner."""

from __future__ import annotations


def register(sub) -> None:  # pragma: no cover - replaced
    pass
