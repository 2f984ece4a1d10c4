"""The seek set: localising terrain mapped around the target, the seek radius sized to reach it."""

import numpy as np
import pytest

from dualnav.companion.localisation import LocalisationGate
from dualnav.companion.mpc_fisher import NO_SEEK_SET_M
from dualnav.companion.particle_filter import Posterior
from dualnav.companion.seek_set import SeekSet, localising_mask, localising_trace_bound
from dualnav.terrain import TerrainMap

TARGET_NE = np.array([5000.0, 5000.0])


def flat_with_hills(centre_ne, radius_m=600.0, amplitude_m=80.0, size_m=12000.0, spacing_m=50.0):
    """Flat ground (300 m) with a patch of rolling hills of ``radius_m`` around ``centre_ne`` (a product of
    sines under a smooth window: slopes in every direction), on a ``spacing_m`` grid."""
    axis = np.arange(0.0, size_m + spacing_m / 2, spacing_m)
    n, e = np.meshgrid(axis, axis, indexing="ij")
    r = np.hypot(n - centre_ne[0], e - centre_ne[1])
    window = np.where(r < radius_m, np.cos(0.5 * np.pi * r / radius_m) ** 2, 0.0)
    hills = np.sin(2 * np.pi * n / 400.0) * np.sin(2 * np.pi * e / 400.0)
    return TerrainMap(axis, axis, 300.0 + amplitude_m * window * hills, name="hills")


def test_the_trace_bound_is_n_l_squared_over_four_sigma_squared():
    assert localising_trace_bound(2.0, 500, 50.0) == pytest.approx(500 * 2500 / 16)
    with pytest.raises(ValueError):
        localising_trace_bound(0.0, 500, 50.0)


def test_isotropic_slopes_localise_one_way_slopes_and_flat_ground_do_not():
    bound = localising_trace_bound(2.0, 50, 50.0)  # 7812.5: isotropic E h² >= 2 / bound = 2.56e-4
    isotropic = np.array([0.0, 0.0, 3e-4, 0.0, 3e-4])[:, None]
    weak = np.array([0.0, 0.0, 2e-4, 0.0, 2e-4])[:, None]
    ridge = np.array([0.0, 0.0, 0.5, 0.0, 0.0])[:, None]  # steep, but every slope points north
    flat = np.zeros((5, 1))
    assert localising_mask(np.hstack([isotropic, weak, ridge, flat]), bound).tolist() == [True, False, False, False]


def test_a_slope_localises_by_its_variation_not_its_steepness():
    """The reading is ``-d - h(p)`` with ``d`` unknown: what localises is the slopes' covariance ``C``, not
    their second moment ``M = m mᵀ + C``. A 5 % ramp north whose slope varies only across it (east) has
    ``tr M⁻¹`` = 2900 under the bound and ``tr C⁻¹`` = 10⁶ above it; varying along it too, it localises."""
    bound = localising_trace_bound(2.0, 50, 50.0)  # 7812.5
    mean = np.array([0.05, 0.0])
    for along, expected in ((1e-6, False), (4e-4, True)):
        second = np.outer(mean, mean) + np.diag([along, 4e-4])
        moments = np.array([mean[0], mean[1], second[0, 0], second[0, 1], second[1, 1]])[:, None]
        uncentred = moments * np.array([0.0, 0.0, 1.0, 1.0, 1.0])[:, None]  # the same second moments, mean 0
        assert localising_mask(moments, bound).tolist() == [expected]
        assert localising_mask(uncentred, bound).tolist() == [True]


