"""The one error a mission can raise: :class:`MissionError`, whose one-line message names the file and the
dotted key, e.g. ``missions/x.toml: plant.u_max_m_s2: must be > 0 (got -1)``."""

from __future__ import annotations

__all__ = ["MissionError", "mission_error", "check"]


class MissionError(ValueError):
    """A mission file that cannot be flown; the message names the file and the key."""


def mission_error(source: str, key: str, problem: str) -> MissionError:
    """``MissionError("<source>: <key>: <problem>")``."""
    return MissionError(f"{source}: {key}: {problem}")


def check(cond: bool, source: str, key: str, problem: str) -> None:
    """Raise :func:`mission_error` unless ``cond``."""
    if not cond:
        raise mission_error(source, key, problem)
