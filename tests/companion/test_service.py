"""The companion service's message handling, with a fake link (no sockets) and real pymavlink messages."""

import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from dualnav.companion.service import CompanionService
from dualnav.missions import load_mission
from dualnav.terrain import load_map


class FakeLink:
    """Records what the service sends; messages are real pymavlink objects from the vehicle's ids."""

    def __init__(self):
        self.sent = []
        self.vehicle_ids = (1, 1)

    def from_vehicle(self, msg):
        return (msg.get_srcSystem(), msg.get_srcComponent()) == self.vehicle_ids

    def __getattr__(self, name):
        if name.startswith("send_"):
            return lambda *args, **kw: self.sent.append((name, args))
        raise AttributeError(name)


VEHICLE = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
STRANGER = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)


def decoded(mav, msg):
    """Encode with ``mav`` and decode again, as the link would deliver it."""
    buf = msg.pack(mav)
    return mavlink.MAVLink(None).parse_buffer(buf)[0]


def altitude(t_s, clearance, mav=VEHICLE):
    return decoded(mav, mav.altitude_encode(int(t_s * 1e6), 0, 0, 0, 0, 0, clearance))


def velocity(t_s, v, cov=(0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01)):
    return decoded(VEHICLE, VEHICLE.vision_speed_estimate_encode(int(t_s * 1e6), *v, list(cov)))


def with_empty_mission(service):
    """The vehicle's answer to the companion's mission download: no items (the companion may then decide)."""
    service.vehicle_mission.start(0.0)
    service.handle(decoded(VEHICLE, VEHICLE.mission_count_encode(1, 191, 0, 0)))
    assert service.mission_ready
    return service


@pytest.fixture
def service():
    mission = load_mission("jacksboro").with_overrides(filter__n_particles=500, filter__n_particles_acquisition=500)
    return with_empty_mission(CompanionService(mission, load_map("jacksboro"), FakeLink()))


def test_no_decision_before_the_vehicles_mission_is_known():
    mission = load_mission("jacksboro").with_overrides(filter__n_particles=500, filter__n_particles_acquisition=500)
    waiting = CompanionService(mission, load_map("jacksboro"), FakeLink())
    waiting.vehicle_mission.start(0.0)
    waiting.handle(altitude(0.0, 400.0))
    waiting.handle(velocity(0.0, (0.0, 0.0, 0.0)))
    waiting._after_measurements()
    assert not [name for name, _ in waiting.link.sent if name == "send_setpoint"] and not waiting.mission_ready
    waiting.handle(decoded(VEHICLE, VEHICLE.mission_count_encode(1, 191, 0, 0)))
    waiting._after_measurements()
    assert [name for name, _ in waiting.link.sent].count("send_setpoint") == 1


def test_stopped_during_the_mission_download_it_returns_quietly():
    """A signal (stop()) before the vehicle answered the download: download_mission returns, the copy still
    unknown (it used to log len(copy.items) of None, a TypeError)."""
    mission = load_mission("jacksboro").with_overrides(filter__n_particles=500, filter__n_particles_acquisition=500)
    service = CompanionService(mission, load_map("jacksboro"), FakeLink())
    service.link.wait = lambda timeout_s: service.stop()
    service.link.drain = lambda: []
    service.download_mission()
    assert not service.vehicle_mission.known and "send_heartbeat" in [name for name, _ in service.link.sent]


def test_a_mission_item_becomes_the_target_and_the_leg_is_published():
    from dualnav.link.mission_items import MissionItem

    mission = load_mission("jacksboro").with_overrides(filter__n_particles=500, filter__n_particles_acquisition=500)
    service = CompanionService(mission, load_map("jacksboro"), FakeLink())
    service.vehicle_mission.start(0.0)
    item = MissionItem.at_ned(0, mavlink.MAV_CMD_NAV_WAYPOINT, (2500.0, 1500.0, -800.0), service.origin)
    service.handle(decoded(VEHICLE, VEHICLE.mission_count_encode(1, 191, 1, 0)))
    service.handle(decoded(VEHICLE, item.encode_int(VEHICLE, (1, 191))))
    assert not service.mission_ready  # the item is in, the vehicle's current item not yet
    service.handle(decoded(VEHICLE, VEHICLE.mission_current_encode(0, 1, 0, 0)))
    assert service.mission_ready
    service.handle(altitude(0.0, 400.0))
    service.handle(velocity(0.0, (0.0, 0.0, 0.0)))
    service._after_measurements()
    np.testing.assert_allclose(service.feedback.target, [2500.0, 1500.0, -800.0], atol=0.05)
    named = [args for name, args in service.link.sent if name == "send_named_float"]
    assert [a[1:] for a in named[:1]] == [("leg", 0.0)]
    assert any("mission leg: item 0" in args[0] for name, args in service.link.sent if name == "send_statustext")
    assert ("send_mission", ("mission_ack", ())) in service.link.sent


