"""The compiled filter kernels (companion/filter_kernels.py) against the numpy reference.

Exact where the arithmetic is the same (the systematic ancestors: the same cumulative sums and points), to rounding
where only the order of operations differs (weights and ESS: a handful of roundings per entry, so a relative
``16 ε`` bound), and the whole filter against the Kalman reference in tests/companion/test_particle_filter.py
(which runs the default, compiled path). The normals: tests/companion/test_kernel_normals.py.
"""

import numpy as np
import pytest

from dualnav.companion import filter_kernels as fk
from dualnav.companion.particle_filter import ParticleFilter, weighted_mean_and_covariance
from dualnav.companion.plant_model import PlantModel
from dualnav.companion.resampling import effective_sample_size, normalise_log_weights, systematic_resample
from dualnav.terrain import load_map
from straight_flight import PRIOR_STD, centre_truth, fly_straight

EPS = np.finfo(float).eps


def test_normalise_matches_the_numpy_weights_and_ess():
    rng = np.random.default_rng(2)
    candidate = -0.5 * rng.standard_normal(5000) ** 2 * 40.0
    candidate[::7] = -np.inf  # off the map
    peak = float(np.max(candidate))
    weights, log_weights = np.empty(5000), np.empty(5000)
    ess = fk.normalise(candidate, peak, weights, log_weights)
    want_w, want_log = normalise_log_weights(candidate)
    np.testing.assert_allclose(weights, want_w, rtol=16 * EPS, atol=0.0)
    np.testing.assert_allclose(log_weights[np.isfinite(want_log)], want_log[np.isfinite(want_log)],
                               rtol=16 * EPS, atol=16 * EPS)
    assert np.all(weights[::7] == 0.0) and np.all(log_weights[::7] == -np.inf)
    assert ess == pytest.approx(effective_sample_size(want_w), rel=16 * EPS * 5000)


@pytest.mark.parametrize("n_out", [3000, 5000, 8000])
def test_systematic_ancestors_are_the_numpy_ones_exactly(n_out):
    rng = np.random.default_rng(3)
    weights = rng.random(5000) ** 8
    weights[-10:] = 0.0  # trailing zeros are never chosen
    weights /= weights.sum()
    ancestors = np.empty(n_out, dtype=np.int64)
    fk.systematic_ancestors(weights, np.random.default_rng(4).random(), ancestors)
    np.testing.assert_array_equal(ancestors, systematic_resample(weights, np.random.default_rng(4), n_out))
    assert ancestors.max() < 4990


def test_weighted_moments_match_numpy():
    """The two-pass sums against numpy's; relative ``N ε`` is the classic bound for a sum of N terms."""
    rng = np.random.default_rng(5)
    state = np.ascontiguousarray(rng.standard_normal((6, 2000)) * [[300], [300], [20], [1], [1], [1]] + 1e4)
    weights = rng.random(2000)
    weights /= weights.sum()
    mean, cov = np.empty(6), np.empty((6, 6))
    fk.weighted_moments(state, weights, mean, cov)
    want_mean, want_cov = weighted_mean_and_covariance(state.T, weights)
    np.testing.assert_allclose(mean, want_mean, rtol=2000 * EPS)
    np.testing.assert_allclose(cov, want_cov, rtol=1e-10, atol=2000 * EPS * np.abs(want_cov).max())
    np.testing.assert_array_equal(cov, cov.T)


def test_off_map_particles_get_weight_exactly_zero_on_the_spline_path():
    terrain = load_map("jacksboro")
    n0, n1, e0, e1 = terrain.extent
    mean = np.array([n1 - 50.0, 0.5 * (e0 + e1), -float(terrain.elevation(n1 - 50.0, 0.5 * (e0 + e1))) - 300.0,
                     0, 0, 0])
    pf = ParticleFilter(PlantModel(), terrain, 4000, mean, [200.0, 50.0, 5.0, 0.1, 0.1, 0.1],
                        np.random.default_rng(0), resample_threshold=0.0)
    posterior = pf.update_altitude(0.1, 300.0, np.zeros(3))
    off = ~terrain.contains(posterior.particles[:, 0], posterior.particles[:, 1])
    assert off.sum() > 100
    assert np.all(posterior.weights[off] == 0.0) and np.all(posterior.weights[~off] > 0.0)
    assert np.isfinite(posterior.mean).all()


