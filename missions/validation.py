"""Value checks of a mission that need more than a type (ranges, consistency between sections); each
failure is a :class:`MissionError` naming the offending key."""

from __future__ import annotations

import dataclasses
import math

from dualnav.missions.errors import check as _check
from dualnav.missions.errors import mission_error as _err
from dualnav.missions.schema import (FAULT_DIRECTIONS, POLICY_NAMES, POLICY_TABLES, SECTIONS, SOLVE_BUDGETS,
                                     WAYPOINT_KINDS, ChannelFaultSpec, LinkFaultSpec, PolicySpec)

__all__ = ["validate_mission"]


def validate_mission(m, source: str) -> None:
    """Check the :class:`~missions.mission.Mission` ``m`` read from ``source``; raise :class:`MissionError` naming
    the first offending key."""
    for name in SECTIONS:  # overrides bypass the TOML coercion: check finiteness again
        _check_finite(getattr(m, name), name, source)
    _check(math.isfinite(m.time_limit_s), source, "time_limit_s", f"must be finite (got {m.time_limit_s})")
    for i, w in enumerate(m.waypoints):
        key = f"waypoints[{i}]"
        _check(w.kind in WAYPOINT_KINDS, source, f"{key}.kind", f"must be one of {', '.join(WAYPOINT_KINDS)} "
               f"(got {w.kind!r})")
        _check((w.position_ned_m is None) == (w.kind == "return"), source, f"{key}.position_ned_m",
               "a return has no position" if w.kind == "return" else "must be given")
        _check(w.hold_s >= 0 and w.acceptance_m >= 0, source, key, "hold_s and acceptance_m must be >= 0")
    _check((m.map.name is None) != (m.map.file is None), source, "map", "give exactly one of name or file")
    _check(m.map.file is None or m.map.file.strip() != "", source, "map.file", "must name a file, folder or pattern")
    _check(m.map.max_void_fraction is None or 0 <= m.map.max_void_fraction < 1, source, "map.max_void_fraction",
           f"must be in [0, 1) (got {m.map.max_void_fraction})")
    _check(m.map.sea_level_m is None or abs(m.map.sea_level_m) <= 11000, source, "map.sea_level_m",
           f"must be within ±11000 m (got {m.map.sea_level_m})")
    _check(m.map.cell_m is None or m.map.cell_m > 0, source, "map.cell_m", f"must be > 0 (got {m.map.cell_m})")
    for key in ("crop_north_m", "crop_east_m"):
        crop = getattr(m.map, key)
        _check(crop is None or crop[0] < crop[1], source, f"map.{key}", f"must be [low, high] with low < high "
               f"(got {None if crop is None else list(crop)})")
    if m.start.sample_from_prior:
        _check(m.start.position_ned_m is None, source, "start.position_ned_m",
               "give either position_ned_m or sample_from_prior = true, not both")
    else:
        _check(m.start.position_ned_m is not None, source, "start.position_ned_m",
               "must be given (or set sample_from_prior = true)")
    _check(0 <= m.seed < 2**63, source, "seed", f"must be a non-negative integer (got {m.seed})")
    _check(m.companion.cpu_budget_pct > 0, source, "companion.cpu_budget_pct",
           f"must be > 0 (got {m.companion.cpu_budget_pct})")
    _check(m.time_limit_s > 0, source, "time_limit_s", f"must be > 0 (got {m.time_limit_s})")
    for key, value in (("prior.position_std_m", m.prior.position_std_m),
                       ("prior.velocity_std_m_s", m.prior.velocity_std_m_s)):
        _check(all(v > 0 for v in value), source, key, f"must be > 0 (got {list(value)})")
    p = m.plant
    _check(p.control_period_s > 0, source, "plant.control_period_s", f"must be > 0 (got {p.control_period_s})")
    _check(p.damping_c > 0, source, "plant.damping_c", f"must be > 0 (got {p.damping_c})")
    _check(p.u_max_m_s2 > 0, source, "plant.u_max_m_s2", f"must be > 0 (got {p.u_max_m_s2})")
    _check(p.sigma_p_m >= 0, source, "plant.sigma_p_m", f"must be >= 0 (got {p.sigma_p_m})")
    _check(p.sigma_v_m_s >= 0, source, "plant.sigma_v_m_s", f"must be >= 0 (got {p.sigma_v_m_s})")
    s = m.sensors
    _check(s.altimeter_sigma_m > 0, source, "sensors.altimeter_sigma_m", f"must be > 0 (got {s.altimeter_sigma_m})")
    _check(s.velocity_sigma_m_s > 0, source, "sensors.velocity_sigma_m_s", f"must be > 0 (got {s.velocity_sigma_m_s})")
    dt_ms = round(m.sim.jsbsim_dt_s * 1000)
    _check(m.sim.jsbsim_dt_s > 0 and abs(dt_ms - m.sim.jsbsim_dt_s * 1000) < 1e-9 and dt_ms >= 1, source,
           "sim.jsbsim_dt_s", f"must be a positive whole number of milliseconds (got {m.sim.jsbsim_dt_s})")
    for key, rate in (("sensors.altimeter_rate_hz", s.altimeter_rate_hz),
                      ("sensors.velocity_rate_hz", s.velocity_rate_hz)):
        _check(rate > 0, source, key, f"must be > 0 (got {rate})")
        period_ms = 1000.0 / rate
        _check(abs(period_ms - round(period_ms)) < 1e-6 and round(period_ms) % dt_ms == 0, source, key,
               f"its period ({period_ms:g} ms) must be a whole multiple of sim.jsbsim_dt_s ({dt_ms} ms)")
    ctrl_ms = p.control_period_s * 1000
    _check(abs(ctrl_ms - round(ctrl_ms)) < 1e-6 and round(ctrl_ms) % dt_ms == 0, source, "plant.control_period_s",
           f"must be a whole multiple of sim.jsbsim_dt_s ({dt_ms} ms)")
    for key, rate in (("sensors.altimeter_rate_hz", s.altimeter_rate_hz),
                      ("sensors.velocity_rate_hz", s.velocity_rate_hz)):
        # Every control tick needs a reading of each sensor: the companion decides on them, and in
        # lockstep the vehicle waits for that decision.
        _check(round(ctrl_ms) % round(1000.0 / rate) == 0, source, key,
               f"its period ({1000.0 / rate:g} ms) must divide plant.control_period_s ({ctrl_ms:g} ms)")
    f = m.filter
    _check(f.n_particles >= 10, source, "filter.n_particles", f"must be >= 10 (got {f.n_particles})")
    _check(0 < f.resample_threshold <= 1, source, "filter.resample_threshold",
           f"must be in (0, 1] (got {f.resample_threshold})")
    _check(f.resampling in ("systematic", "multinomial", "stratified"), source, "filter.resampling",
           f"must be 'systematic', 'multinomial' or 'stratified' (got {f.resampling!r})")
    _check(f.jitter_cap > 0, source, "filter.jitter_cap",
           f"must be > 0 (0, the uncapped kernel, was removed: it random-walked the cloud faster than the "
           f"dynamics allow) (got {f.jitter_cap:g})")
    _check(f.n_particles_acquisition >= 1, source, "filter.n_particles_acquisition",
           f"must be >= 1 (got {f.n_particles_acquisition})")
    _check(1 <= f.threads <= 256, source, "filter.threads", f"must be in 1..256 (got {f.threads})")
    _check(f.acquisition_radius_m > 0, source, "filter.acquisition_radius_m",
           f"must be > 0 (got {f.acquisition_radius_m})")
    _check(f.acquisition_max_s >= 0, source, "filter.acquisition_max_s", f"must be >= 0 (got {f.acquisition_max_s})")
    for key, ok, rule in (("health_degenerate_s", f.health_degenerate_s > 0, "> 0"),
                          ("health_ess_floor", 0 < f.health_ess_floor < 1, "in (0, 1)"),
                          ("health_ess_collapse_s", f.health_ess_collapse_s > 0, "> 0"),
                          ("health_nis_window_s", f.health_nis_window_s > 0, "> 0"),
                          ("health_nis_threshold", f.health_nis_threshold > 1, "> 1"),
                          ("health_nis_clip", f.health_nis_clip >= f.health_nis_threshold, ">= health_nis_threshold"),
                          ("health_cooldown_s", f.health_cooldown_s >= 0, ">= 0"),
                          ("health_widen_factor", f.health_widen_factor >= 0, ">= 0")):
        _check(ok, source, f"filter.{key}", f"must be {rule} (got {getattr(f, key)})")
    pol = m.policy
    fd, fdist = pol.fisher_drift, pol.fisher_distance
    _check(pol.name in POLICY_NAMES, source, "policy.name",
           f"unknown policy {pol.name!r} (known: {', '.join(POLICY_NAMES)})")
    b_z = p.control_period_s / p.damping_c
    _check(pol.r_m > 0, source, "policy.r_m", f"must be > 0 (got {pol.r_m})")
    _check(1 <= pol.horizon <= 100, source, "policy.horizon", f"must be in 1..100 (got {pol.horizon})")
    _check(fd.theta > 0, source, "policy.fisher-drift.theta", f"must be > 0 (got {fd.theta})")
    _check(0 < fd.drift_lambda < 1, source, "policy.fisher-drift.drift_lambda",
           f"must be in (0, 1) (got {fd.drift_lambda})")
    _check(1 <= pol.n_scenarios <= 500, source, "policy.n_scenarios", f"must be in 1..500 (got {pol.n_scenarios})")
    _check(1 <= fd.n_drift_samples <= 5000, source, "policy.fisher-drift.n_drift_samples",
           f"must be in 1..5000 (got {fd.n_drift_samples})")
    _check(pol.g_fish in ("A", "D", "T"), source, "policy.g_fish", f"must be 'A', 'D' or 'T' (got {pol.g_fish!r})")
    _check(pol.g_fish == PolicySpec.g_fish or pol.information_average == "information", source, "policy.g_fish",
           f"is used only with policy.information_average = 'information'; the criterion averages are "
           f"tr([J⁻¹]_ne) (got {pol.g_fish!r} with {pol.information_average!r})")
    _check(pol.w_eco >= 0, source, "policy.w_eco", f"must be >= 0 (got {pol.w_eco})")
    _check(1 <= pol.stage_periods <= 60, source, "policy.stage_periods", f"must be in 1..60 (got {pol.stage_periods})")
    _check(fdist.fisher_weight >= 0, source, "policy.fisher-distance.fisher_weight",
           f"must be >= 0 (got {fdist.fisher_weight})")
    _check(fdist.fisher_decay_s > 0, source, "policy.fisher-distance.fisher_decay_s",
           f"must be > 0 (got {fdist.fisher_decay_s})")
    _check(pol.information_average in ("information", "criterion", "criterion-horizontal"), source,
           "policy.information_average",
           f"must be 'information', 'criterion' or 'criterion-horizontal' (got {pol.information_average!r})")
    _check(0 < pol.solve_deadline_s < p.control_period_s, source, "policy.solve_deadline_s",
           f"must be in (0, plant.control_period_s = {p.control_period_s:g}) (got {pol.solve_deadline_s})")
    _check(pol.solve_budget in SOLVE_BUDGETS, source, "policy.solve_budget",
           f"must be one of {', '.join(repr(b) for b in SOLVE_BUDGETS)} (got {pol.solve_budget!r})")
    _check(fd.seek_radius_m >= 0, source, "policy.fisher-drift.seek_radius_m",
           f"must be >= 0 (got {fd.seek_radius_m})")
    _check(fd.seek_speed_weight >= 0, source, "policy.fisher-drift.seek_speed_weight",
           f"must be >= 0 (got {fd.seek_speed_weight})")
    _check(fd.seek_radius_max_m >= 0, source, "policy.fisher-drift.seek_radius_max_m",
           f"must be >= 0 (got {fd.seek_radius_max_m})")
    t = m.target
    _check(t.localised_2sigma_m > 0, source, "target.localised_2sigma_m",
           f"must be > 0 (got {t.localised_2sigma_m})")
    _check(t.relocalise_2sigma_m >= t.localised_2sigma_m, source, "target.relocalise_2sigma_m",
           f"must be >= target.localised_2sigma_m = {t.localised_2sigma_m:g} (got {t.relocalise_2sigma_m})")
    _check(math.isfinite(t.return_reserve_s) and t.return_reserve_s >= 0, source, "target.return_reserve_s",
           f"must be a number >= 0 (got {t.return_reserve_s})")
    _check(0 <= pol.information_blur <= 10, source, "policy.information_blur",
           f"must be in [0, 10] (got {pol.information_blur})")
    _check(pol.r_m <= b_z * p.u_max_m_s2 + 1e-9, source, "policy.r_m",
           f"must be <= b_z U_max = {b_z * p.u_max_m_s2:g} m so that alpha is admissible "
           f"(lower policy.r_m or raise plant.u_max_m_s2) (got {pol.r_m:g})")
    if pol.kappa_s is not None:
        a = math.exp(-p.damping_c * p.control_period_s)
        d_u = (1 - a) / p.damping_c
        _check(0 < pol.kappa_s < b_z / d_u, source, "policy.kappa_s",
               f"must be in (0, b_z/d_u = {b_z / d_u:.4g}) (got {pol.kappa_s})")
    lk = m.link
    _check(0 <= lk.port <= 65535, source, "link.port", f"must be in 0..65535 (got {lk.port})")
    for key in ("vehicle_system_id", "companion_system_id"):
        v = getattr(lk, key)
        _check(1 <= v <= 255, source, f"link.{key}", f"must be in 1..255 (got {v})")
    for key in ("vehicle_component_id", "companion_component_id"):
        v = getattr(lk, key)
        _check(1 <= v <= 255, source, f"link.{key}", f"must be in 1..255 (got {v})")
    _check((lk.vehicle_system_id, lk.vehicle_component_id) != (lk.companion_system_id, lk.companion_component_id),
           source, "link.companion_component_id", "the companion needs ids distinct from the vehicle's")
    for key in ("setpoint_timeout_s", "lockstep_timeout_s", "connect_timeout_s"):
        v = getattr(lk, key)
        _check(v > 0, source, f"link.{key}", f"must be > 0 (got {v})")
    _check(lk.setpoint_timeout_s >= p.control_period_s, source, "link.setpoint_timeout_s",
           f"must be >= plant.control_period_s ({p.control_period_s:g} s): setpoints are new once per period "
           f"(got {lk.setpoint_timeout_s:g})")
    for key in ("heartbeat_timeout_s", "land_speed_m_s", "telemetry_timeout_s"):
        v = getattr(lk, key)
        _check(v > 0, source, f"link.{key}", f"must be > 0 (got {v})")
    _check(lk.land_after_s >= 0, source, "link.land_after_s",
           f"must be >= 0 (got {lk.land_after_s})")
    _check(lk.signing_key_file is None or lk.signing_key_file.strip() != "", source, "link.signing_key_file",
           "must name a file")
    _validate_faults(lk.faults, source)
    _check(m.sim.mode in ("lockstep", "realtime"), source, "sim.mode",
           f"must be 'lockstep' or 'realtime' (got {m.sim.mode!r})")
    _check(m.sim.realtime_factor > 0, source, "sim.realtime_factor", f"must be > 0 (got {m.sim.realtime_factor})")
    _check(m.sim.lockstep_max_speed is None or m.sim.lockstep_max_speed > 0, source, "sim.lockstep_max_speed",
           f"must be > 0 or none (got {m.sim.lockstep_max_speed})")
    _check((m.sim.origin_lat_deg is None) == (m.sim.origin_lon_deg is None), source, "sim.origin_lat_deg",
           "give both origin_lat_deg and origin_lon_deg or neither")
    if m.sim.origin_lat_deg is not None:
        _check(-89 <= m.sim.origin_lat_deg <= 89, source, "sim.origin_lat_deg", "must be in [-89, 89]")


