"""The mission's sections as frozen dataclasses: one per TOML table, with their defaults.

A mission states everything one flight needs: the map, the true start (the sim's side only), the
companion's prior, the target, plant and sensor parameters, filter and policy settings, the link and
the time limit. Both processes read the same file; the companion ignores ``[start]`` (truth never
reaches it except through MAVLink sensor messages). The whole mission is :class:`missions.mission.Mission`;
reading, checking and writing it are :mod:`missions.parsing`, :mod:`missions.validation` and
:mod:`missions.dumping`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "MapSpec",
    "StartSpec",
    "PriorSpec",
    "TargetSpec",
    "WaypointSpec",
    "PlantSpec",
    "SensorSpec",
    "FilterSpec",
    "PolicySpec",
    "FisherDriftSpec",
    "FisherDistanceSpec",
    "POLICY_TABLES",
    "LinkSpec",
    "ChannelFaultSpec",
    "LinkFaultSpec",
    "SimSpec",
    "SECTIONS",
    "TOP_LEVEL_KEYS",
    "FAULT_DIRECTIONS",
    "POLICY_NAMES",
    "SOLVE_BUDGETS",
    "WAYPOINT_KINDS",
]


#: Policies a mission may name; the companion's registry (``companion.policy``) implements each.
POLICY_NAMES = ("alpha", "lq", "fisher-drift", "fisher-distance")


#: How an MPC solve is budgeted (``policy.solve_budget``): ``"wall"``, Ipopt's ``max_wall_time`` =
#: ``policy.solve_deadline_s`` and a late solve applies alpha; ``"iterations"``, only Ipopt's iteration
#: limit, so that a lockstep flight does not depend on the machine's load; ``"auto"``, iterations in
#: lockstep and wall time in real time.
SOLVE_BUDGETS = ("auto", "wall", "iterations")


# ----------------------------------------------------------------------------------------------
# Sections
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapSpec:
    """``[map]``: a built-in map name or a file, and how to load it.

    ``file`` is a map file, a folder (of SRTM ``.hgt`` tiles, or an ArcInfo grid) or a glob pattern of
    SRTM tiles (a mosaic); relative paths are relative to the mission file. ``max_void_fraction``:
    refuse a map with more void cells than this (None: the loader's default, 0.5). ``sea_level_m``:
    the water surface the altimeter sees (None: no water).
    """

    name: str | None = None
    file: str | None = None
    max_void_fraction: float | None = None
    sea_level_m: float | None = None
    crop_north_m: tuple[float, float] | None = None  # keep the samples in [lo, hi] (local metres)
    crop_east_m: tuple[float, float] | None = None
    cell_m: float | None = None  # resample to square cells of this size (terrain.resample)

    @property
    def spec(self) -> str:
        """What :func:`terrain.load_map` takes."""
        return self.name if self.name is not None else str(self.file)


@dataclass(frozen=True)
class StartSpec:
    """``[start]``: the true initial state (sim only). Either explicit, or drawn from the prior."""

    position_ned_m: tuple[float, float, float] | None = None
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sample_from_prior: bool = False


@dataclass(frozen=True)
class PriorSpec:
    """``[prior]``: the companion's initial belief, an independent Gaussian on the 6-D state."""

    position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_std_m: tuple[float, float, float] = (300.0, 300.0, 20.0)
    velocity_std_m_s: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def mean(self) -> np.ndarray:
        """Prior mean, shape (6,)."""
        return np.array(self.position_ned_m + self.velocity_ned_m_s, dtype=float)

    @property
    def std(self) -> np.ndarray:
        """Prior standard deviations, shape (6,)."""
        return np.array(self.position_std_m + self.velocity_std_m_s, dtype=float)


@dataclass(frozen=True)
class TargetSpec:
    """``[target]``: the target position ``p*`` (velocity target is zero) and what "arrived" means.

    The flight ends "arrived" when the estimate is in the target set ``C`` and, with
    ``require_localised``, the filter's horizontal 2-sigma ``2 sqrt(P_nn + P_ee)`` is at most
    ``localised_2sigma_m``; a localised filter counts as lost again above ``relocalise_2sigma_m``
    (hysteresis of the dual policy's seek/progress switch, :mod:`companion.localisation`); with
    ``return_margin`` the switch to progress also leaves room for the flat way back; the search stops
    for good once the time left, ``time_limit_s - t``, is the time to the target plus ``return_reserve_s``.
    """

    position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    require_localised: bool = True
    localised_2sigma_m: float = 50.0
    relocalise_2sigma_m: float = 100.0
    return_margin: bool = True  # localised only with room for the way back over flat ground (companion.localisation)
    return_reserve_s: float = 120.0  # stop seeking at time_limit_s - time to go - this (companion.localisation)


@dataclass(frozen=True)
class WaypointSpec:
    """``[[waypoints]]``: one item of the mission the vehicle starts with (it goes to the vehicle, which a
    companion downloads over MAVLink, as a ground station's upload would). ``kind`` ``"waypoint"``
    (``hold_s`` there once reached, ``acceptance_m`` its radius, 0: the target set's), ``"loiter"``
    (``hold_s``), ``"land"`` or ``"return"`` (no position). Positions in the map's NED frame; on the link
    they are latitude, longitude and altitude from the map's geodetic origin (:meth:`Mission.geodetic_origin`)."""

    position_ned_m: tuple[float, float, float] | None = None
    kind: str = "waypoint"
    hold_s: float = 0.0
    acceptance_m: float = 0.0


WAYPOINT_KINDS = ("waypoint", "loiter", "land", "return")


@dataclass(frozen=True)
class PlantSpec:
    """``[plant]``: the plant model (docs/design.md, 'Plant': ``p' = v``, ``v' = u - c v + w``)."""

    control_period_s: float = 1.0
    damping_c: float = 0.1
    u_max_m_s2: float = 2.0
    sigma_p_m: float = 1.0
    sigma_v_m_s: float = 0.1


@dataclass(frozen=True)
class SensorSpec:
    """``[sensors]``: radar altimeter and velocity sensor noise and rates."""

    altimeter_sigma_m: float = 2.0
    altimeter_rate_hz: float = 10.0
    velocity_sigma_m_s: float = 0.1
    velocity_rate_hz: float = 10.0


@dataclass(frozen=True)
class FilterSpec:
    """``[filter]``: particle filter settings (docs/design.md, 'Particle filter')."""

    n_particles: int = 5000
    resample_threshold: float = 0.5
    regularise: bool = True
    resampling: str = "systematic"
    jitter_cap: float = 16.0
    n_particles_acquisition: int = 50000
    acquisition_radius_m: float = 30.0
    acquisition_max_s: float = 60.0
    marginalise_down: bool = True
    health_check: bool = True  # declare the filter lost and re-initialise it (companion/filter_health.py)
    health_degenerate_s: float = 3.0
    health_ess_floor: float = 0.002
    health_ess_collapse_s: float = 5.0
    health_nis_window_s: float = 10.0
    health_nis_threshold: float = 4.0
    health_nis_clip: float = 25.0
    health_cooldown_s: float = 10.0
    health_widen_factor: float = 3.0


@dataclass(frozen=True)
class FisherDriftSpec:
    """``[policy.fisher-drift]``: the dual controller's own settings. ``theta`` (1/m) and ``drift_lambda`` (``λ``)
    set the drift constraint ``mean V(x⁺) <= λ V(x)``, ``V = exp(θ s)``, on ``n_drift_samples`` (``N_dr``) fixed
    samples; the seek set and the localised feedback are :mod:`companion.localisation` and
    :mod:`companion.seek_set`."""

    theta: float = 0.2
    drift_lambda: float = 0.3
    n_drift_samples: int = 50
    seek_radius_m: float = 2000.0  # not localised: no drift constraint while |p̂ - p*| <= this
    seek_radius_max_m: float = 8000.0  # ... or farther, to reach localising terrain within this (0: fixed radius)
    # Reward w Σ_i |v̄_i|² / v_max² for the plan's speed while seeking in the seek set. A hovering vehicle's
    # altimeter informs one direction only (its slope's), which the field, blurred by at least one stage's
    # distance, cannot show: it credited hovering with information in both axes, and seeking vehicles hovered on
    # one slope while their 2σ grew (lake-front seed 2: 50 to 140 m in 1000 s). At 0.2 a cruise at half the top
    # speed outweighs its control cost (w_eco 0.1) twice over.
    seek_speed_weight: float = 0.2
    localised_feedback: bool = True  # localised: apply alpha (progress) instead of the MPC


@dataclass(frozen=True)
class FisherDistanceSpec:
    """``[policy.fisher-distance]``: the 2017 baseline's information weight ``w(t) = w_0 exp(-t/τ)``."""

    fisher_weight: float = 1.0
    fisher_decay_s: float = 300.0


@dataclass(frozen=True)
class PolicySpec:
    """``[policy]``: which policy flies, the settings the policies share, and one sub-table per policy with its own.

    ``r_m`` is the saturation radius of ``alpha(x) = -(1/b_z) sat_r(z)`` (needs ``r <= b_z U_max``);
    ``kappa_s`` weighs the velocity in ``s(x) = ||z|| + kappa ||v||`` (default ``0.5/c``), which also bounds
    the target set ``C``; ``horizon`` is the MPC horizon ``T`` in stages (``lq``, ``fisher-drift``,
    ``fisher-distance``); ``n_scenarios`` (``N_s``), ``g_fish`` (``A``, ``D`` or ``T``), ``w_eco``
    (control-energy weight), ``stage_periods``, ``information_blur`` and ``information_average`` set the
    scenario MPC of ``fisher-drift`` and ``fisher-distance``.
    """

    name: str = "alpha"
    r_m: float = 20.0
    kappa_s: float | None = None
    horizon: int = 10
    n_scenarios: int = 20
    g_fish: str = "A"
    w_eco: float = 0.01
    stage_periods: int = 5
    information_blur: float = 1.0  # MPC information smoothing, in units of the cloud's horizontal std
    # or "criterion-horizontal", "information" (the paper): companion/mpc_fisher.py
    information_average: str = "criterion"
    solve_deadline_s: float = 0.5  # wall-clock budget of one MPC solve; a late solve applies alpha
    solve_budget: str = "auto"  # "wall" (the deadline), "iterations" (Ipopt's max_iter only); auto: by sim.mode
    fisher_drift: FisherDriftSpec = field(default_factory=FisherDriftSpec)  # [policy.fisher-drift]
    fisher_distance: FisherDistanceSpec = field(default_factory=FisherDistanceSpec)  # [policy.fisher-distance]

    def resolved_solve_budget(self, sim_mode: str) -> str:
        """``"iterations"`` in lockstep, ``"wall"`` in real time, unless ``solve_budget`` names one."""
        if self.solve_budget != "auto":
            return self.solve_budget
        return "iterations" if sim_mode == "lockstep" else "wall"


#: The per-policy sub-tables of ``[policy]``: TOML name (the policy's) -> (PolicySpec attribute, dataclass).
POLICY_TABLES: dict[str, tuple[str, type]] = {
    "fisher-drift": ("fisher_drift", FisherDriftSpec),
    "fisher-distance": ("fisher_distance", FisherDistanceSpec),
}


@dataclass(frozen=True)
class ChannelFaultSpec:
    """Faults of one direction of the link (``[link.faults]`` for both, ``[link.faults.to_vehicle]`` or
    ``[link.faults.to_companion]`` for one); all zero: a perfect link. See :mod:`sim.link_faults`."""

    loss_pct: float = 0.0  # independent loss, % of packets
    burst_loss_pct: float = 0.0  # Gilbert-Elliott in time: % of the time the link is in a burst (all lost)
    burst_ms: float = 200.0  # mean burst duration
    latency_ms: float = 0.0  # one-way delay
    jitter_ms: float = 0.0  # delay uniform in latency ± jitter (order kept)
    duplicate_pct: float = 0.0  # % of packets delivered twice
    reorder_pct: float = 0.0  # % of packets held back reorder_ms so that later ones overtake them
    reorder_ms: float = 150.0
    corrupt_pct: float = 0.0  # % of packets with one bit flipped
    outages: tuple = ()  # ((start_s, duration_s), ...): nothing gets through

    @property
    def active(self) -> bool:
        return any((self.loss_pct, self.burst_loss_pct, self.latency_ms, self.jitter_ms, self.duplicate_pct,
                    self.reorder_pct, self.corrupt_pct, self.outages))


@dataclass(frozen=True)
class LinkFaultSpec:
    """``[link.faults]``: what the fault layer does to each direction, and scheduled companion crashes."""

    to_vehicle: ChannelFaultSpec = field(default_factory=ChannelFaultSpec)  # companion -> vehicle
    to_companion: ChannelFaultSpec = field(default_factory=ChannelFaultSpec)  # vehicle -> companion
    companion_kill_at_s: tuple = ()  # sim times at which the runner kills the companion (SIGKILL)
    companion_restart: bool = True  # restart a killed companion ...
    companion_restart_after_s: float = 3.0  # ... this much sim time later

    @property
    def active(self) -> bool:
        return self.to_vehicle.active or self.to_companion.active


@dataclass(frozen=True)
class LinkSpec:
    """``[link]``: the vehicle-companion MAVLink link, the vehicle's failsafes, faults and signing."""

    port: int = 0  # 0: the runner picks a free port on 127.0.0.1
    vehicle_system_id: int = 1
    vehicle_component_id: int = 1
    companion_system_id: int = 1
    companion_component_id: int = 191
    setpoint_timeout_s: float = 1.0
    heartbeat_timeout_s: float = 5.0  # companion-heartbeat loss: hold
    land_on_companion_loss: bool = True  # ... then land
    land_after_s: float = 60.0  # ... this long after the heartbeat loss
    land_speed_m_s: float = 1.0
    failsafe_recovery: bool = True  # leave a failsafe when setpoints and heartbeats return
    telemetry_timeout_s: float = 2.0  # companion: warn after this much wall time without telemetry
    lockstep_timeout_s: float = 5.0
    connect_timeout_s: float = 60.0
    signing_key_file: str | None = None  # MAVLink 2 signing: 32-byte key, 64 hex digits or a passphrase
    faults: LinkFaultSpec = field(default_factory=LinkFaultSpec)


@dataclass(frozen=True)
class SimSpec:
    """``[sim]``: how the vehicle side runs."""

    mode: str = "lockstep"  # or "realtime"
    realtime_factor: float = 1.0
    jsbsim_dt_s: float = 0.01
    origin_lat_deg: float | None = None  # geodetic origin override for maps without one
    origin_lon_deg: float | None = None




#: The mission's sections: TOML table name -> dataclass.
SECTIONS: dict[str, type] = {
    "map": MapSpec,
    "start": StartSpec,
    "prior": PriorSpec,
    "target": TargetSpec,
    "plant": PlantSpec,
    "sensors": SensorSpec,
    "filter": FilterSpec,
    "policy": PolicySpec,
    "link": LinkSpec,
    "sim": SimSpec,
}
#: Keys outside the sections.
TOP_LEVEL_KEYS = ("name", "description", "seed", "time_limit_s", "waypoints")
#: The two directions of ``[link.faults]``.
FAULT_DIRECTIONS = ("to_vehicle", "to_companion")
