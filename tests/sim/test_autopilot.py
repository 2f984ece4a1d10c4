"""Autopilot: clamping, entering OFFBOARD the PX4 way, commanded modes, the failsafes and their recovery."""

import numpy as np
import pytest

from dualnav.sim.autopilot import (COMPANION_LOST, HOLD, LAND, OFFBOARD, RETURN, SETPOINT_LOSS, Autopilot,
                                    brake_command, clamp_norm)


def engage(ap, t, u=(0.0, 0.0, 0.0)):
    """The companion's way in: a setpoint, then the OFFBOARD request."""
    ap.accept_setpoint(t, np.array(u, dtype=float))
    assert ap.request_mode(t, OFFBOARD).accepted


def test_clamp_norm():
    np.testing.assert_allclose(clamp_norm([3.0, 4.0, 0.0], 2.0), [1.2, 1.6, 0.0])
    np.testing.assert_allclose(clamp_norm([0.3, 0.4, 0.0], 2.0), [0.3, 0.4, 0.0])


def test_setpoint_in_force_is_clamped():
    ap = Autopilot(u_max=2.0)
    engage(ap, 0.0, [10.0, 0.0, 0.0])
    u, events = ap.command(0.0, np.zeros(6))
    np.testing.assert_allclose(u, [2.0, 0.0, 0.0])
    assert events == []


def test_failsafe_after_timeout_then_resume():
    ap = Autopilot(u_max=2.0, setpoint_timeout_s=1.0)
    state = np.array([0, 0, -500, 10.0, 0, 0])
    engage(ap, 5.0, [1.0, 0, 0])
    u, events = ap.command(6.0, state)           # exactly 1.0 s old: still valid
    assert not ap.failsafe and events == []
    u, events = ap.command(6.1, state)            # older than 1.0 s: failsafe, brake
    assert ap.failsafe and [e.kind for e in events] == ["failsafe"]
    np.testing.assert_allclose(u, brake_command(state[3:], 2.0))
    assert u[0] < 0
    u, events = ap.command(6.2, state)
    assert events == [] and ap.failsafe_count == 1
    ap.accept_setpoint(7.0, np.array([0.5, 0, 0]))
    u, events = ap.command(7.0, state)
    assert not ap.failsafe and [e.kind for e in events] == ["resumed"]
    np.testing.assert_allclose(u, [0.5, 0, 0])


def test_brake_then_hold_stops_the_vehicle():
    """Integrated with the damped plant, the failsafe brings the vehicle to rest near where it slowed."""
    ap = Autopilot(u_max=2.0, setpoint_timeout_s=1.0)
    engage(ap, 0.0)
    x = np.array([0.0, 0.0, -500.0, 15.0, -5.0, 1.0])
    dt, c = 0.1, 0.1
    positions = []
    for k in range(1, 3000):
        u, _ = ap.command(k * dt, x)
        x[3:] += dt * (u - c * x[3:])
        x[:3] += dt * x[3:]
        positions.append(x[:3].copy())
    assert ap.failsafe
    assert np.linalg.norm(x[3:]) < 0.05
    assert np.linalg.norm(positions[-1] - positions[-200]) < 1.0


def _fly(ap, x, seconds, dt=0.1, c=0.1, heartbeat_until=None, setpoint_until=None, setpoint=(0.0, 0.0, 0.0),
         t0=0.0):
    """Integrate the damped plant under the autopilot; heartbeats and setpoints arrive every 0.1 s until the
    given times. Returns (x, events)."""
    events = []
    for k in range(int(round(seconds / dt))):
        t = t0 + k * dt
        if heartbeat_until is not None and t <= heartbeat_until:
            ap.note_heartbeat(t)
        if setpoint_until is not None and t <= setpoint_until:
            first = ap.setpoint_time_s is None
            ap.accept_setpoint(t, np.array(setpoint))
            if first:  # the companion's first setpoint comes with its OFFBOARD request
                assert ap.request_mode(t, OFFBOARD).accepted
        u, ev = ap.command(t, x)
        events += ev
        x[3:] += dt * (u - c * x[3:])
        x[:3] += dt * x[3:]
    return x, events


