"""Keys a mission may no longer hold: settings that were removed (and why) or moved (and where to).

A mission file or a ``--set`` that still uses one fails with a one-line :class:`MissionError` naming the key
and saying what became of it, rather than being silently ignored or refused as unknown.
"""

from __future__ import annotations

__all__ = ["REMOVED_KEYS", "REMOVED_VALUES", "MOVED_KEYS", "retired_key_problem"]

#: Removed settings, by dotted key: why (a few words).
REMOVED_KEYS: dict[str, str] = {
    "filter.velocity_update": "removed: velocity readings always move the particles' velocities by an ensemble Kalman "
                              "update ('ensemble', positions too, and 'weights', reweighting, were measured worse)",
}

#: Removed values of a key that stays, by ``key = value``: why (the check is in :mod:`missions.validation`).
REMOVED_VALUES: dict[str, str] = {
    "filter.jitter_cap = 0": "removed: the uncapped kernel random-walked the cloud faster than the dynamics allow "
                             "(jitter_cap must be > 0)",
}

#: Moved settings, by old dotted key: the new dotted key.
MOVED_KEYS: dict[str, str] = {
    **{f"policy.{key}": f"policy.fisher-drift.{key}" for key in (
        "theta", "drift_lambda", "n_drift_samples", "seek_radius_m", "seek_radius_max_m", "seek_speed_weight",
        "localised_feedback")},
    **{f"policy.{key}": f"policy.fisher-distance.{key}" for key in ("fisher_weight", "fisher_decay_s")},
}


def retired_key_problem(key: str) -> str | None:
    """What to say about the dotted ``key`` if it was removed or moved, else None."""
    if key in REMOVED_KEYS:
        return REMOVED_KEYS[key]
    if key in MOVED_KEYS:
        table, _, name = MOVED_KEYS[key].rpartition(".")
        return f"moved to [{table}] {name} (--set {MOVED_KEYS[key]}=...)"
    return None
