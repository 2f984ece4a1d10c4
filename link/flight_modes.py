"""Flight modes as PX4 reports them in HEARTBEAT ``custom_mode``, so that ground stations (QGroundControl,
MAVProxy, MAVSDK) name the vehicle's modes as they would a real PX4's.

PX4's encoding (``px4_custom_mode.h``): a little-endian union of ``uint16 reserved, uint8 main_mode,
uint8 sub_mode``, i.e.

.. math::  \\text{custom\\_mode} = \\text{main} \\cdot 2^{16} + \\text{sub} \\cdot 2^{24},

with the main modes MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4, ACRO 5, OFFBOARD 6, STABILIZED 7, and under
AUTO the sub-modes READY 1, TAKEOFF 2, LOITER 3 (shown as "Hold"), MISSION 4, RTL 5 ("Return"),
LAND 6. The HEARTBEAT says ``MAV_AUTOPILOT_PX4``; its ``base_mode`` has ``CUSTOM_MODE_ENABLED`` and, in
the autonomous modes the vehicle flies, ``AUTO | GUIDED | STABILIZE``, plus ``SAFETY_ARMED`` while armed.
"""

from __future__ import annotations

from dualnav.link.contract import mavlink

__all__ = ["PX4_MAIN_MODES", "PX4_AUTO_SUB_MODES", "px4_custom_mode", "px4_main_and_sub", "FLIGHT_MODES",
           "flight_mode_name", "heartbeat_base_mode", "do_set_mode_params"]

PX4_MAIN_MODES = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB_MODES = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """``main · 2¹⁶ + sub · 2²⁴`` (PX4's ``custom_mode`` union)."""
    if not (0 <= main <= 255 and 0 <= sub <= 255):
        raise ValueError(f"PX4 main and sub modes are bytes (got {main}, {sub})")
    return (main << 16) | (sub << 24)


def px4_main_and_sub(custom_mode: int) -> tuple[int, int]:
    """The ``(main, sub)`` bytes of a PX4 ``custom_mode``."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


#: The modes this vehicle flies, by the name PX4's ground stations show, and their ``custom_mode``.
FLIGHT_MODES = {
    "Offboard": px4_custom_mode(PX4_MAIN_MODES["OFFBOARD"]),
    "Hold": px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["LOITER"]),
    "Mission": px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["MISSION"]),
    "Return": px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["RTL"]),
    "Land": px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["LAND"]),
}


def flight_mode_name(custom_mode: int) -> str:
    """The ground-station name of a PX4 ``custom_mode`` (``"unknown (main m, sub s)"`` otherwise)."""
    for name, code in FLIGHT_MODES.items():
        if code == custom_mode:
            return name
    main, sub = px4_main_and_sub(custom_mode)
    return f"unknown (main {main}, sub {sub})"


def heartbeat_base_mode(armed: bool) -> int:
    """``base_mode`` of the vehicle's HEARTBEAT in its (autonomous) modes."""
    flags = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
             | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
    return flags | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)


def do_set_mode_params(name: str) -> tuple[float, float, float]:
    """``(param1, param2, param3)`` of the MAV_CMD_DO_SET_MODE that asks a PX4 for the mode ``name`` (a key of
    :data:`FLIGHT_MODES`): ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, the main mode, the sub mode (as MAVSDK and
    pymavlink's ``set_mode_px4`` send it)."""
    main, sub = px4_main_and_sub(FLIGHT_MODES[name])
    return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
