"""Shared companion fixtures: a small fisher-drift MPC on jacksboro, built once per module."""

import numpy as np
import pytest

from dualnav.companion.drift import DriftConstraint
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.mpc_fisher import FisherDriftMpc
from dualnav.companion.plant_model import PlantModel
from dualnav.terrain import load_map

#: The target of the small MPC below (north, east, down), m.
FISHER_TARGET = np.array([11000.0, 9000.0, -1150.0])


def small_fisher_drift(terrain=None, target=FISHER_TARGET, **options) -> FisherDriftMpc:
    """fisher-drift on ``terrain`` (None: jacksboro) towards ``target``: T = 8, N_s = 10, the paper's
    feedback and drift parameters (r = 20 m, θ = 0.2, λ = 0.3, N_dr = 50); ``options`` go to the constructor."""
    feedback = StabilisingFeedback.from_parameters(target, 0.1, 1.0, 2.0, 20.0)
    drift = DriftConstraint.from_parameters(target, 0.1, 1.0, 2.0, 20.0, None, 0.2, 0.3, 1.0, 0.1, 50,
                                            np.random.default_rng(1))
    settings = {"horizon": 8, "n_scenarios": 10, "solve_budget": "wall", **options}
    return FisherDriftMpc(feedback, drift, load_map("jacksboro") if terrain is None else terrain, PlantModel(), 2.0,
                          0.1, np.random.default_rng(2), **settings)


@pytest.fixture(scope="module")
def fisher_drift_factory():
    """:func:`small_fisher_drift` as a fixture (``fisher_drift_factory(**options)``)."""
    return small_fisher_drift