def test_heartbeat_loss_holds_then_lands():
    ap = Autopilot(u_max=2.0, heartbeat_timeout_s=5.0, land_after_s=20.0, land_speed_m_s=1.0, damping_c=0.1)
    x = np.array([0.0, 0.0, -500.0, 5.0, 0.0, 0.0])
    x, events = _fly(ap, x, 10.0, heartbeat_until=2.0, setpoint_until=2.0, setpoint=(1.0, 0, 0))
    kinds = [(round(e.time_s, 1), e.mode) for e in events]
    assert kinds[0] == (3.1, SETPOINT_LOSS)  # 1.0 s after the last setpoint at 2.0 s (plus one frame)
    assert kinds[1] == (7.1, COMPANION_LOST)  # 5.0 s after the last heartbeat
    x, events = _fly(ap, x, 40.0, t0=10.0)
    assert [(round(e.time_s, 1), e.mode) for e in events] == [(27.1, LAND)]  # 20 s after the loss
    assert ap.mode == LAND and ap.failsafe_count == 1
    assert x[5] == pytest.approx(1.0, abs=0.05)  # descending at v_land
    assert np.linalg.norm(x[3:5]) < 0.1  # horizontally held


def test_recovery_when_the_link_returns_and_latched_without_it():
    ap = Autopilot(u_max=2.0, heartbeat_timeout_s=5.0, land_after_s=60.0, recovery=True)
    x = np.array([0.0, 0.0, -500.0, 0.0, 0.0, 0.0])
    _fly(ap, x, 10.0, heartbeat_until=1.0, setpoint_until=1.0)
    assert ap.failsafe
    _, events = _fly(ap, x, 1.0, heartbeat_until=99.0, setpoint_until=99.0, t0=10.0)
    assert not ap.failsafe and [e.kind for e in events] == ["resumed"]

    latched = Autopilot(u_max=2.0, heartbeat_timeout_s=5.0, land_after_s=60.0, recovery=False)
    _fly(latched, x, 10.0, heartbeat_until=1.0, setpoint_until=1.0)
    _fly(latched, x, 5.0, heartbeat_until=99.0, setpoint_until=99.0, t0=10.0)
    assert latched.failsafe


def test_no_landing_when_the_mission_says_hold():
    ap = Autopilot(u_max=2.0, heartbeat_timeout_s=5.0, land_on_companion_loss=False, land_after_s=1.0)
    x = np.array([0.0, 0.0, -500.0, 0.0, 0.0, 0.0])
    _fly(ap, x, 60.0, heartbeat_until=1.0, setpoint_until=1.0)
    assert ap.mode == COMPANION_LOST


def test_starts_in_hold_and_offboard_needs_a_fresh_stream():
    ap = Autopilot(u_max=2.0, setpoint_timeout_s=1.0)
    x = np.array([0.0, 0.0, -500.0, 4.0, 0.0, 0.0])
    assert ap.mode == HOLD and not ap.failsafe
    refused = ap.request_mode(0.0, OFFBOARD)
    assert not refused.accepted and "stream" in refused.problem and ap.mode == HOLD
    ap.accept_setpoint(1.0, np.array([1.0, 0.0, 0.0]))
    u, events = ap.command(1.0, x)
    np.testing.assert_allclose(u, brake_command(x[3:], 2.0))  # a setpoint outside OFFBOARD is not flown
    assert not ap.request_mode(2.5, OFFBOARD).accepted  # 1.5 s old: the stream is not fresh
    ap.accept_setpoint(3.0, np.array([1.0, 0.0, 0.0]))
    assert ap.request_mode(3.0, OFFBOARD).accepted and ap.mode == OFFBOARD
    u, events = ap.command(3.0, x)
    np.testing.assert_allclose(u, [1.0, 0.0, 0.0])
    assert events == [] and ap.failsafe_count == 0


