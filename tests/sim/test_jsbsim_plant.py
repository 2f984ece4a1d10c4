"""The JSBSim truth plant against the exact discrete plant model (docs/design.md, 'Plant')."""

import math

import jsbsim
import numpy as np
import pytest

from dualnav.sim.jsbsim_plant import JSBSIM_ROOT, JSBSimPlant, PlantError, _silence_jsbsim

C = 0.1  # damping (1/s), the mission default
STEP_S = 0.1  # plant.step duration used by the sim
ORIGINS = [(45.0, 7.0, 500.0), (-33.9, 151.2, 20.0), (0.5, -120.0, 1500.0), (68.0, 20.0, 300.0)]


def discrete_model(c: float, interval: float) -> tuple[np.ndarray, np.ndarray]:
    """``A`` (6, 6) and ``B`` (6, 3) of ``x+ = A x + B u``: ``a = exp(-cΔ)``, ``d_u = (1-a)/c``."""
    identity = np.eye(3)
    if c == 0.0:
        a, d_u, e_u = 1.0, interval, interval**2 / 2
    else:
        a = math.exp(-c * interval)
        d_u = (1 - a) / c
        e_u = (interval - d_u) / c
    A = np.block([[identity, d_u * identity], [np.zeros((3, 3)), a * identity]])
    B = np.vstack([e_u * identity, d_u * identity])
    return A, B


def random_command(rng: np.random.Generator, u_max: float = 2.0) -> np.ndarray:
    direction = rng.normal(size=3)
    return direction / np.linalg.norm(direction) * rng.uniform(0.0, u_max)


def fly_against_model(plant: JSBSimPlant, commands: list[np.ndarray], hold_steps: int, c: float):
    """Hold each command for ``hold_steps`` steps; max |error| in position and velocity, last model state."""
    A, B = discrete_model(c, STEP_S)
    x_model = plant.state
    worst_p = worst_v = 0.0
    for u in commands:
        for _ in range(hold_steps):
            plant.step(u, STEP_S)
            x_model = A @ x_model + B @ u
            error = plant.state - x_model
            worst_p = max(worst_p, float(np.max(np.abs(error[:3]))))
            worst_v = max(worst_v, float(np.max(np.abs(error[3:]))))
    return worst_p, worst_v, x_model


@pytest.mark.parametrize("origin", ORIGINS)
def test_start_state_is_reproduced(origin):
    start = np.array([120.0, -340.0, -250.0, 4.0, -3.0, 0.5])
    plant = JSBSimPlant(*origin, start, C)
    np.testing.assert_allclose(plant.state, start, atol=1e-6)
    assert plant.time_s == 0.0


@pytest.mark.parametrize("origin", ORIGINS)
def test_varied_commands_follow_the_discrete_model(origin):
    # 120 s, u piecewise constant for 1 s, random 3-D directions, ||u|| <= 2 m/s², initial velocity.
    rng = np.random.default_rng(42)
    plant = JSBSimPlant(*origin, np.array([10.0, -20.0, -100.0, 3.0, -2.0, 1.0]), C)
    commands = [random_command(rng) for _ in range(120)]
    worst_p, worst_v, x_model = fly_against_model(plant, commands, hold_steps=10, c=C)
    assert plant.time_s == pytest.approx(120.0)
    assert np.ptp([x_model[2], -100.0]) > 1.0  # the flight did move vertically
    # The design asked for 0.5 m; measured about 1e-4 m (JSBSim's AB2 position lags at command jumps).
    assert worst_p < 0.01
    assert worst_v < 1e-6


def test_far_flight_at_20_m_s_follows_the_model():
    # 120 s at 20 m/s to 2.4 km from the origin, where curvature matters (a frozen local frame
    # would be 1.5 m off), with a slow vertical weave.
    plant = JSBSimPlant(45.0, 7.0, 500.0, np.array([0.0, 0.0, -300.0, 16.0, 12.0, 0.0]), C)
    cruise = C * np.array([16.0, 12.0, 0.0])  # balances the damping
    commands = [cruise + np.array([0.0, 0.0, 0.5 * math.sin(k / 8)]) for k in range(120)]
    worst_p, worst_v, x_model = fly_against_model(plant, commands, hold_steps=10, c=C)
    assert np.hypot(*plant.state[:2]) > 2350.0
    assert worst_p < 0.01
    assert worst_v < 1e-6


def test_hover_far_from_the_origin_stays_put():
    start = np.array([1700.0, -1700.0, -200.0, 0.0, 0.0, 0.0])
    plant = JSBSimPlant(45.0, 7.0, 500.0, start, C)
    for _ in range(600):
        plant.step(np.zeros(3), STEP_S)
    np.testing.assert_allclose(plant.state, start, atol=1e-6)


@pytest.mark.parametrize("dt_s", [0.005, 0.02])
def test_other_jsbsim_steps(dt_s):
    rng = np.random.default_rng(8)
    plant = JSBSimPlant(45.0, 7.0, 500.0, np.array([0.0, 0.0, -50.0, 1.0, 2.0, -1.0]), C, dt_s=dt_s)
    worst_p, worst_v, _ = fly_against_model(plant, [random_command(rng) for _ in range(20)], 10, C)
    assert worst_p < 0.01 and worst_v < 1e-6


def test_without_damping_it_is_a_double_integrator():
    rng = np.random.default_rng(9)
    plant = JSBSimPlant(45.0, 7.0, 500.0, np.array([0.0, 0.0, -50.0, 1.0, 2.0, -1.0]), 0.0)
    worst_p, worst_v, _ = fly_against_model(plant, [random_command(rng) for _ in range(30)], 10, 0.0)
    assert worst_p < 0.01 and worst_v < 1e-6


def test_mass_scales_the_forces_but_not_the_trajectory():
    start = np.array([0.0, 0.0, -100.0, 1.0, -1.0, 0.5])
    light = JSBSimPlant(45.0, 7.0, 500.0, start, C, mass_kg=2.0)
    heavy = JSBSimPlant(45.0, 7.0, 500.0, start, C, mass_kg=20.0)
    for plant in (light, heavy):
        plant.step(np.array([0.2, 0.1, -0.3]), 2.0)
    np.testing.assert_allclose(light.state, heavy.state, atol=1e-9)
    np.testing.assert_allclose(heavy.force_lbf, 10.0 * light.force_lbf, rtol=1e-9)


def test_hover_force_holds_the_weight():
    plant = JSBSimPlant(45.0, 7.0, 500.0, np.array([0.0, 0.0, -100.0, 0.0, 0.0, 0.0]), C, mass_kg=3.0)
    plant.step(np.zeros(3), STEP_S)
    # Central gravity GM/r² at 600 m above the sphere, upward force m g in lbf (4.4482216152605 N).
    gm, radius = 3.986004418e14, 6378137.0 + 600.0
    north, east, down = plant.force_lbf
    assert down == pytest.approx(-3.0 * gm / radius**2 / 4.4482216152605, rel=1e-4)
    assert abs(north) < 1e-9 and abs(east) < 1e-9


def test_constructor_prints_nothing(capfd):
    # Undo any silencing done earlier in this process, so the plant has to do it itself.
    jsbsim.FGJSBBase().debug_lvl = 1
    jsbsim.set_logger(jsbsim.DefaultLogger())
    try:
        raw = jsbsim.FGFDMExec(str(JSBSIM_ROOT))
        raw.load_model("pointmass")
        del raw
        banner = capfd.readouterr()
        assert "JSBSim" in banner.out  # the capture does see JSBSim's console output
        plant = JSBSimPlant(45.0, 7.0, 500.0, np.zeros(6), C)
        plant.step(np.zeros(3), STEP_S)
        captured = capfd.readouterr()
        assert captured.out == ""
        assert captured.err == ""
    finally:
        _silence_jsbsim()  # leave JSBSim as quiet as the plant found it


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"damping_c": -0.1}, "damping_c"),
        ({"dt_s": 0.0}, "dt_s"),
        ({"mass_kg": 0.0}, "mass_kg"),
        ({"origin_lat_deg": 89.5}, "origin_lat_deg"),
        ({"start_state_ned": np.zeros(5)}, "start_state_ned"),
        ({"origin_alt_m": float("nan")}, "origin_alt_m"),
    ],
)
def test_constructor_rejects_bad_values(kwargs, message):
    arguments = dict(
        origin_lat_deg=45.0, origin_lon_deg=7.0, origin_alt_m=500.0, start_state_ned=np.zeros(6), damping_c=C
    )
    arguments.update(kwargs)
    with pytest.raises(PlantError, match=message):
        JSBSimPlant(**arguments)


def test_step_rejects_bad_values():
    plant = JSBSimPlant(45.0, 7.0, 500.0, np.zeros(6), C)
    before = plant.state
    with pytest.raises(PlantError, match="duration_s"):
        plant.step(np.zeros(3), 0.015)
    with pytest.raises(PlantError, match="duration_s"):
        plant.step(np.zeros(3), 0.0)
    with pytest.raises(PlantError, match="u_ned"):
        plant.step(np.zeros(2), STEP_S)
    with pytest.raises(PlantError, match="u_ned"):
        plant.step(np.array([np.inf, 0.0, 0.0]), STEP_S)
    np.testing.assert_array_equal(plant.state, before)  # nothing ran
    assert plant.time_s == 0.0


def test_perturb_adds_the_increment_and_the_model_continues_from_there():
    """x <- x + delta at once; afterwards the trajectory is the discrete model from the new state."""
    start = np.array([300.0, -200.0, -600.0, 12.0, -4.0, 0.5])
    plant = JSBSimPlant(45.0, 6.0, 0.0, start, C)
    u = np.array([0.8, -1.1, 0.2])
    plant.step(u, 1.0)
    delta = np.array([0.7, -1.3, 0.4, 0.05, -0.08, 0.02])
    before = plant.state
    t_before = plant.time_s
    plant.perturb(delta)
    np.testing.assert_allclose(plant.state, before + delta, atol=1e-6)
    assert plant.time_s == t_before
    A, B = discrete_model(C, 1.0)
    expected = before + delta
    for _ in range(20):
        expected = A @ expected + B @ u
        plant.step(u, 1.0)
    np.testing.assert_allclose(plant.state[:3], expected[:3], atol=0.01)
    np.testing.assert_allclose(plant.state[3:], expected[3:], atol=1e-6)