def test_the_seek_radius_grows_to_reach_localising_terrain_beyond_the_base_radius():
    hills = TARGET_NE + [0.0, 3500.0]  # the patch's edge is 2900 m east of the target
    terrain = flat_with_hills(hills)
    seek = SeekSet.around(terrain, TARGET_NE, 2000.0, 8000.0, 100.0, localising_trace_bound(2.0, 500, 50.0))
    assert 2900.0 - 2 * 100.0 <= seek.localising_distance_m <= 3500.0  # the blur smears the edge
    assert seek.radius_m == pytest.approx(seek.localising_distance_m + 3 * 100.0)
    assert seek.distance_to_localising_m(TARGET_NE) == pytest.approx(seek.localising_distance_m + 100.0, abs=60.0)
    # The guide's nodes are inside the seek set, one blur deep in the localising terrain.
    edge = TARGET_NE + [0.0, seek.localising_distance_m]
    assert seek.distance_to_localising_m(edge) == pytest.approx(100.0, abs=60.0)
    assert seek.distance_to_localising_m(hills) > 0.0
    # Far beyond the lattice: the nearest edge node's distance plus the way there (never less than the truth).
    assert seek.distance_to_localising_m(TARGET_NE - [20000.0, 0.0]) >= np.hypot(20000.0, 3500.0) - 600.0 - 200.0


def test_a_base_radius_that_already_holds_localising_terrain_is_kept():
    terrain = flat_with_hills(TARGET_NE + [0.0, 1200.0])
    seek = SeekSet.around(terrain, TARGET_NE, 2000.0, 8000.0, 100.0, localising_trace_bound(2.0, 500, 50.0))
    assert seek.localising_distance_m < 1200.0 and seek.radius_m == 2000.0


def test_without_localising_terrain_the_base_radius_stays_and_the_distance_is_infinite():
    terrain = flat_with_hills(TARGET_NE + [0.0, 9000.0])  # beyond the search radius
    seek = SeekSet.around(terrain, TARGET_NE, 2000.0, 4000.0, 100.0, localising_trace_bound(2.0, 500, 50.0))
    assert seek.radius_m == 2000.0 and np.isinf(seek.localising_distance_m)
    assert np.isinf(seek.distance_to_localising_m(TARGET_NE))
    assert "no localising terrain" in seek.describe()


# -- fisher-drift with a seek set ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def seeker(fisher_drift_factory):
    from dualnav.terrain import load_map
    from tests.companion.conftest import FISHER_TARGET

    seek = SeekSet.around(load_map("jacksboro"), FISHER_TARGET[:2], 1500.0, 6000.0, 100.0,
                          localising_trace_bound(2.0, 400, 50.0))
    return fisher_drift_factory(solve_budget="iterations", seek_radius_m=1500.0, seek_set=seek)


def cloud(mean, std, n=2000, seed=3):
    rng = np.random.default_rng(seed)
    return Posterior.from_particles(0.0, np.asarray(mean) + np.asarray(std) * rng.standard_normal((n, 6)))


def relocalising_verdict(posterior, policy):
    gate = LocalisationGate(50.0, 100.0)
    gate.update(np.diag([100.0, 100.0, 1.0, 0.01, 0.01, 0.01]), in_target_set=False)  # a fix on the way
    return gate.update(posterior.cov, bool(policy.feedback.in_target_set(posterior.mean)))


def test_with_localising_terrain_relocalising_keeps_the_cloud_blur_and_the_guide_leads(seeker):
    from tests.companion.conftest import FISHER_TARGET

    posterior = cloud(np.concatenate([FISHER_TARGET + [300.0, 0.0, 0.0], np.zeros(3)]),
                      [60.0, 60.0, 1.0, 0.1, 0.1, 0.1])
    v = relocalising_verdict(posterior, seeker)
    assert v.relocalising and seeker.relocalise_blur_m(v) == 0.0
    node = seeker.seek_set.guide_ne(posterior.mean)
    north, east, weight, speed = seeker.guide(posterior.mean, v)
    if node is None:  # the estimate is on localising terrain already
        assert weight == 0.0
    else:
        assert (north, east) == tuple(node) and weight > 0
    assert speed > 0  # seeking in the set: the speed reward is on
    far = cloud(np.concatenate([FISHER_TARGET + [4000.0, 0.0, 0.0], np.zeros(3)]), [60.0, 60.0, 1.0, 0.1, 0.1, 0.1])
    assert seeker.guide(far.mean, relocalising_verdict(far, seeker)) == (0.0, 0.0, 0.0, 0.0)  # the drift binds