def test_a_ground_stations_hold_is_not_left_on_the_companions_account():
    """HOLD taken mid-flight: setpoints keep coming but are not flown, their loss is no failsafe, and only an
    OFFBOARD request gives the companion control back."""
    ap = Autopilot(u_max=2.0, setpoint_timeout_s=1.0, heartbeat_timeout_s=5.0)
    x = np.array([0.0, 0.0, -500.0, 5.0, 0.0, 0.0])
    x, _ = _fly(ap, x, 5.0, heartbeat_until=99.0, setpoint_until=99.0, setpoint=(1.0, 0, 0))
    assert ap.mode == OFFBOARD
    assert ap.request_mode(5.0, HOLD).accepted and ap.mode == HOLD
    x, events = _fly(ap, x, 30.0, heartbeat_until=99.0, setpoint_until=99.0, setpoint=(1.0, 0, 0), t0=5.0)
    assert ap.mode == HOLD and events == [] and np.linalg.norm(x[3:]) < 0.3  # braked, holding
    x, events = _fly(ap, x, 30.0, t0=35.0)  # the companion falls silent: no failsafe outside OFFBOARD
    assert ap.mode == HOLD and events == [] and ap.failsafe_count == 0
    ap.accept_setpoint(65.0, np.array([1.0, 0, 0]))
    ap.note_heartbeat(65.0)
    assert ap.request_mode(65.0, OFFBOARD).accepted
    u, _ = ap.command(65.0, x)
    np.testing.assert_allclose(u, [1.0, 0, 0])


def test_return_flies_home_on_the_estimate_and_lands():
    ap = Autopilot(u_max=2.0, damping_c=0.1, cruise_speed_m_s=10.0, acceptance_radius_m=10.0, land_speed_m_s=2.0)
    ap.set_home(np.array([0.0, 0.0, -400.0]))
    x = np.array([1500.0, -800.0, -450.0, 0.0, 8.0, 0.0])
    refused = ap.request_mode(0.0, RETURN)
    assert not refused.accepted and "estimate" in refused.problem
    bias = np.array([30.0, -20.0, 0.0])  # the companion's fix is 36 m off: the vehicle flies on it
    events, dt = [], 0.1
    for k in range(6000):
        t = k * dt
        if k % 10 == 0:
            ap.note_estimate(t, x[:3] + bias)
        if k == 0:
            assert ap.request_mode(t, RETURN).accepted
        u, ev = ap.command(t, x)
        events += ev
        assert np.linalg.norm(u) <= 2.0 + 1e-9
        x[3:] += dt * (u - 0.1 * x[3:])
        x[:3] += dt * x[3:]
        if ap.mode == LAND and x[2] > -420.0:
            break
    assert [(e.kind, e.mode) for e in events] == [("mode", LAND)]
    assert np.linalg.norm(x[:2] + bias[:2]) < 12.0  # home as the estimate has it
    assert x[2] < -440.0 + 30.0  # returned at the higher altitude (-450 m), then descended
    assert x[5] > 0.5 and not ap.failsafe


def test_return_without_estimate_lands_and_the_companion_cannot_take_it_back():
    ap = Autopilot(u_max=2.0, estimate_stale_s=5.0, recovery=True)
    ap.set_home(np.zeros(3))
    x = np.array([500.0, 0.0, -400.0, 0.0, 0.0, 0.0])
    ap.note_estimate(0.0, x[:3])
    assert ap.request_mode(0.0, RETURN).accepted
    _, events = _fly(ap, x, 8.0, heartbeat_until=99.0)
    assert [(round(e.time_s, 1), e.mode) for e in events] == [(5.1, LAND)] and ap.failsafe
    ap.accept_setpoint(9.0, np.zeros(3))  # a fresh stream does not recover a failsafe it did not cause
    ap.command(9.0, x)
    assert ap.mode == LAND


def test_offboard_refused_in_a_final_failsafe():
    ap = Autopilot(u_max=2.0, setpoint_timeout_s=1.0, recovery=False)
    x = np.zeros(6)
    _fly(ap, x, 5.0, heartbeat_until=99.0, setpoint_until=1.0)
    assert ap.mode == SETPOINT_LOSS
    ap.accept_setpoint(5.0, np.zeros(3))
    refused = ap.request_mode(5.0, OFFBOARD)
    assert not refused.accepted and "final" in refused.problem
    assert ap.request_mode(5.0, HOLD).accepted and not ap.failsafe  # a ground station may still act
