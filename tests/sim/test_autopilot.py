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