def test_the_guide_points_at_the_nearest_localising_node_and_switches_off_on_it():
    hills = TARGET_NE + [0.0, 2500.0]
    seek = SeekSet.around(flat_with_hills(hills), TARGET_NE, 3000.0, 8000.0, 100.0,
                          localising_trace_bound(2.0, 500, 50.0))
    node = seek.guide_ne(TARGET_NE)
    assert node is not None and node[1] > TARGET_NE[1] + 1500.0
    assert np.hypot(*(node - TARGET_NE)) == pytest.approx(seek.distance_to_localising_m(TARGET_NE), abs=50.0)
    assert seek.guide_ne(hills) is None
    assert SeekSet.around(flat_with_hills(TARGET_NE + [0.0, 9000.0]), TARGET_NE, 2000.0, 4000.0, 100.0,
                          localising_trace_bound(2.0, 500, 50.0)).guide_ne(TARGET_NE) is None


def test_the_plan_is_held_in_the_seek_set_only_while_the_drift_constraint_is_released(seeker):
    from tests.companion.conftest import FISHER_TARGET

    spread = [60.0, 60.0, 1.0, 0.1, 0.1, 0.1]
    near = cloud(np.concatenate([FISHER_TARGET + [900.0, 0.0, 0.0], np.zeros(3)]), spread)
    v = relocalising_verdict(near, seeker)
    assert not seeker.drift_active(near.mean, v)
    assert seeker.plan_seek_radius_m(near.mean, v) == seeker.seek_radius_m
    far = cloud(np.concatenate([FISHER_TARGET + [4000.0, 0.0, 0.0], np.zeros(3)]), spread)
    v_far = relocalising_verdict(far, seeker)
    assert seeker.drift_active(far.mean, v_far) and seeker.plan_seek_radius_m(far.mean, v_far) == NO_SEEK_SET_M
    assert seeker.plan_seek_radius_m(near.mean, None) == NO_SEEK_SET_M


def plan_positions(policy, x_hat):
    """The mean positions ``p̄_1 .. p̄_T`` of the policy's last plan from ``x_hat`` (no noise)."""
    return policy.plan_path(x_hat, policy.last_plan)[:, :2]


def hills_policy(hills_east_m: float, seek_radius_m: float, seek_set: bool):
    """A small fisher-drift (T = 8, N_s = 10) to a target over flat ground with hills ``hills_east_m`` east."""
    from tests.companion.conftest import small_fisher_drift

    target = np.array([5000.0, 5000.0, -600.0])
    terrain = flat_with_hills(target[:2] + [0.0, hills_east_m])
    seek = SeekSet.around(terrain, target[:2], seek_radius_m, 8000.0, 100.0,
                          localising_trace_bound(2.0, 400, 50.0)) if seek_set else None
    return small_fisher_drift(terrain, target, solve_budget="iterations", seek_radius_m=seek_radius_m,
                              seek_set=seek), target


@pytest.mark.parametrize("guided", [True, False])
def test_the_guide_leads_a_plan_over_flat_ground_towards_localising_terrain(guided, monkeypatch):
    """Relocalising at the target over flat ground, hills from 1.9 km east: guided, the plan's end closes
    on the nearest localising node; unguided, the cloud-blurred field is flat and the plan stays put."""
    policy, target = hills_policy(2500.0, 3000.0, seek_set=True)
    if not guided:
        monkeypatch.setattr(policy, "guide", lambda *args: (0.0, 0.0, 0.0, 0.0))
    posterior = cloud(np.concatenate([target + [0.0, 100.0, 0.0], np.zeros(3)]), [60.0, 60.0, 1.0, 0.1, 0.1, 0.1])
    v = relocalising_verdict(posterior, policy)
    node = policy.seek_set.guide_ne(posterior.mean)
    assert node is not None
    result = policy.step(posterior, v)
    assert result.success, result.status
    closing = np.hypot(*(posterior.mean[:2] - node)) - np.hypot(*(plan_positions(policy, posterior.mean)[-1] - node))
    if guided:
        assert closing > 300.0
    else:
        assert abs(closing) < 100.0


@pytest.mark.parametrize("held", [True, False])
def test_a_plan_pulled_beyond_the_seek_set_stops_at_its_edge(held, monkeypatch):
    """A guide 1 km beyond the edge of a 1.5 km seek set, the vehicle 1.4 km east of the target: held in
    the set, the plan's mean path ends within half a stage of the edge (the constraint's margin); without the constraint
    the same plan flies past it."""
    policy, target = hills_policy(6000.0, 1500.0, seek_set=False)
    monkeypatch.setattr(policy, "guide", lambda *args: (5000.0, 7500.0, 1.0, 0.0))
    if not held:
        monkeypatch.setattr(policy, "plan_seek_radius_m", lambda *args: NO_SEEK_SET_M)
    posterior = cloud(np.concatenate([target + [0.0, 1400.0, 0.0], [0.0, 2.0, 0.0]]), [60.0, 60.0, 1.0, 0.1, 0.1, 0.1])
    v = relocalising_verdict(posterior, policy)
    assert v.relocalising and not policy.drift_active(posterior.mean, v)
    result = policy.step(posterior, v)
    assert result.success, result.status
    reach = np.hypot(*(plan_positions(policy, posterior.mean) - target[:2]).T).max()
    if held:
        # The constraint holds the scenarios' mean; the noise-free path differs by their sample mean (~10 m).
        assert reach <= 1500.0 + 0.6 * policy.stage_m
    else:
        assert reach > 1500.0 + 2.0 * policy.stage_m


def test_a_plan_pinned_to_the_edge_grows_the_seek_set_up_to_its_cap(monkeypatch):
    """The plan of the test above, held on the edge step after step: after SEEK_PINNED_STEPS steps the
    set grows by half the plan's reach, and never past ``seek_radius_max_m``."""
    from dualnav.companion.mpc_fisher import SEEK_PINNED_STEPS

    policy, target = hills_policy(6000.0, 1500.0, seek_set=False)
    policy.seek_radius_max_m = 1700.0
    monkeypatch.setattr(policy, "guide", lambda *args: (5000.0, 7500.0, 1.0, 0.0))
    posterior = cloud(np.concatenate([target + [0.0, 1400.0, 0.0], [0.0, 2.0, 0.0]]), [60.0, 60.0, 1.0, 0.1, 0.1, 0.1])
    v = relocalising_verdict(posterior, policy)
    for _ in range(SEEK_PINNED_STEPS - 1):
        policy.step(posterior, v)
    assert policy.seek_radius_now_m == 1500.0
    policy.step(posterior, v)
    assert policy.seek_radius_now_m == 1700.0  # 1500 + 0.5 x 8 x 100 = 1900, capped
    for _ in range(SEEK_PINNED_STEPS):
        policy.step(posterior, v)
    assert policy.seek_radius_now_m == 1700.0


def test_a_mission_builds_fisher_drift_with_its_seek_set_and_the_gate_with_its_margin():
    from dualnav.companion.policy import make_policy
    from dualnav.companion.service import build_feedback, build_localisation_gate
    from dualnav.missions import load_mission, with_settings
    from dualnav.terrain import load_map

    mission = load_mission("detour")
    terrain = load_map(mission.resolve_map_path())
    policy = make_policy("fisher-drift", mission, build_feedback(mission), terrain)
    assert policy.seek_set is not None and np.isfinite(policy.seek_set.localising_distance_m)
    assert policy.seek_radius_m == max(2000.0, policy.seek_set.localising_distance_m + 3 * policy.stage_m)
    assert policy.seek_radius_max_m == 8000.0
    gate = build_localisation_gate(mission, policy.seek_radius_m)
    assert gate.growth_m2_s == 8.0 and gate.margin_within_s == pytest.approx(2000.0 * 0.1 / 2.0 + 10.0)
    fixed = with_settings(mission, ["policy.fisher-drift.seek_radius_max_m=0", "target.return_margin=false"])
    assert make_policy("fisher-drift", fixed, build_feedback(fixed), terrain).seek_set is None
    assert build_localisation_gate(fixed).growth_m2_s == 0.0
