"""The truth plant: JSBSim integrates a point mass flown by three local-NED forces.

What the closed loop obeys (docs/design.md, 'Plant'), per axis of the flat local NED frame::

    p' = v,    v' = u + w - c v

with ``u`` the commanded acceleration (m/s², gravity compensated: hover is ``u = 0``), ``w`` the
disturbance acceleration (process noise, :mod:`sim.disturbance`) and ``c`` the damping (1/s).
State ``(n, e, d, vn, ve, vd)`` in m and m/s; the frame's origin is the geodetic origin of the
terrain map, its axes the north, east and down of the tangent plane there, and it stays flat
(a terrain map is a flat metric grid): altitude above sea level is ``-d``.

JSBSim (docs/design.md, 'Truth simulator') integrates the vehicle: ``sim/aircraft/pointmass/pointmass.xml`` has no
aerodynamics, engines or ground contacts, only three ``<external_reactions>`` forces of frame
``LOCAL`` (north, east, down at the vehicle) at the CG, commanded in lbf through
``external_reactions/{north,east,down}/magnitude``. The autopilot in :class:`JSBSimPlant` sets
them every JSBSim step so that JSBSim's trajectory is the model above.

Planet and compensation (the choice made here)
----------------------------------------------
The aircraft file loads its own planet: a sphere of radius ``R`` (the WGS84 semi-major axis) that
does **not rotate**, with central gravity (``J2 = 0``, ``simulation/gravity-model = 0``). Then ECI
= ECEF, there is no centrifugal or Coriolis term, and JSBSim's equation of motion is, in ECEF
(feet), ``r'' = F/m + g(r)`` with ``g(r) = -GM r/|r|³``. Our flat frame is the *exact* affine
image of ECEF: with ``r0`` the origin on the sphere and ``R0`` the ECEF-to-NED rotation there
(rows north, east, down),

.. math::

    p = R_0\\,(r - r_0), \\qquad v = R_0\\,\\dot r ,

so ``p'' = u + w - c v`` holds exactly if the specific force is
``F/m = R0ᵀ(u + w - c v) - g(r)`` in ECEF; JSBSim's ``LOCAL`` frame at the vehicle is
``L(r)`` (north, east, down at ``r``), so the three magnitudes are ``m L(r) (R0ᵀ a - g(r))``.
The curvature between JSBSim's position on the sphere and the flat frame is carried exactly by
``R0`` and ``L(r)``: no small-angle or flat-earth approximation. The alternative, feeding forward
J2 gravity, centrifugal and Coriolis terms on the rotating WGS84 Earth, needs the same frame
algebra plus three more terms, one of them velocity dependent; the non-rotating sphere leaves
only ``g(r)``, which the plant cancels with JSBSim's own ``GM`` (read back as
``accelerations/gravity-ft_sec2 · r²``). JSBSim's latitude, longitude and altitude are therefore
those of that sphere: they are not WGS84 and nothing should read them as such.

Integration and timing
----------------------
JSBSim runs its models in the order Propagate, ..., ExternalReactions, ..., Accelerations: a
``run()`` first integrates with the derivatives of the previous ``run()``, then evaluates the
forces at the new state. Integrators (``simulation/integrator/...``): translational rate
rectangular Euler, translational position Adams-Bashforth 2, rotation frozen (the attitude is
irrelevant to a force at the CG). Over one JSBSim step ``δ`` (default 0.01 s)::

    r_{k+1} = r_k + δ (3/2 ṙ_k - 1/2 ṙ_{k-1}),     ṙ_{k+1} = ṙ_k + δ a_k

so a constant acceleration is integrated exactly, and the AB2 position lags only where the
acceleration changes (error ``δ²/2 · Δa`` per change, ~1e-4 m for a 2 m/s² jump).

The damping is discretised exactly: per JSBSim step the autopilot commands
``a_k = φ (u + w - c v_k)`` with ``φ = (1 - e^{-cδ})/(cδ)``, so Euler's velocity update is the
exact zero-order-hold ``v_{k+1} = e^{-cδ} v_k + (1 - e^{-cδ})/c (u + w)``, and so is its
composition over a control step. (With ``φ = 1`` the damping rate would be off by ``c²δ/2`` and
the position by ~0.1 m after a transient from 20 m/s.)

Because the forces set before a ``run()`` act at the state that ``run()`` produces, the autopilot
commands one JSBSim step ahead: it predicts that state from the last one it read with the two
update formulas above (exact: they are JSBSim's own integrators) and evaluates ``v_k``,
``g(r_k)`` and ``L(r_k)`` there. A new command given to :meth:`JSBSimPlant.step` is latched at the
current state by re-running the models with integration suspended, so the command acts from
that very instant (zero-order hold, no one-step delay).

Its accuracy against the exact discrete model, and its speed, measured: docs/notes/jsbsim-plant.md (the
residuals are asserted by tests/sim/test_jsbsim_plant.py).

Usage::

    from dualnav.sim.jsbsim_plant import JSBSimPlant
    plant = JSBSimPlant(45.0, 7.0, 500.0, start_state_ned=np.zeros(6), damping_c=0.1)
    plant.step(np.array([0.5, 0.0, -0.2]), 0.1)      # hold u for 0.1 s
    x = plant.state                                  # (6,) n, e, d, vn, ve, vd
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import jsbsim
import numpy as np

from dualnav.link.zero_order_hold import zoh_gains

__all__ = [
    "AIRCRAFT_NAME",
    "JSBSIM_ROOT",
    "PlantError",
    "JSBSimPlant",
    "ecef_to_ned_rotation",
    "geocentric_to_ecef",
]

_LOG = logging.getLogger(__name__)

FT_M = 0.3048  # metres per international foot (exact)
KG_PER_LB = 0.45359237  # kilograms per avoirdupois pound (exact)

AIRCRAFT_NAME = "pointmass"
JSBSIM_ROOT = Path(__file__).resolve().parent  # holds aircraft/pointmass/pointmass.xml
_AIRCRAFT_FILE = JSBSIM_ROOT / "aircraft" / AIRCRAFT_NAME / f"{AIRCRAFT_NAME}.xml"

# simulation/integrator/... values (FGPropagate::eIntegrateType)
_INTEGRATOR_NONE = 0
_INTEGRATOR_RECT_EULER = 1
_INTEGRATOR_ADAMS_BASHFORTH_2 = 3
_GRAVITY_CENTRAL = 0  # simulation/gravity-model: 0 = GM/r², 1 = WGS84 J2
_SETTINGS = {
    "simulation/gravity-model": _GRAVITY_CENTRAL,
    "simulation/integrator/rate/translational": _INTEGRATOR_RECT_EULER,
    "simulation/integrator/position/translational": _INTEGRATOR_ADAMS_BASHFORTH_2,
    "simulation/integrator/rate/rotational": _INTEGRATOR_NONE,
    "simulation/integrator/position/rotational": _INTEGRATOR_NONE,
}

_MAX_ABS_LATITUDE_DEG = 89.0  # the local north/east axes are undefined at the poles


class PlantError(ValueError):
    """A value or file the truth plant cannot use; the message names it."""


class _JSBSimLogRelay(jsbsim.FGLogger):
    """JSBSim's log records, sent to this module's ``logging`` logger instead of stdout."""

    _LEVELS = {
        jsbsim.LogLevel.WARN: logging.WARNING,
        jsbsim.LogLevel.ERROR: logging.ERROR,
        jsbsim.LogLevel.FATAL: logging.CRITICAL,
    }

    def __init__(self) -> None:
        super().__init__()
        self._level = logging.DEBUG
        self._parts: list[str] = []

    def set_level(self, level) -> None:
        self._level = self._LEVELS.get(level, logging.DEBUG)
        self._parts = []

    def file_location(self, filename: str, line: int) -> None:
        self._parts.append(f"{filename}:{line}: ")

    def message(self, message: str) -> None:
        self._parts.append(message)

    def format(self, format) -> None:
        pass

    def flush(self) -> None:
        text = "".join(self._parts).strip()
        self._parts = []
        if text:
            _LOG.log(self._level, "JSBSim: %s", text)


_LOG_RELAY = _JSBSimLogRelay()


def _silence_jsbsim() -> None:
    """No banner, no console output: ``debug_lvl = 0`` (a static of FGJSBBase) and the relay logger.

    ``set_logger`` is per thread, so this runs before every ``FGFDMExec`` construction.
    """
    jsbsim.FGJSBBase().debug_lvl = 0
    jsbsim.set_logger(_LOG_RELAY)


def geocentric_to_ecef(lat_rad: float, lon_rad: float, radius: float) -> np.ndarray:
    """ECEF position ``radius (cos φ cos λ, cos φ sin λ, sin φ)`` on a sphere, shape ``(3,)``."""
    return radius * np.array(
        [math.cos(lat_rad) * math.cos(lon_rad), math.cos(lat_rad) * math.sin(lon_rad), math.sin(lat_rad)]
    )


def ecef_to_ned_rotation(r_ecef) -> np.ndarray:
    """Rotation ``L`` (3, 3) from ECEF to the north-east-down axes at ``r_ecef`` on a spherical planet.

    Rows are the unit vectors north, east, down in ECEF: with ``ρ = hypot(x, y)``,
    ``cos λ = x/ρ``, ``sin λ = y/ρ``, ``sin φ = z/|r|``, ``cos φ = ρ/|r|``::

        north = (-cos λ sin φ, -sin λ sin φ,  cos φ)
        east  = (-sin λ,        cos λ,         0    )
        down  = (-cos λ cos φ, -sin λ cos φ, -sin φ)    (= -r/|r|)

    This is JSBSim's ``Tec2l`` on a sphere (geodetic = geocentric latitude). ``v_ned = L v_ecef``.
    """
    x, y, z = (float(c) for c in r_ecef)
    rho = math.hypot(x, y)
    r = math.sqrt(rho * rho + z * z)
    cos_lon, sin_lon, sin_lat, cos_lat = x / rho, y / rho, z / r, rho / r
    return np.array(
        [
            [-cos_lon * sin_lat, -sin_lon * sin_lat, cos_lat],
            [-sin_lon, cos_lon, 0.0],
            [-cos_lon * cos_lat, -sin_lon * cos_lat, -sin_lat],
        ]
    )


def _finite_vector(value, name: str, size: int) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (size,):
        raise PlantError(f"{name}: expected shape ({size},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise PlantError(f"{name}: must be finite, got {array.tolist()}")
    return array


def _finite_scalar(value, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise PlantError(f"{name}: must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise PlantError(f"{name}: must be finite, got {value!r}")
    return number


class JSBSimPlant:
    """Point mass flown by three local-NED external forces.

    ``start_state_ned`` ``(6,)`` is ``(north, east, down, vn, ve, vd)`` in m and m/s in the flat
    local NED frame whose origin is the geodetic origin (``origin_alt_m`` above sea level).
    ``damping_c`` >= 0 (1/s); ``dt_s`` is the JSBSim step; ``mass_kg`` only scales the forces
    (the trajectory does not depend on it).
    """

    def __init__(
        self,
        origin_lat_deg: float,
        origin_lon_deg: float,
        origin_alt_m: float,
        start_state_ned,
        damping_c: float,
        dt_s: float = 0.01,
        mass_kg: float = 5.0,
    ) -> None:
        lat0_deg = _finite_scalar(origin_lat_deg, "origin_lat_deg")
        lon0_deg = _finite_scalar(origin_lon_deg, "origin_lon_deg")
        alt0_m = _finite_scalar(origin_alt_m, "origin_alt_m")
        start = _finite_vector(start_state_ned, "start_state_ned", 6)
        self._c = _finite_scalar(damping_c, "damping_c")
        self._dt = _finite_scalar(dt_s, "dt_s")
        mass = _finite_scalar(mass_kg, "mass_kg")
        if abs(lat0_deg) > _MAX_ABS_LATITUDE_DEG:
            raise PlantError(f"origin_lat_deg: must be within ±{_MAX_ABS_LATITUDE_DEG}°, got {lat0_deg}")
        if self._c < 0.0:
            raise PlantError(f"damping_c: must be >= 0, got {self._c}")
        if self._dt <= 0.0:
            raise PlantError(f"dt_s: must be > 0, got {self._dt}")
        if mass <= 0.0:
            raise PlantError(f"mass_kg: must be > 0, got {mass}")

        _silence_jsbsim()
        fdm = jsbsim.FGFDMExec(str(JSBSIM_ROOT))
        if not _AIRCRAFT_FILE.is_file() or not fdm.load_model(AIRCRAFT_NAME):
            raise PlantError(f"{_AIRCRAFT_FILE}: JSBSim could not load the point-mass aircraft")
        fdm.set_dt(self._dt)
        for path, value in _SETTINGS.items():
            fdm[path] = value
        fdm["inertia/pointmass-weight-lbs"] = mass / KG_PER_LB
        self._fdm = fdm

        # The flat frame: origin r0 on JSBSim's sphere, axes R0 (ECEF -> NED at r0). Feet inside.
        sea_level_radius_ft = fdm["inertial/sea-level-radius_ft"]
        self._r0 = geocentric_to_ecef(
            math.radians(lat0_deg), math.radians(lon0_deg), sea_level_radius_ft + alt0_m / FT_M
        )
        self._R0 = ecef_to_ned_rotation(self._r0)

        self._sea_level_radius_ft = sea_level_radius_ft
        self._initial_conditions(start)
        for path, value in _SETTINGS.items():  # the one-step-ahead prediction relies on these
            if fdm[path] != value:
                raise PlantError(f"{_AIRCRAFT_FILE}: JSBSim did not keep {path} = {value}")

        manager = fdm.get_property_manager()

        def node(path: str):
            found = manager.get_node(path)
            if found is None:
                raise PlantError(f"{_AIRCRAFT_FILE}: JSBSim property {path} is missing")
            return found

        self._read_r = tuple(node(f"position/ecef-{a}-ft").get_double_value for a in "xyz")
        self._read_v = tuple(node(f"velocities/ecef-{a}-fps").get_double_value for a in "xyz")
        axes = ("north", "east", "down")
        self._force_nodes = tuple(node(f"external_reactions/{axis}/magnitude") for axis in axes)
        self._set_force = tuple(force.set_double_value for force in self._force_nodes)
        self._mass_slug = fdm["inertia/mass-slugs"]
        self._gm = fdm["accelerations/gravity-ft_sec2"] * fdm["position/radius-to-vehicle-ft"] ** 2
        _, d_dt, _ = zoh_gains(self._c, self._dt)
        self._phi = d_dt / self._dt  # (1 - e^{-c δ})/(c δ)

        self._r = [f() for f in self._read_r]
        self._v = [f() for f in self._read_v]
        self._v_prev = list(self._v)  # JSBSim's AB2 history starts filled with the initial velocity
        self._n_steps = 0
        self._state_cache: np.ndarray | None = None
        self._latch([0.0, 0.0, 0.0])  # hover (u = 0, w = 0) until the first step
        start_error = float(np.max(np.abs(self.state - start)))
        _LOG.debug(
            "JSBSim plant at (%.6f°, %.6f°, %.1f m), dt %.4g s, c %.4g 1/s, mass %.3g kg; start error %.2e",
            lat0_deg, lon0_deg, alt0_m, self._dt, self._c, mass, start_error,
        )
        if start_error > 1e-6:
            raise PlantError(f"start_state_ned: JSBSim placed the vehicle {start_error:.3g} off the request")

    def _initial_conditions(self, state_ned: np.ndarray) -> None:
        """Place JSBSim at ``state_ned`` (6,) of the flat frame (``ic/`` properties, ``run_ic``)."""
        fdm = self._fdm
        r_start = self._r0 + self._R0.T @ (state_ned[:3] / FT_M)
        v_start = self._R0.T @ (state_ned[3:] / FT_M)
        rho = math.hypot(r_start[0], r_start[1])
        fdm["ic/lat-gc-rad"] = math.atan2(r_start[2], rho)
        fdm["ic/long-gc-rad"] = math.atan2(r_start[1], r_start[0])
        fdm["ic/h-sl-ft"] = float(np.linalg.norm(r_start)) - self._sea_level_radius_ft
        v_local = ecef_to_ned_rotation(r_start) @ v_start
        fdm["ic/vn-fps"], fdm["ic/ve-fps"], fdm["ic/vd-fps"] = (float(c) for c in v_local)
        if not fdm.run_ic():
            raise PlantError(f"{_AIRCRAFT_FILE}: JSBSim rejected the initial conditions")

    def perturb(self, delta_state_ned) -> None:
        """Add ``delta`` (6,) to the truth at once: ``x <- x + delta`` (a process-noise increment).

        JSBSim is re-initialised at the new state (its integrator history restarts, as at
        construction); sim time and the command in force are kept.
        """
        delta = _finite_vector(delta_state_ned, "delta_state_ned", 6)
        target = self.state + delta
        command = getattr(self, "_last_command", [0.0, 0.0, 0.0])
        self._initial_conditions(target)
        self._r = [f() for f in self._read_r]
        self._v = [f() for f in self._read_v]
        self._v_prev = list(self._v)
        self._state_cache = None
        self._latch(command)

    @property
    def time_s(self) -> float:
        """Sim time since construction (s): the number of JSBSim steps times ``dt_s``."""
        return self._n_steps * self._dt

    @property
    def dt_s(self) -> float:
        """The JSBSim step (s)."""
        return self._dt

    @property
    def state(self) -> np.ndarray:
        """``(6,)`` truth ``(n, e, d, vn, ve, vd)`` in the flat local NED frame: ``R0 (r - r0), R0 ṙ``."""
        if self._state_cache is None:
            r = np.array(self._r)
            v = np.array(self._v)
            self._state_cache = np.concatenate((self._R0 @ (r - self._r0), self._R0 @ v)) * FT_M
        return self._state_cache.copy()

    @property
    def force_lbf(self) -> np.ndarray:
        """``(3,)`` forces now commanded to JSBSim (lbf) along north, east, down at the vehicle.

        Hovering, ``down ≈ -m g``.
        """
        return np.array([node.get_double_value() for node in self._force_nodes])

    def _steps_in(self, duration_s: float) -> int:
        duration = _finite_scalar(duration_s, "duration_s")
        n = round(duration / self._dt)
        if n < 1 or abs(n * self._dt - duration) > 1e-9 * max(1.0, duration):
            raise PlantError(f"duration_s: must be a positive multiple of dt_s = {self._dt}, got {duration}")
        return n

    def _command(self, x: float, y: float, z: float, ax: float, ay: float, az: float) -> None:
        """Set the LOCAL forces (lbf) that give the ECEF acceleration ``(ax, ay, az)`` at ``(x, y, z)``.

        ``F/m = a - g(r)`` with ``g(r) = -GM r/|r|³``, rotated by ``L(r)`` (see
        :func:`ecef_to_ned_rotation`) into JSBSim's local north, east, down.
        """
        rho2 = x * x + y * y
        r2 = rho2 + z * z
        rho = math.sqrt(rho2)
        r = math.sqrt(r2)
        gk = self._gm / (r2 * r)
        fx, fy, fz = ax + gk * x, ay + gk * y, az + gk * z
        cos_lon, sin_lon, sin_lat, cos_lat = x / rho, y / rho, z / r, rho / r
        horizontal = cos_lon * fx + sin_lon * fy
        m = self._mass_slug
        set_n, set_e, set_d = self._set_force
        set_n(m * (cos_lat * fz - sin_lat * horizontal))
        set_e(m * (cos_lon * fy - sin_lon * fx))
        set_d(m * (-cos_lat * horizontal - sin_lat * fz))

    def _latch(self, command_ecef: list[float]) -> tuple[float, float, float]:
        """Apply ``u + w`` (ECEF ft/s²) from the current state on.

        Sets the forces, then re-runs the models with integration suspended, so that JSBSim's
        derivatives at the current state use them.

        Returns the ECEF acceleration ``φ (u + w - c v)`` now in JSBSim's derivatives (ft/s²).
        """
        qx, qy, qz = command_ecef
        self._last_command = list(command_ecef)
        vx, vy, vz = self._v
        phi, c = self._phi, self._c
        ax, ay, az = phi * (qx - c * vx), phi * (qy - c * vy), phi * (qz - c * vz)
        x, y, z = self._r
        self._command(x, y, z, ax, ay, az)
        self._fdm.suspend_integration()
        self._fdm.run()
        self._fdm.resume_integration()
        return ax, ay, az

    def step(self, u_ned, duration_s: float) -> None:
        """Hold the control ``u_ned`` (3,) (m/s², local NED) for ``duration_s`` (a multiple of ``dt_s``).

        The process noise is not an acceleration here but a state increment, :meth:`perturb` (see
        :mod:`sim.disturbance` for why).
        """
        u = _finite_vector(u_ned, "u_ned", 3)
        n = self._steps_in(duration_s)
        command_ecef = ((u[None, :] @ self._R0) / FT_M).tolist()[0]  # R0ᵀ u in ECEF ft/s²
        run = self._fdm.run
        read_x, read_y, read_z = self._read_r
        read_vx, read_vy, read_vz = self._read_v
        command = self._command
        dt, phi, c = self._dt, self._phi, self._c
        x, y, z = self._r
        vx, vy, vz = self._v
        px, py, pz = self._v_prev

        # The new command acts from the current state on; then each force is set one JSBSim step ahead.
        ax, ay, az = self._latch(command_ecef)
        qx, qy, qz = command_ecef
        for _ in range(n):
            # The state the next run() will produce (JSBSim's AB2 position, Euler velocity) ...
            xn = x + dt * (1.5 * vx - 0.5 * px)
            yn = y + dt * (1.5 * vy - 0.5 * py)
            zn = z + dt * (1.5 * vz - 0.5 * pz)
            vxn, vyn, vzn = vx + dt * ax, vy + dt * ay, vz + dt * az
            # ... and the force to apply from there.
            ax, ay, az = phi * (qx - c * vxn), phi * (qy - c * vyn), phi * (qz - c * vzn)
            command(xn, yn, zn, ax, ay, az)
            run()
            px, py, pz = vx, vy, vz
            x, y, z = read_x(), read_y(), read_z()
            vx, vy, vz = read_vx(), read_vy(), read_vz()

        self._r = [x, y, z]
        self._v = [vx, vy, vz]
        self._v_prev = [px, py, pz]
        self._last_command = list(command_ecef)
        self._n_steps += n
        self._state_cache = None
