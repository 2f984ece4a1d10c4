"""The mission's sections as frozen dataclasses: one per TOML table, with their defaults.

A mission states everything one flight needs: the map, the true start (the sim's side only), the
companion's prior, the target, plant and sensor parameters, filter and policy settings, the link and
the time limit. Both processes read the same file; the companion ignores ``[start]`` (truth never
reaches it except through MAVLink sensor messages). The whole mission is :class:`missions.mission.Mission`;
reading, checking and writing it are :mod:`missions.parsing`, :mod:`missions.validation` and
:mod:`missions.dumping`.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field
from typing import Any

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
    "CompanionSpec",
    "SECTIONS",
    "setting",
    "TOP_LEVEL_KEYS",
    "FAULT_DIRECTIONS",
    "POLICY_NAMES",
    "SOLVE_BUDGETS",
    "WAYPOINT_KINDS",
]


def setting(default: Any = MISSING, doc: str = "", *, factory: Any = MISSING) -> Any:
    """A mission setting: a dataclass field with its default (or ``factory``) and its one-line ``doc``, from which
    ``docs/missions.md`` is generated (:mod:`missions.reference`)."""
    if factory is not MISSING:
        return field(default_factory=factory, metadata={"doc": doc})
    return field(default=default, metadata={"doc": doc})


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

    name: str | None = setting(
        None, "a built-in map (`detour`, `jacksboro`, ...); give exactly one of `name` and `file`")
    file: str | None = setting(
        None, "a map file (`.npz`, `.asc`, `.hgt`, `.hgt.zip`, `.tif` or any raster GDAL reads), a folder of `.hgt` "
        "tiles or a glob of them (a mosaic), relative to the mission file")
    max_void_fraction: float | None = setting(
        None, "refuse a map with more void cells than this fraction (smaller voids are filled, with a WARNING; none: "
        "0.5)")
    sea_level_m: float | None = setting(
        None, "water surface: the altimeter sees `max(terrain, sea level)` (none: no water)")
    crop_north_m: tuple[float, float] | None = setting(None, "keep the samples with north in `[low, high]` (local m)")
    crop_east_m: tuple[float, float] | None = setting(None, "keep the samples with east in `[low, high]` (local m)")
    cell_m: float | None = setting(
        None, "resample to square cells of this size (area means when coarser, the spline when finer)")

    @property
    def spec(self) -> str:
        """What :func:`terrain.load_map` takes."""
        return self.name if self.name is not None else str(self.file)


@dataclass(frozen=True)
class StartSpec:
    """``[start]``: the true initial state (sim only). Either explicit, or drawn from the prior."""

    position_ned_m: tuple[float, float, float] | None = setting(
        None, "the true initial position (read by the sim only); on the map, at least 10 m above the terrain")
    velocity_ned_m_s: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "the true initial velocity")
    sample_from_prior: bool = setting(False, "draw the true start from the prior instead of `position_ned_m`")


@dataclass(frozen=True)
class PriorSpec:
    """``[prior]``: the companion's initial belief, an independent Gaussian on the 6-D state."""

    position_ned_m: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "the companion's prior mean position")
    velocity_ned_m_s: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "the companion's prior mean velocity")
    position_std_m: tuple[float, float, float] = setting(
        (300.0, 300.0, 20.0), "prior standard deviations of the position")
    velocity_std_m_s: tuple[float, float, float] = setting((1.0, 1.0, 1.0), "prior standard deviations of the velocity")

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

    position_ned_m: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "the target `p*`, on the map")
    require_localised: bool = setting(
        True, "arriving needs the estimate in `C` and the filter's horizontal 2σ, `2 sqrt(P_nn + P_ee)`, at most "
        "`localised_2sigma_m`")
    localised_2sigma_m: float = setting(50.0, "the 2σ at which the filter counts as localised (m)")
    relocalise_2sigma_m: float = setting(
        100.0, "a localised filter counts as lost again above this 2σ (m; the dual policy then seeks again)")
    return_margin: bool = setting(
        True, "the dual policy counts as localised only with room for the flat way back, `σ₂² ≤ L² − 8 σ_p² t_go/Δ`")
    return_reserve_s: float = setting(
        120.0, "the return deadline: the dual policy stops seeking for good at "
        "`time_limit_s − t_go − return_reserve_s`")


