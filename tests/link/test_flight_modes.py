"""The vehicle's flight modes in PX4's HEARTBEAT encoding, checked against pymavlink's own PX4 table
(``mavutil.px4_map`` and ``interpret_px4_mode``, which MAVProxy uses to name a PX4's modes)."""

import pytest
from pymavlink import mavutil

from dualnav.link.contract import mavlink
from dualnav.link.flight_modes import (FLIGHT_MODES, flight_mode_name, heartbeat_base_mode, px4_custom_mode,
                                       px4_main_and_sub)

PYMAVLINK_NAME = {"Offboard": "OFFBOARD", "Hold": "LOITER", "Mission": "MISSION", "Return": "RTL", "Land": "LAND"}


@pytest.mark.parametrize("name", sorted(FLIGHT_MODES))
def test_modes_match_pymavlinks_px4_table(name):
    base_mode, main, sub = mavutil.px4_map[PYMAVLINK_NAME[name]]
    assert px4_main_and_sub(FLIGHT_MODES[name]) == (main, sub)
    assert heartbeat_base_mode(armed=False) == base_mode  # 29: custom, auto, guided, stabilize
    assert mavutil.interpret_px4_mode(heartbeat_base_mode(True), FLIGHT_MODES[name]) == PYMAVLINK_NAME[name]
    assert flight_mode_name(FLIGHT_MODES[name]) == name


def test_encoding_and_armed_flag():
    assert px4_custom_mode(6) == 0x60000 and px4_custom_mode(4, 3) == 0x03040000
    assert heartbeat_base_mode(True) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert not heartbeat_base_mode(False) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert flight_mode_name(px4_custom_mode(1)) == "unknown (main 1, sub 0)"
    with pytest.raises(ValueError):
        px4_custom_mode(256)