def test_new_readings_update_the_filter_and_answer(service):
    assert service.handle(altitude(0.0, 400.0)) is True
    assert service.handle(velocity(0.0, (0.0, 0.0, 0.0))) is False  # same time stamp: no new time
    service._after_measurements()
    kinds = [name for name, _ in service.link.sent]
    assert kinds.count("send_setpoint") == 1 and "send_odometry" in kinds
    stamp, u = service.link.sent[[n for n, _ in service.link.sent].index("send_setpoint")][1]
    assert stamp == 0 and np.all(np.isfinite(u)) and np.linalg.norm(u) <= 2.0 + 1e-9
    assert service.estimator.counts.altimeter_updates == 1 and service.estimator.counts.velocity_updates == 1


def test_stale_duplicate_and_foreign_readings_are_ignored(service):
    service.handle(altitude(1.0, 400.0))
    service.handle(velocity(1.0, (0.0, 0.0, 0.0)))
    assert service.handle(altitude(1.0, 400.0)) is False  # duplicate
    assert service.handle(altitude(0.5, 400.0)) is False  # older than the last
    assert service.handle(velocity(0.9, (0.0, 0.0, 0.0))) is False
    assert service.estimator.counts.stale_measurements == 3
    assert service.handle(altitude(2.0, 400.0, mav=STRANGER)) is False  # not the vehicle
    assert service.estimator.counts.altimeter_updates == 1


def test_no_measurement_only_predicts(service):
    service.handle(altitude(0.0, 400.0))
    assert service.handle(altitude(0.5, -1.0)) is True
    assert service.estimator.counts.no_measurement == 1 and service.estimator.filter.time_s == pytest.approx(0.5)


def test_bad_velocity_covariance_falls_back_to_the_mission_sigma(service):
    assert service.handle(velocity(0.0, (1.0, 0.0, 0.0), cov=(1, 5, 0, 0, 1, 0, 0, 0, 1))) is True
    assert service.handle(velocity(0.1, (1.0, 0.0, 0.0), cov=(float("nan"),) * 9)) is True
    assert service.estimator.counts.velocity_updates == 2
    # After a good covariance (kept so that the next equal one is not checked again), a bad one still falls back.
    good, sent = (0.04, 0, 0, 0, 0.04, 0, 0, 0, 0.04), float(np.float32(0.04))  # MAVLink's float32
    sigma2 = service.mission.sensors.velocity_sigma_m_s ** 2
    singular, not_definite = (0.04,) * 9, (-0.04, 0, 0, 0, 0.04, 0, 0, 0, 0.04)
    for k, (cov, used) in enumerate([(good, sent), (singular, sigma2), (good, sent), (not_definite, sigma2)]):
        assert service.handle(velocity(0.2 + 0.1 * k, (1.0, 0.0, 0.0), cov=cov)) is True
        np.testing.assert_array_equal(service.estimator.filter._velocity_noise[0], used * np.eye(3))


def test_non_finite_policy_output_falls_back_to_alpha(service):
    class Broken:
        name = "broken"

        def step(self, posterior, localisation=None):
            from dualnav.companion.policy_result import PolicyResult

            return PolicyResult(u_ned=np.array([np.nan, 0.0, 0.0]), mode="mpc")

    service.policy = Broken()
    service.handle(altitude(0.0, 400.0))
    service.handle(velocity(0.0, (0.0, 0.0, 0.0)))
    service._after_measurements()
    assert service.guard.fallbacks == 1
    np.testing.assert_allclose(service.u_cmd, service.feedback.control(service.posterior.mean), rtol=2e-6)