@dataclass(frozen=True)
class WaypointSpec:
    """``[[waypoints]]``: one item of the mission the vehicle starts with (it goes to the vehicle, which a
    companion downloads over MAVLink, as a ground station's upload would). ``kind`` ``"waypoint"``
    (``hold_s`` there once reached, ``acceptance_m`` its radius, 0: the target set's), ``"loiter"``
    (``hold_s``), ``"land"`` or ``"return"`` (no position). Positions in the map's NED frame; on the link
    they are latitude, longitude and altitude from the map's geodetic origin (:meth:`Mission.geodetic_origin`)."""

    position_ned_m: tuple[float, float, float] | None = setting(
        None, "the item's position (local NED, m; none for `return`)")
    kind: str = setting("waypoint", "`\"waypoint\"`, `\"loiter\"`, `\"land\"` or `\"return\"`")
    hold_s: float = setting(0.0, "time to hold there once reached (s)")
    acceptance_m: float = setting(0.0, "the radius Mission mode uses (0: the default, 10 m)")


WAYPOINT_KINDS = ("waypoint", "loiter", "land", "return")


@dataclass(frozen=True)
class PlantSpec:
    """``[plant]``: the plant model (docs/design.md, 'Plant': ``p' = v``, ``v' = u - c v + w``)."""

    control_period_s: float = setting(1.0, "`Δ`, the control period (s)")
    damping_c: float = setting(0.1, "`c` in `v' = u - c v + w` (1/s)")
    u_max_m_s2: float = setting(2.0, "`U_max`, the bound on `‖u‖` (m/s²)")
    sigma_p_m: float = setting(1.0, "position process noise per control period (m)")
    sigma_v_m_s: float = setting(0.1, "velocity process noise per control period (m/s)")


@dataclass(frozen=True)
class SensorSpec:
    """``[sensors]``: radar altimeter and velocity sensor noise and rates."""

    altimeter_sigma_m: float = setting(2.0, "radar altimeter noise standard deviation (m)")
    altimeter_rate_hz: float = setting(10.0, "radar altimeter rate; its period must divide the control period")
    velocity_sigma_m_s: float = setting(0.1, "velocity sensor noise standard deviation (m/s)")
    velocity_rate_hz: float = setting(10.0, "velocity sensor rate; its period must divide the control period")


@dataclass(frozen=True)
class FilterSpec:
    """``[filter]``: particle filter settings (docs/design.md, 'Particle filter')."""

    n_particles: int = setting(
        5000, "particles (about 400 B each at the peak; more than the memory available is refused)")
    resample_threshold: float = setting(0.5, "resample when ESS < threshold · N")
    regularise: bool = setting(True, "jitter the positions after each resampling")
    resampling: str = setting("systematic", "`\"systematic\"`, `\"multinomial\"` or `\"stratified\"`")
    jitter_cap: float = setting(
        16.0, "the jitter's variance is at most this many times the position process noise since the last resampling "
        "(> 0)")
    n_particles_acquisition: int = setting(50000, "start with this many particles (at least `n_particles`) ...")
    acquisition_radius_m: float = setting(
        30.0, "... and cut down to `n_particles` once the horizontal spread is under this radius (m) ...")
    acquisition_max_s: float = setting(60.0, "... or after this time (s)")
    marginalise_down: bool = setting(
        True, "carry the down position as a per-particle Gaussian (Rao-Blackwellised) instead of sampling it")
    threads: int = setting(
        1, "threads for the filter's compiled kernels (a board's spare cores; the results do not depend on it)")
    health_check: bool = setting(True, "declare the filter lost and redraw its cloud (companion/filter_health.py)")
    health_degenerate_s: float = setting(3.0, "lost: every update skipped for this long (s)")
    health_ess_floor: float = setting(0.002, "lost: ESS/N under this for `health_ess_collapse_s`")
    health_ess_collapse_s: float = setting(5.0, "... this long (s)")
    health_nis_window_s: float = setting(10.0, "lost: the mean altimeter NIS over this window (s) ...")
    health_nis_threshold: float = setting(4.0, "... above this")
    health_nis_clip: float = setting(25.0, "each NIS clipped at this in the mean")
    health_cooldown_s: float = setting(10.0, "no new verdict for this long after one (s)")
    health_widen_factor: float = setting(
        3.0, "the redraw's std is this times the posterior's (at least the prior's; down at least the terrain's "
        "relief)")


