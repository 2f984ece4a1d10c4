"""The plant model (docs/design.md, 'Plant'), discretised exactly for any interval.

State ``X = (n, e, d, vn, ve, vd)`` in the local NED frame (metres, m/s); control
``u = (an, ae, ad)`` in m/s², gravity already compensated. Per axis the continuous model is

.. math::

    \\dot p = v, \\qquad \\dot v = u - c\\,v + w(t),

a double integrator with linear damping ``c`` (1/s). Holding ``u`` constant over an interval
``dt`` (zero-order hold) and writing ``a = exp(-c dt)``, ``d_u = (1 - a)/c``:

.. math::

    v^+ = a\\,v + d_u\\,u, \\qquad p^+ = p + d_u\\,v + \\frac{dt - d_u}{c}\\,u,

so that ``X+ = A(dt) X + B(dt) u + xi`` with (``I`` the 3×3 identity)

.. math::

    A = \\begin{pmatrix} I & d_u I \\\\ 0 & a I \\end{pmatrix}, \\qquad
    B = \\begin{pmatrix} \\frac{dt - d_u}{c} I \\\\ d_u I \\end{pmatrix}.

As ``c -> 0`` these tend to the double integrator (``d_u -> dt``, ``(dt - d_u)/c -> dt²/2``);
both coefficients are evaluated through ``phi_1(x) = (1 - e^{-x})/x`` and
``phi_2(x) = (x - 1 + e^{-x})/x²`` with ``x = c dt``, by a Taylor series near ``x = 0``, so no
division by zero and no cancellation.

Process noise (the model's convention, docs/design.md, 'Plant'): ``sigma_p`` and ``sigma_v`` are the
standard deviations per control period ``Δ``; over an interval ``dt`` the variance grows linearly,
``Q(dt) = (dt/Δ) diag(sigma_p² I, sigma_v² I)``. The filter predicts over the actual interval
between two measurements, so a lost packet only means a longer prediction with a larger ``Q``.

The observation of the radar altimeter is ``y = -d - h_m(n, e)`` (height above the terrain,
:func:`height_above_terrain`); the velocity sensor observes ``(vn, ve, vd)``.

Usage::

    from dualnav.companion.plant_model import PlantModel
    model = PlantModel()                      # the mission defaults (docs/design.md, 'Defaults')
    A, B = model.transition(0.1)              # (6, 6), (6, 3)
    x_next = model.predict_mean(x, u, 0.1)    # x (6,) or (N, 6), u (3,)
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from dualnav.link.zero_order_hold import zoh_gains

__all__ = [
    "PlantModelError",
    "STATE_DIM",
    "CONTROL_DIM",
    "discretise",
    "kept_interval",
    "height_above_terrain",
    "PlantModel",
]

STATE_DIM = 6
CONTROL_DIM = 3

#: Decimals of a second (a nanosecond) to which :func:`kept_interval` rounds a prediction interval.
INTERVAL_DECIMALS = 9


def kept_interval(dt_s: float) -> float:
    """``dt_s`` rounded to the nanosecond: the interval a filter builds (and keeps, for the next call with the same
    rounded interval) its ``A(dt)``, ``B(dt)`` and noise factor for. Time stamps such as ``0.1 k`` are ``0.1`` apart
    only up to rounding, and with the exact interval as the key the kept terms missed on 57 % of a straight
    flight's cycles (measured); the rounding moves a particle by at most ``5e-10 s`` times its speed."""
    return round(dt_s, INTERVAL_DECIMALS)

class PlantModelError(ValueError):
    """A plant parameter or an interval that the model cannot use; the message names it."""


def discretise(damping_c: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``p' = v, v' = u - c v`` over ``dt_s``.

    ``v+ = a v + d_u u`` and ``p+ = p + d_u v + (dt - d_u)/c u`` with ``a = exp(-c dt)``,
    ``d_u = (1 - a)/c = dt phi_1(c dt)`` and ``(dt - d_u)/c = dt² phi_2(c dt)``; exact also for
    ``c = 0`` (double integrator: ``d_u = dt``, ``(dt - d_u)/c = dt²/2``).

    Args:
        damping_c: linear velocity damping ``c >= 0``, 1/s.
        dt_s: interval ``dt >= 0``, s.

    Returns:
        ``A`` of shape (6, 6) and ``B`` of shape (6, 3) for ``X = (n, e, d, vn, ve, vd)``,
        ``u = (an, ae, ad)``.
    """
    try:
        a, d_u, d_p = zoh_gains(damping_c, dt_s)  # exp(-c dt), dt phi_1(c dt), dt² phi_2(c dt)
    except ValueError as exc:
        raise PlantModelError(str(exc)) from None
    eye = np.eye(3)
    transition = np.zeros((STATE_DIM, STATE_DIM))
    transition[:3, :3] = eye
    transition[:3, 3:] = d_u * eye
    transition[3:, 3:] = a * eye
    control = np.zeros((STATE_DIM, CONTROL_DIM))
    control[:3, :] = d_p * eye
    control[3:, :] = d_u * eye
    return transition, control


def height_above_terrain(states: np.ndarray, terrain) -> np.ndarray:
    """The altimeter's noise-free observation ``-d - h_m(n, e)``, metres.

    Args:
        states: shape (6,) or (N, 6).
        terrain: any object with ``elevation(north, east) -> array`` (metres above mean sea
            level, NaN outside the map), e.g. :class:`terrain.TerrainMap`.

    Returns:
        shape () or (N,); NaN where the terrain is unknown (off the map).
    """
    states = np.asarray(states, dtype=float)
    elevation = np.asarray(terrain.elevation(states[..., 0], states[..., 1]), dtype=float)
    return -states[..., 2] - elevation


def _is_real(value: object) -> bool:
    """A ``numbers.Real`` (int, float, numpy's numbers). It takes an object: mypy does not know that float is a
    ``numbers.Real`` (the ABCs are registered at run time) and takes the isinstance on a float to be always false."""
    return isinstance(value, numbers.Real)


@dataclass(frozen=True)
class PlantModel:
    """The plant ``p' = v``, ``v' = u - c v + w`` with the mission defaults (docs/design.md, 'Defaults').

    Attributes:
        damping_c: linear velocity damping ``c``, 1/s (>= 0).
        control_period_s: the control period ``Δ``, s (> 0); the noise levels are per ``Δ``.
        u_max: bound on the control, ``||u||_2 <= u_max``, m/s² (> 0).
        sigma_p: process-noise standard deviation of each position axis per ``Δ``, m (>= 0).
        sigma_v: process-noise standard deviation of each velocity axis per ``Δ``, m/s (>= 0).
    """

    damping_c: float = 0.1
    control_period_s: float = 1.0
    u_max: float = 2.0
    sigma_p: float = 1.0
    sigma_v: float = 0.1

    def __post_init__(self) -> None:
        checks = (
            ("damping_c", self.damping_c, lambda v: v >= 0.0, ">= 0"),
            ("control_period_s", self.control_period_s, lambda v: v > 0.0, "> 0"),
            ("u_max", self.u_max, lambda v: v > 0.0, "> 0"),
            ("sigma_p", self.sigma_p, lambda v: v >= 0.0, ">= 0"),
            ("sigma_v", self.sigma_v, lambda v: v >= 0.0, ">= 0"),
        )
        for name, value, ok, rule in checks:
            if not _is_real(value) or not math.isfinite(value) or not ok(value):
                raise PlantModelError(f"PlantModel.{name}: must be a finite number {rule} (got {value!r})")

    @classmethod
    def from_spec(cls, spec) -> PlantModel:
        """From a mission's ``[plant]`` section (``missions.schema.PlantSpec`` or anything with its fields)."""
        return cls(damping_c=spec.damping_c, control_period_s=spec.control_period_s, u_max=spec.u_max_m_s2,
                   sigma_p=spec.sigma_p_m, sigma_v=spec.sigma_v_m_s)

    def transition(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``A(dt)`` (6, 6) and ``B(dt)`` (6, 3), see :func:`discretise`."""
        return discretise(self.damping_c, dt_s)

    def process_noise_cov(self, dt_s: float) -> np.ndarray:
        """``Q(dt) = (dt/Δ) diag(sigma_p² I3, sigma_v² I3)``, shape (6, 6).

        The variance grows linearly with the interval: predicting over two periods adds the
        noise of two periods.
        """
        dt = float(dt_s)
        if not math.isfinite(dt) or dt < 0.0:
            raise PlantModelError(f"dt_s: must be a finite number >= 0 (got {dt_s!r})")
        scale = dt / self.control_period_s
        variances = np.array([self.sigma_p**2] * 3 + [self.sigma_v**2] * 3)
        return np.diag(scale * variances)

    def predict_mean(self, x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        """Noise-free step ``x+ = A(dt) x + B(dt) u``.

        Args:
            x: state, shape (6,) or (N, 6).
            u: control held over the interval, shape (3,) (or (N, 3), one per row of ``x``).
            dt_s: interval, s (>= 0).

        Returns:
            the predicted state, same shape as ``x``.
        """
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape[-1:] != (STATE_DIM,) or x.ndim > 2:
            raise PlantModelError(f"x: expected shape (6,) or (N, 6) (got {x.shape})")
        if u.shape[-1:] != (CONTROL_DIM,) or u.ndim > 2:
            raise PlantModelError(f"u: expected shape (3,) or (N, 3) (got {u.shape})")
        transition, control = self.transition(dt_s)
        return x @ transition.T + u @ control.T