def _run(kernels: str, seed: int, terrain, n=3000):
    truth = centre_truth(terrain)
    pf = ParticleFilter(PlantModel(), terrain, n, truth, PRIOR_STD, np.random.default_rng(seed), sigma_alt_m=2.0,
                        kernels=kernels, n_acquisition=2 * n)
    posterior, state = fly_straight(pf, terrain, truth, 40)
    return pf, posterior, state


def test_compiled_filter_is_reproducible_and_agrees_with_the_numpy_one():
    """Same seed, same cloud (bit for bit) on the compiled path; and both paths localise on the real map: their
    estimates agree within the posterior spread (the streams differ, so only statistically)."""
    terrain = load_map("jacksboro")
    a, pa, truth = _run("numba", 11, terrain)
    b, _, _ = _run("numba", 11, terrain)
    np.testing.assert_array_equal(a.particles, b.particles)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.n_resamples > 0
    _, pn, _ = _run("numpy", 11, terrain)
    for posterior in (pa, pn):
        spread = np.sqrt(np.diag(posterior.cov)[:2])
        assert np.all(np.abs(posterior.mean[:2] - truth[:2]) < 5 * spread + 5.0)


def test_unknown_kernels_are_refused():
    with pytest.raises(ValueError, match="kernels"):
        ParticleFilter(PlantModel(), load_map("jacksboro"), 10, np.zeros(6), np.ones(6), np.random.default_rng(0),
                       kernels="fortran")


def test_normalise_and_moments_match_numpy():
    """The weights as :func:`normalise` (to rounding, the same relative ``16 ε``), and the moments about a shift
    ``s`` 100 m and 1 m/s off the mean against numpy's two-pass ones: each shifted sum of N terms carries a relative
    ``N ε`` of ``Σ w |x - s|²`` (the covariance plus ``δ δᵀ``, ``δ = m - s``), and the subtraction of ``δ δᵀ`` one ``ε``
    more of it, so the bound on entry (r, c) is ``2 N ε sqrt((P_rr + δ_r²)(P_cc + δ_c²))``."""
    rng = np.random.default_rng(6)
    n = 5000
    state = np.ascontiguousarray(rng.standard_normal((6, n)) * [[300], [300], [20], [1], [1], [1]] + 1e4)
    candidate = -0.5 * rng.standard_normal(n) ** 2 * 4.0
    candidate[::11] = -np.inf
    peak = float(np.max(candidate))
    want_w, want_log = normalise_log_weights(candidate)
    want_mean, want_cov = weighted_mean_and_covariance(state.T, want_w)
    shift = want_mean + np.array([100.0, -100.0, 30.0, 1.0, -1.0, 0.5])
    weights, log_weights, mean, cov = np.empty(n), np.empty(n), np.empty(6), np.empty((6, 6))
    ess = fk.normalise_and_moments(candidate, peak, state, shift, weights, log_weights, mean, cov)
    np.testing.assert_allclose(weights, want_w, rtol=16 * EPS, atol=0.0)
    finite = np.isfinite(want_log)
    np.testing.assert_allclose(log_weights[finite], want_log[finite], rtol=16 * EPS, atol=16 * EPS)
    assert ess == pytest.approx(effective_sample_size(want_w), rel=16 * EPS * n)
    delta = want_mean - shift
    spread = np.sqrt(np.diag(want_cov) + delta**2)
    np.testing.assert_allclose(mean, want_mean, rtol=0.0, atol=2 * n * EPS * np.max(np.abs(state)))
    assert np.all(np.abs(cov - want_cov) <= 2 * n * EPS * np.outer(spread, spread))
    np.testing.assert_array_equal(cov, cov.T)