@dataclass(frozen=True)
class FisherDriftSpec:
    """``[policy.fisher-drift]``: the dual controller's own settings. ``theta`` (1/m) and ``drift_lambda`` (``λ``)
    set the drift constraint ``mean V(x⁺) <= λ V(x)``, ``V = exp(θ s)``, on ``n_drift_samples`` (``N_dr``) fixed
    samples; the seek set and the localised feedback are :mod:`companion.localisation` and
    :mod:`companion.seek_set`."""

    theta: float = setting(0.2, "`θ` (1/m) of `V = exp(θ s)`")
    drift_lambda: float = setting(0.3, "`λ` of the drift constraint `mean V(x⁺) ≤ λ V(x)` (must be in `[λ_min, 1)`)")
    n_drift_samples: int = setting(50, "`N_dr`, the drift constraint's fixed noise samples")
    seek_radius_m: float = setting(
        2000.0, "not localised: no drift constraint in the seek set `|p̂ - p*| ≤ R_seek` and the plan held in it (m)")
    seek_radius_max_m: float = setting(
        8000.0, "... `R_seek` grown to take in localising terrain found within this of the target (m; 0: a fixed "
        "radius)")
    # Reward w Σ_i |v̄_i|² / v_max² for the plan's speed while seeking in the seek set. A hovering vehicle's
    # altimeter informs one direction only (its slope's), which the field, blurred by at least one stage's
    # distance, cannot show: it credited hovering with information in both axes, and seeking vehicles hovered on
    # one slope while their 2σ grew (lake-front seed 2: 50 to 140 m in 1000 s). At 0.2 a cruise at half the top
    # speed outweighs its control cost (w_eco 0.1) twice over.
    seek_speed_weight: float = setting(
        0.2, "reward for the plan's speed while seeking in the seek set, `w Σ|v̄_i|²/v_max²`")
    localised_feedback: bool = setting(True, "once localised, fly `α(x̂)` (progress) instead of the MPC")


@dataclass(frozen=True)
class FisherDistanceSpec:
    """``[policy.fisher-distance]``: the 2017 baseline's information weight ``w(t) = w_0 exp(-t/τ)``."""

    fisher_weight: float = setting(1.0, "`w_0` of the information weight `w(t) = w_0 exp(−t/τ)`")
    fisher_decay_s: float = setting(300.0, "`τ` of the information weight (s)")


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

    name: str = setting("alpha", "the control policy: `alpha`, `lq`, `fisher-drift` or `fisher-distance`")
    r_m: float = setting(20.0, "saturation radius of `α` (needs `r ≤ b_z U_max`, m)")
    kappa_s: float | None = setting(None, "the velocity weight in `s(x) = ‖z‖ + κ‖v‖` (none: `0.5/c`)")
    horizon: int = setting(10, "MPC horizon `T` in stages (`lq`, `fisher-drift`, `fisher-distance`)")
    n_scenarios: int = setting(20, "`N_s`, the scenarios of `fisher-drift` and `fisher-distance`")
    g_fish: str = setting(
        "A", "information criterion (`A`, `D`, `T`); only with `information_average = \"information\"`")
    w_eco: float = setting(0.01, "control-energy weight of the scenario MPC")
    stage_periods: int = setting(
        5, "control periods per MPC stage: the plan looks `horizon × stage_periods` periods ahead")
    information_blur: float = setting(
        1.0, "smoothing of the MPC's terrain information, in units of the cloud's horizontal standard deviation")
    # companion/scenario_mpc.py (measured there)
    information_average: str = setting(
        "criterion", "`criterion` (each scenario's recursion on `(n, e, d)`), `criterion-horizontal` (on `(n, e)`) or "
        "`information` (the paper's)")
    solve_deadline_s: float = setting(
        0.5, "wall-clock budget of one MPC solve (Ipopt `max_wall_time`) in real time; a late or failed solve applies "
        "`α(x̂)`")
    solve_budget: str = setting(
        "auto", "`wall` (the deadline), `iterations` (Ipopt's 100-iteration limit only, load-independent) or `auto` "
        "(iterations in lockstep, wall in real time)")
    fisher_drift: FisherDriftSpec = setting(factory=FisherDriftSpec, doc="`fisher-drift`'s own settings")
    fisher_distance: FisherDistanceSpec = setting(factory=FisherDistanceSpec, doc="`fisher-distance`'s own settings")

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

    loss_pct: float = setting(0.0, "independent loss, % of packets")
    burst_loss_pct: float = setting(0.0, "Gilbert-Elliott bursts: % of the time the link is in a burst (all lost)")
    burst_ms: float = setting(200.0, "mean burst duration (ms)")
    latency_ms: float = setting(0.0, "one-way delay (ms)")
    jitter_ms: float = setting(0.0, "delay uniform in latency ± jitter, order kept (ms)")
    duplicate_pct: float = setting(0.0, "% of packets delivered twice")
    reorder_pct: float = setting(0.0, "% of packets held back `reorder_ms` so that later ones overtake them")
    reorder_ms: float = setting(150.0, "how long a reordered packet is held back (ms)")
    corrupt_pct: float = setting(0.0, "% of packets with one bit flipped")
    outages: tuple = setting((), "`[[start_s, duration_s], ...]`: nothing gets through")

    @property
    def active(self) -> bool:
        return any((self.loss_pct, self.burst_loss_pct, self.latency_ms, self.jitter_ms, self.duplicate_pct,
                    self.reorder_pct, self.corrupt_pct, self.outages))


