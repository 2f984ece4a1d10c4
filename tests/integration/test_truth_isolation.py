"""Truth never reaches the companion: every field of every message the companion received over a real
flight (its own ``companion.tlog``) is compared with every truth column; none may follow one more
closely than that column's sensor allows.

A field ``f`` *follows* a truth column ``c`` when ``std(f - c)`` or ``std(f + c)`` (an offset and a sign
are no disguise) is under ``min(τ_c, std(c) / 2)``: ``τ_c`` is half the sensor's noise where a sensor
measures the column (the altimeter's ``σ`` for the height above the terrain and for the height, which
it reads over flat ground; the velocity sensor's for the velocity), and 10 m for the horizontal
position, which no sensor measures (the prior's spread is 300 m); the ``std(c) / 2`` keeps a constant field from
"following" a column that hardly moves. The sensor readings themselves differ from the truth by their noise, so they
pass.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import dualnav.link.contract  # noqa: F401  (MAVLink 2 before pymavlink)
from dualnav.missions import load_mission
from pymavlink import mavutil

PROTECTED = ("north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s", "height_above_terrain_m")
STAMPS = {"time_usec": 1e-6, "usec": 1e-6, "time_boot_ms": 1e-3}


def tolerances(altimeter_sigma_m: float, velocity_sigma_m_s: float) -> dict[str, float]:
    """``τ_c`` per protected truth column (module docstring)."""
    tol = {c: 10.0 for c in ("north_m", "east_m")}
    tol.update({c: 0.5 * velocity_sigma_m_s for c in ("vn_m_s", "ve_m_s", "vd_m_s")})
    tol["height_above_terrain_m"] = tol["down_m"] = 0.5 * altimeter_sigma_m  # over flat ground it measures d
    return tol


def field_series(messages) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``"TYPE.field[i]" -> (t_s, values)`` for every numeric field (array elements apart) of ``messages``,
    each message timed by its own stamp, or by the last stamp before it in the log when it has none."""
    series: dict[str, tuple[list, list]] = {}
    clock = None
    for msg in messages:
        for name, scale in STAMPS.items():
            if name in msg.get_fieldnames():
                clock = float(getattr(msg, name)) * scale
                break
        if clock is None:
            continue
        for name in msg.get_fieldnames():
            value = getattr(msg, name)
            values = value if isinstance(value, (list, tuple)) else [value]
            for i, v in enumerate(values):
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    key = f"{msg.get_type()}.{name}" + (f"[{i}]" if len(values) > 1 else "")
                    times, vals = series.setdefault(key, ([], []))
                    times.append(clock)
                    vals.append(float(v))
    return {k: (np.array(t), np.array(v)) for k, (t, v) in series.items()}


def leaks(series, truth: dict[str, np.ndarray], tol: dict[str, float], min_samples: int = 20) -> list[str]:
    """The (field, column) pairs where the field follows the truth column (module docstring)."""
    found = []
    for key, (t, f) in series.items():
        for column in PROTECTED:
            c = np.interp(t, truth["t_s"], truth[column], left=np.nan, right=np.nan)
            ok = np.isfinite(f) & np.isfinite(c)
            if ok.sum() < min_samples:
                continue
            spread = float(np.std(c[ok]))
            if spread == 0.0:
                continue
            closeness = min(float(np.std(f[ok] - c[ok])), float(np.std(f[ok] + c[ok])))
            if closeness < min(tol[column], 0.5 * spread):
                found.append(f"{key} follows {column} (std of the difference {closeness:.3g}, column's {spread:.3g})")
    return found


def read_truth(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {name: np.asarray(data[name], dtype=float) for name in data.dtype.names}


def received_from_vehicle(tlog: Path) -> list:
    conn = mavutil.mavlink_connection(str(tlog), dialect="common")
    messages = []
    while (msg := conn.recv_msg()) is not None:
        if msg.get_type() != "BAD_DATA" and (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1):
            messages.append(msg)
    conn.close()
    return messages


def test_the_checker_finds_a_disguised_leak_and_passes_sensor_readings():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 100.0, 0.1)
    truth = {"t_s": t, **{c: 100.0 * np.sin(t / (7 + i)) + 5 * i for i, c in enumerate(PROTECTED)}}
    tol = tolerances(2.0, 0.1)
    readings = {
        "ALTITUDE.bottom_clearance": (t, truth["height_above_terrain_m"] + rng.normal(0, 2.0, t.size)),
        "LOCAL_POSITION_NED.vx": (t, truth["vn_m_s"] + rng.normal(0, 0.1, t.size)),
        "HEARTBEAT.type": (t, np.full(t.size, 2.0)),
    }
    assert leaks(readings, truth, tol) == []
    disguised = {"ALTITUDE.altitude_amsl": (t, 450.0 - truth["down_m"] + rng.normal(0, 3e-5, t.size))}
    found = leaks(disguised, truth, tol)
    assert len(found) == 1 and found[0].startswith("ALTITUDE.altitude_amsl follows down_m")


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("isolation")
    proc = subprocess.run([sys.executable, "-m", "dualnav.sim.cli", "fly", "detour", "--policy", "alpha",
                           "--time-limit", "150",
                           "--no-plots", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_no_field_the_companion_receives_follows_the_truth(flight):
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["sim_time_s"] > 100
    messages = received_from_vehicle(flight / "companion.tlog")
    series = field_series(messages)
    kinds = {key.split(".")[0] for key in series}
    assert {"ALTITUDE", "LOCAL_POSITION_NED", "POSITION_TARGET_LOCAL_NED", "HEARTBEAT", "COMMAND_ACK"} <= kinds
    truth = read_truth(flight / "truth.csv")
    sensors = load_mission(flight / "mission.toml").sensors
    assert leaks(series, truth, tolerances(sensors.altimeter_sigma_m, sensors.velocity_sigma_m_s)) == []