def test_control_waits_for_every_reading_of_the_tick(service):
    """A tick's decision is taken only once both sensors' readings of that tick are in."""
    service.handle(altitude(0.0, 400.0))
    service._after_measurements()
    assert service.stats.control_steps == 0 and not service.link.sent
    service.handle(velocity(0.0, (0.0, 0.0, 0.0)))
    service._after_measurements()
    assert service.stats.control_steps == 1


def test_control_goes_ahead_when_a_reading_is_lost(service):
    service.ticker.wait_s = 0.0
    service.handle(altitude(0.0, 400.0))
    service._after_measurements()
    assert service.stats.control_steps == 1


def test_a_reading_the_filter_refuses_does_not_stop_the_service(service):
    # Nearly symmetric covariance (1e-13 off): symmetrised and accepted.
    assert service.handle(velocity(0.0, (0.0, 0.0, 0.0), cov=(0.01, 1e-13, 0, 0, 0.01, 0, 0, 0, 0.01))) is True
    # Non-finite velocity: counted as no measurement, not raised.
    assert service.handle(velocity(0.1, (float("nan"), 0.0, 0.0))) is False
    assert service.estimator.counts.velocity_updates == 1


def _tick(service, t_s, clearance, v=(0.0, 0.0, 0.0)):
    service.handle(altitude(t_s, clearance))
    service.handle(velocity(t_s, v))
    service._after_measurements()


def test_telemetry_loss_is_warned_once_and_its_return_announced(service, monkeypatch):
    clock = [1000.0]
    monkeypatch.setattr("dualnav.companion.service.time.monotonic", lambda: clock[0])
    _tick(service, 0.0, 400.0)
    service._watch_telemetry(clock[0] + 1.0)
    assert not [a for n, a in service.link.sent if n == "send_statustext"]
    service._watch_telemetry(clock[0] + 2.5)  # over link.telemetry_timeout_s = 2 s
    service._watch_telemetry(clock[0] + 3.0)  # once, not at every turn
    texts = [a[0] for n, a in service.link.sent if n == "send_statustext"]
    assert len(texts) == 1 and texts[0].startswith("no telemetry for 2.5 s") and service.stats.telemetry_losses == 1
    clock[0] += 6.0
    _tick(service, 0.1, 400.0)  # the filter predicts through the gap from the timestamps
    texts = [a[0] for n, a in service.link.sent if n == "send_statustext"]
    assert texts[-1] == "telemetry back after 6.0 s"


@pytest.mark.parametrize("budget", ["wall", "iterations"])
def test_a_solve_over_its_deadline_applies_alpha_only_on_a_wall_clock_budget(budget):
    """Real time (``wall``): a late solve applies alpha and is counted with its cause; lockstep
    (``iterations``, the default there): wall time never changes the control, so load cannot either."""
    from dualnav.companion.policy_result import PolicyResult

    mission = load_mission("jacksboro").with_overrides(filter__n_particles=500, policy__solve_budget=budget)
    service = with_empty_mission(CompanionService(mission, load_map("jacksboro"), FakeLink()))

    class Slow:
        name = "slow"

        def step(self, posterior, localisation=None):
            return PolicyResult(u_ned=np.array([1.0, 1.0, 0.0]), mode="mpc", solve_time_s=0.7)

    service.policy = Slow()
    _tick(service, 0.0, 400.0)
    named = [a for n, a in service.link.sent if n == "send_named_float"]
    if budget == "wall":
        assert service.guard.deadline_misses == 1 and service.guard.fallbacks == 1
        assert service.guard.causes == {"deadline": 1}
        assert any(a[1] == "fb_cause" and a[2] == 2.0 for a in named)
        np.testing.assert_allclose(service.u_cmd, service.feedback.control(service.posterior.mean), rtol=2e-6)
    else:
        assert service.guard.deadline_misses == 0 and service.guard.fallbacks == 0
        assert not any(a[1] == "fb_cause" for a in named)
        np.testing.assert_allclose(service.u_cmd, [1.0, 1.0, 0.0], rtol=1e-6)


