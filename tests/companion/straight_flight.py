"""A filter flown straight over a map's centre on noise-free readings (shared by the kernel tests)."""

import numpy as np

from dualnav.companion.plant_model import PlantModel

#: The prior's standard deviations: 300 m horizontal, 20 m down, 1 m/s.
PRIOR_STD = [300.0, 300.0, 20.0, 1.0, 1.0, 1.0]


def centre_truth(terrain) -> np.ndarray:
    """The true start: the map's centre, 500 m above the terrain, 5 m/s north and east."""
    n0, n1, e0, e1 = terrain.extent
    centre = (0.5 * (n0 + n1), 0.5 * (e0 + e1))
    return np.array([*centre, -float(terrain.elevation(*centre)) - 500.0, 5.0, 5.0, 0.0])


def fly_straight(pf, terrain, truth: np.ndarray, steps: int):
    """``steps`` 0.1 s cycles of an exact altimeter and velocity reading (covariance 0.01 I) along the truth's
    mean motion; returns the last posterior and the true state."""
    model = PlantModel()
    state = truth.copy()
    posterior = None
    for k in range(1, steps + 1):
        state = model.predict_mean(state, np.zeros(3), 0.1)
        reading = -state[2] - float(terrain.elevation(state[0], state[1]))
        pf.update_altitude(0.1 * k, reading, np.zeros(3))
        posterior = pf.update_velocity(0.1 * k, state[3:], 0.01 * np.eye(3), np.zeros(3))
    return posterior, state