@pytest.mark.parametrize("kernels", ["numba", "numpy"])
@pytest.mark.parametrize("marginalise_down", [True, False])
def test_the_updates_predicted_reading_is_the_predicted_clouds_height_moments(kernels, marginalise_down):
    """``predicted_reading`` (the update's own pass) against predicted_height_moments on the predicted cloud (a
    second lookup): the same sums in another order, so equal to a few roundings of the residuals' scale."""
    from dualnav.companion.filter_health import posterior_height_moments

    terrain = load_map("jacksboro")
    model = PlantModel()
    mean, std = np.array([5000.0, 5000.0, -1500.0, 3.0, 1.0, 0.0]), np.array([300.0, 300.0, 20.0, 1.0, 1.0, 0.5])

    def make():
        return ParticleFilter(model, terrain, 4000, mean, std, np.random.default_rng(5), sigma_alt_m=3.0,
                              marginalise_down=marginalise_down, kernels=kernels)

    truth = mean.copy()
    pf, twin = make(), make()
    for k in range(1, 6):
        t = 0.1 * k
        truth[:3] += 0.1 * truth[3:]
        reading = float(-truth[2] - terrain.elevation(np.array([truth[0]]), np.array([truth[1]]))[0])
        twin.predict(t, np.zeros(3))  # the same draws as pf's update's prediction
        want = posterior_height_moments(twin.posterior(), terrain)
        pf.update_altitude(t, reading, np.zeros(3))
        got = pf.predicted_reading
        assert got[0] == pytest.approx(want[0], abs=1e-6) and got[1] == pytest.approx(want[1], rel=1e-6), (k, got, want)
        twin.update_altitude(t, reading, np.zeros(3))


_FLIGHT_AFTER_WARM_UP = r"""
import sys
import numpy as np
from numba.core.registry import CPUDispatcher
from dualnav.companion import filter_kernels, kernel_normals
from dualnav.companion.estimator import build_filter
from dualnav.missions import load_mission
from dualnav.terrain import load_map, spline_kernels
sys.path.insert(0, sys.argv[1])
from straight_flight import centre_truth, fly_straight

def signatures():
    return {(module.__name__, name): len(obj.signatures) for module in (filter_kernels, kernel_normals, spline_kernels)
            for name, obj in vars(module).items() if isinstance(obj, CPUDispatcher)}

mission = load_mission("jacksboro").with_overrides(filter__n_particles=1500, filter__n_particles_acquisition=3000,
                                                  filter__acquisition_max_s=2.0)
terrain = load_map(mission.resolve_map_path())
filter_kernels.warm_up(terrain)
before = signatures()
pf = build_filter(mission, terrain, np.random.default_rng(0))
fly_straight(pf, terrain, centre_truth(terrain), 120)
assert pf.n_resamples > 0 and pf.n_particles == 1500, (pf.n_resamples, pf.n_particles)
after = signatures()
print(sorted(key for key in after if after[key] != before.get(key, 0)))
"""


def test_a_flight_after_warm_up_compiles_nothing(tmp_path):
    """The flown filter (the mission's settings: RB down, regularised resampling, the acquisition's cut) after
    :func:`warm_up`, in a fresh interpreter so that no other test has compiled anything for it: no kernel gains a
    specialisation during the flight (one would be a compile of seconds at its first reading on a first start)."""
    import subprocess
    import sys
    from pathlib import Path
    script = tmp_path / "flight_after_warm_up.py"
    script.write_text(_FLIGHT_AFTER_WARM_UP)
    done = subprocess.run([sys.executable, str(script), str(Path(__file__).parent)], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout
