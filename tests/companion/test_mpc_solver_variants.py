"""The benchmarks' solver variants of ``fisher-drift`` (``benchmarks/mpc_solver_variants.py``) against the flown
solver: the previous path (the field gathered from NLP parameters, point by point, in an MX graph) gives the flown
solutions, and a bad name is refused."""

import sys
from pathlib import Path

import numpy as np
import pytest

from dualnav.companion.drift import DriftConstraint
from dualnav.companion.lyapunov import StabilisingFeedback
from dualnav.companion.mpc_fisher import FisherDriftMpc
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.plant_model import PlantModel
from dualnav.terrain import load_map

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from mpc_solver_variants import FLOWN_VARIANT, SOLVER_VARIANTS, variant_class  # noqa: E402

TARGET = np.array([11000.0, 9000.0, -1150.0])


def build(cls, terrain, feedback):
    drift = DriftConstraint.from_parameters(TARGET, 0.1, 1.0, 2.0, 20.0, None, 0.2, 0.3, 1.0, 0.1, 50,
                                            np.random.default_rng(1))
    return cls(feedback, drift, terrain, PlantModel(), 2.0, 0.1, np.random.default_rng(2),
               solve_budget="iterations", horizon=6, n_scenarios=8)


@pytest.mark.parametrize("variant", ["ipopt-lbfgs-mx-wrapped", "ipopt-lbfgs-mx"])
def test_the_flown_solver_gives_the_gather_paths_solutions_to_rounding(variant):
    """The compiled field in an SX graph (flown) against the field gathered from NLP parameters in an MX graph,
    point by point (``-wrapped``) or on whole rows (flown until 2026-12-22)."""
    terrain = load_map("jacksboro")
    feedback = StabilisingFeedback.from_parameters(TARGET, 0.1, 1.0, 2.0, 20.0)
    flown = build(FisherDriftMpc, terrain, feedback)
    gather = build(variant_class(FisherDriftMpc, variant), terrain, feedback)
    for seed, offset in ((3, [-4000.0, -3000.0, 0.0]), (4, [-2500.0, 1500.0, 0.0])):
        rng = np.random.default_rng(seed)
        mean = np.concatenate([TARGET + offset, [2.0, 1.0, 0.0]])
        cloud = mean + np.array([150.0, 150.0, 10.0, 0.5, 0.5, 0.2]) * rng.standard_normal((2000, 6))
        posterior = Posterior.from_particles(0.0, cloud)
        a, b = flown.step(posterior), gather.step(posterior)
        # The same operations in another order (the field's sums, the SX graph, the compiled recursion): to rounding,
        # measured 3e-16 to 4e-14.
        assert a.success and a.success == b.success and a.iterations == b.iterations
        np.testing.assert_allclose(a.u_ned, b.u_ned, rtol=0, atol=1e-12)


def test_the_flown_variant_is_listed_and_an_unknown_one_is_refused():
    assert SOLVER_VARIANTS[FLOWN_VARIANT] == {"graph": "SX", "field": "callback", "recursion": "compiled",
                                              "solver": "ipopt", "hessian": "limited-memory",
                                              "options": {"calc_lam_p": False}}
    assert variant_class(FisherDriftMpc, FLOWN_VARIANT).compiled_recursion and FisherDriftMpc.compiled_recursion
    with pytest.raises(ValueError, match="solver variant"):
        variant_class(FisherDriftMpc, "fastest-please")
