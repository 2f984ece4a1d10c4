"""Autopilot: clamping, the setpoint-loss failsafe and its recovery."""

import numpy as np
import pytest

from sim.autopilot import Autopilot, brake_command, clamp_norm


def test_clamp_norm():
    np.testing.assert_allclose(clamp_norm([3.0, 4.0, 0.0], 2.0), [1.2, 1.6, 0.0])
    np.testing.assert_allclose(clamp_norm([0.3, 0.4, 0.0], 2.0), [0.3, 0.4, 0.0])


def test_setpoint_in_force_is_clamped():
    ap = Autopilot(u_max=2.0)
    ap.accept_setpoint(0.0, np.array([10.0, 0.0, 0.0]))
    u, events = ap.command(0.0, np.zeros(6))
    np.testing.assert_allclose(u, [2.0, 0.0, 0.0])
    assert events == []


def test_failsafe_after_timeout_then_resume():
    ap = Autopilot(u_max=2.0, setpoint_timeout_s=1.0)
    state = np.array([0, 0, -500, 10.0, 0, 0])
    ap.accept_setpoint(5.0, np.array([1.0, 0, 0]))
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
    ap.accept_setpoint(0.0, np.zeros(3))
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
            ap.accept_setpoint(t, np.array(setpoint))
        u, ev = ap.command(t, x)
        events += ev
        x[3:] += dt * (u - c * x[3:])
        x[:3] += dt * x[3:]
    return x, events


def test_heartbeat_loss_holds_then_lands():
    from sim.autopilot import COMPANION_LOST, LAND, SETPOINT_LOSS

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
    from sim.autopilot import COMPANION_LOST

    ap = Autopilot(u_max=2.0, heartbeat_timeout_s=5.0, land_on_companion_loss=False, land_after_s=1.0)
    x = np.array([0.0, 0.0, -500.0, 0.0, 0.0, 0.0])
    _fly(ap, x, 60.0, heartbeat_until=1.0, setpoint_until=1.0)
    assert ap.mode == COMPANION_LOST