def _check_finite(spec, key: str, source: str) -> None:
    """Every float of the section ``spec`` (at dotted ``key``) and of its sub-tables is finite."""
    tables = {attribute: table for table, (attribute, _) in POLICY_TABLES.items()}
    for fld in dataclasses.fields(spec):
        value = getattr(spec, fld.name)
        if dataclasses.is_dataclass(value):
            if fld.name in tables:
                _check_finite(value, f"{key}.{tables[fld.name]}", source)
            continue
        values = value if isinstance(value, tuple) else (value,)
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise _err(source, f"{key}.{fld.name}", f"must be finite (got {value!r})")


def _validate_faults(faults: LinkFaultSpec, source: str) -> None:
    for direction in FAULT_DIRECTIONS:
        ch: ChannelFaultSpec = getattr(faults, direction)
        key = f"link.faults.{direction}"
        for pct in ("loss_pct", "burst_loss_pct", "duplicate_pct", "reorder_pct", "corrupt_pct"):
            v = getattr(ch, pct)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 100, source, f"{key}.{pct}",
                   f"must be in [0, 100] (got {v})")
        for ms in ("latency_ms", "jitter_ms", "reorder_ms", "burst_ms"):
            v = getattr(ch, ms)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 60_000, source, f"{key}.{ms}",
                   f"must be in [0, 60000] (got {v})")
        _check(ch.burst_ms > 0, source, f"{key}.burst_ms", f"must be > 0 (got {ch.burst_ms})")
        _check(ch.burst_loss_pct < 100, source, f"{key}.burst_loss_pct",
               f"must be below 100 (a link always in a burst is an outage) (got {ch.burst_loss_pct:g})")
        for start, duration in ch.outages:
            _check(start >= 0 and duration > 0, source, f"{key}.outages",
                   f"need start_s >= 0 and duration_s > 0 (got [{start:g}, {duration:g}])")
    _check(all(t > 0 for t in faults.companion_kill_at_s), source, "link.faults.companion_kill_at_s",
           f"must be sim times > 0 (got {list(faults.companion_kill_at_s)})")
    r = faults.companion_restart_after_s
    _check(math.isfinite(r) and r >= 0, source, "link.faults.companion_restart_after_s",
           f"must be >= 0 (got {r})")