def test_lockstep_defaults_to_an_iteration_budget_and_real_time_to_the_wall_clock():
    mission = load_mission("jacksboro")
    assert mission.policy.solve_budget == "auto"
    assert mission.policy.resolved_solve_budget("lockstep") == "iterations"
    assert mission.policy.resolved_solve_budget("realtime") == "wall"
    assert mission.with_overrides(policy__solve_budget="wall").policy.resolved_solve_budget("lockstep") == "wall"


def test_a_lost_filter_is_reinitialised_and_reported(service):
    """Readings 300 m off every particle: the updates are skipped (degenerate) until the monitor redraws the cloud."""
    for k in range(0, 11):
        _tick(service, k * 0.1, 400.0)
    assert service.estimator.counts.filter_resets == 0
    for k in range(11, 60):  # 4.9 s of impossible readings
        _tick(service, k * 0.1, 5000.0)
    assert service.estimator.counts.filter_resets >= 1
    texts = [a[0] for n, a in service.link.sent if n == "send_statustext"]
    assert any(t.startswith("filter lost (") for t in texts)
    assert service.estimator.filter.n_degenerate_updates >= 30


def test_checkpoint_then_resume_bridges_the_gap(tmp_path):
    mission = load_mission("jacksboro").with_overrides(filter__n_particles=500, filter__n_particles_acquisition=500)
    terrain = load_map("jacksboro")
    first = with_empty_mission(CompanionService(mission, terrain, FakeLink(), log_dir=tmp_path))
    for k in range(0, 21):
        _tick(first, k * 0.1, 400.0, v=(2.0, 0.0, 0.0))
    assert (tmp_path / "checkpoint.npz").exists()
    mean_before = first.posterior.mean.copy()
    again = with_empty_mission(CompanionService(mission, terrain, FakeLink(), log_dir=tmp_path, resume=True))
    assert again.handle(altitude(5.0, 400.0)) is False  # waits for a velocity reading
    assert again.estimator.counts.skipped_while_resuming == 1
    assert again.handle(velocity(5.0, (2.0, 0.0, 0.0))) is True
    assert again.resumed_from == "checkpoint"
    # 3 s after the checkpoint (t = 2.0 s) at 2 m/s north: about 6 m further north.
    assert again.estimator.filter.time_s == pytest.approx(5.0)
    assert again.posterior.mean[0] - mean_before[0] == pytest.approx(6.0, abs=2.0)
    assert abs(again.posterior.mean[1] - mean_before[1]) < 2.0


def test_resume_without_a_checkpoint_widens_the_prior(tmp_path):
    mission = load_mission("jacksboro").with_overrides(filter__n_particles=500, filter__n_particles_acquisition=500)
    service = with_empty_mission(CompanionService(mission, load_map("jacksboro"), FakeLink(), log_dir=tmp_path,
                                                  resume=True))
    assert service.handle(velocity(100.0, (1.0, 0.0, 0.0))) is True
    assert service.resumed_from == "widened prior"
    std = np.sqrt(np.diag(service.posterior.cov))
    assert std[0] > 0.5 * 0.5 * 20.0 * 100.0  # the prior widened by v_max t / 2 = 1000 m


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_every_control_period_publishes_its_cpu_share_and_real_time_warns_over_the_budget(mode):
    """cpu_pct from the second tick on; in real time a share over companion.cpu_budget_pct gives one STATUSTEXT
    per excursion (a budget of 1e-9 % is exceeded by any period that did any work); lockstep never warns."""
    mission = load_mission("jacksboro").with_overrides(filter__n_particles=500, filter__n_particles_acquisition=500,
                                                       sim__mode=mode, companion__cpu_budget_pct=1e-9)
    service = with_empty_mission(CompanionService(mission, load_map("jacksboro"), FakeLink()))
    for k in range(0, 31):
        _tick(service, k * 0.1, 400.0)
    shares = [a[2] for n, a in service.link.sent if n == "send_named_float" and a[1] == "cpu_pct"]
    assert len(shares) == 3 and all(s > 0 for s in shares)  # ticks at 0, 1, 2, 3 s: a share at each after the first
    warned = [a[0] for n, a in service.link.sent if n == "send_statustext" and a[0].startswith("companion CPU")]
    assert warned == ([f"companion CPU {shares[0]:.0f}% > budget 0%"] if mode == "realtime" else [])
    assert service.cpu_budget.excursions == (1 if mode == "realtime" else 0)