@dataclass(frozen=True)
class LinkFaultSpec:
    """``[link.faults]``: what the fault layer does to each direction, and scheduled companion crashes."""

    to_vehicle: ChannelFaultSpec = setting(
        factory=ChannelFaultSpec, doc="faults of the companion → vehicle direction only")
    to_companion: ChannelFaultSpec = setting(
        factory=ChannelFaultSpec, doc="faults of the vehicle → companion direction only")
    companion_kill_at_s: tuple = setting((), "sim times at which the runner kills the companion (SIGKILL)")
    companion_restart: bool = setting(True, "restart a killed companion ...")
    companion_restart_after_s: float = setting(3.0, "... this much sim time later (s)")

    @property
    def active(self) -> bool:
        return self.to_vehicle.active or self.to_companion.active


@dataclass(frozen=True)
class LinkSpec:
    """``[link]``: the vehicle-companion MAVLink link, the vehicle's failsafes, faults and signing."""

    port: int = setting(0, "vehicle UDP port on 127.0.0.1 (0: any free port)")
    vehicle_system_id: int = setting(1, "the vehicle's MAVLink system id")
    vehicle_component_id: int = setting(1, "the vehicle's MAVLink component id")
    companion_system_id: int = setting(
        1, "the companion's MAVLink system id (the vehicle acts only on the companion's)")
    companion_component_id: int = setting(191, "the companion's MAVLink component id")
    setpoint_timeout_s: float = setting(1.0, "setpoint-loss failsafe (PX4's `COM_OF_LOSS_T`): brake and hold (s)")
    heartbeat_timeout_s: float = setting(5.0, "companion-heartbeat loss: hold (s)")
    land_on_companion_loss: bool = setting(True, "then land ...")
    land_after_s: float = setting(60.0, "... this long after the heartbeat loss (s) ...")
    land_speed_m_s: float = setting(1.0, "... descending at this speed (m/s)")
    failsafe_recovery: bool = setting(
        True, "leave a failsafe when setpoints and heartbeats return (false: a failsafe is final)")
    telemetry_timeout_s: float = setting(
        2.0, "the companion warns (STATUSTEXT) after this much wall time without readings (s)")
    lockstep_timeout_s: float = setting(5.0, "wall-clock wait for the companion's decision in lockstep (s)")
    connect_timeout_s: float = setting(60.0, "wall-clock wait for the companion to connect (s)")
    signing_key_file: str | None = setting(
        None, "MAVLink 2 signing key: 32 raw bytes, 64 hex digits, or a passphrase (SHA-256, as MAVProxy)")
    faults: LinkFaultSpec = setting(
        factory=LinkFaultSpec, doc="the link-fault layer: `[link.faults]` for both directions")


@dataclass(frozen=True)
class SimSpec:
    """``[sim]``: how the vehicle side runs."""

    mode: str = setting("lockstep", "`lockstep` or `realtime`")
    realtime_factor: float = setting(1.0, "sim seconds per wall second in real time")
    lockstep_max_speed: float | None = setting(
        None, "in lockstep, never more sim seconds per wall second than this (to watch a lockstep flight from a "
        "ground station, or to give a test's senders wall time); none: as fast as the companion answers")
    jsbsim_dt_s: float = setting(0.01, "JSBSim step (s); sensor and control periods must be whole multiples")
    origin_lat_deg: float | None = setting(
        None, "geodetic origin of the local NED frame, latitude (none: the map's, else 45° N)")
    origin_lon_deg: float | None = setting(
        None, "geodetic origin of the local NED frame, longitude (none: the map's, else 6° E)")



@dataclass(frozen=True)
class CompanionSpec:
    """``[companion]``: the companion computer's own budget."""

    cpu_budget_pct: float = setting(
        80.0, "in real time the companion warns (log and STATUSTEXT) when its CPU time over a control period is "
        "above this % of the period's wall time (100: one whole core); every period's share is published as "
        "`cpu_pct` and summarised in summary.json")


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
    "companion": CompanionSpec,
}
#: Keys outside the sections.
TOP_LEVEL_KEYS = ("name", "description", "seed", "time_limit_s", "waypoints")
#: The two directions of ``[link.faults]``.
FAULT_DIRECTIONS = ("to_vehicle", "to_companion")
