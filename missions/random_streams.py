"""Random streams (determinism): :func:`seed_streams` derives independent generators from the single
mission seed, one per consumer, so that run ``j`` of a campaign sees the same truth, process noise and
sensor noise whatever the policy."""

from __future__ import annotations

import numpy as np

__all__ = ["STREAMS", "seed_streams"]

STREAMS = ("truth_start", "process_noise", "altimeter", "velocity_sensor", "companion", "link", "policy")


def seed_streams(seed: int) -> dict[str, np.random.Generator]:
    """Independent generators for each consumer, derived from the mission seed.

    ``numpy.random.SeedSequence(seed).spawn(len(STREAMS))``: the sim uses ``truth_start``,
    ``process_noise``, ``altimeter``, ``velocity_sensor`` and ``link``; the companion uses
    ``companion``. A consumer's stream does not depend on how many draws the others make, which is
    what gives common random numbers across policies.
    """
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(STREAMS, children)}
