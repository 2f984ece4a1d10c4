"""What a ground station asks the vehicle and what it answers: the parameter protocol and commands.

The vehicle's protocol runs on small fake endpoints that keep what it sends (real pymavlink encoders);
requests are packed by a GCS-side pymavlink encoder and parsed back, as on the wire.
"""

import math

import numpy as np
import pytest

from dualnav.link.contract import EstimateOdometry, StatustextAssembler, mavlink
from dualnav.link.flight_modes import FLIGHT_MODES, PX4_AUTO_SUB_MODES, PX4_MAIN_MODES, flight_mode_name
from dualnav.sim.autopilot import HOLD, LAND, OFFBOARD, RETURN, Autopilot
from capturing_endpoint import GCS_IDS, CapturingEndpoint, parsed

from dualnav.sim.vehicle import VEHICLE_PARAMS, VehicleProtocol



@pytest.fixture
def vehicle():
    link, gcs = CapturingEndpoint(), CapturingEndpoint()
    autopilot = Autopilot(2.0, setpoint_timeout_s=1.0, heartbeat_timeout_s=5.0, land_after_s=60.0)
    return VehicleProtocol(link, autopilot, (1, 191), (1, 1), 0.1, gcs=gcs)


def ask(vehicle, msg):
    """Send ``msg`` from the GCS; return what the vehicle answered on the GCS output."""
    vehicle.gcs.sent.clear()
    vehicle.handle_gcs(10.0, 0.0, [parsed(msg)])
    return [parsed(m, (1, 1)) for m in vehicle.gcs.sent]


def encoder():
    return mavlink.MAVLink(None, srcSystem=GCS_IDS[0], srcComponent=GCS_IDS[1])


def test_param_list_and_read_by_name_and_index(vehicle):
    values = ask(vehicle, encoder().param_request_list_encode(1, 1))
    assert [m.param_id for m in values] == list(VEHICLE_PARAMS)
    assert [m.param_index for m in values] == list(range(6)) and all(m.param_count == 6 for m in values)
    assert [m.param_value for m in values] == pytest.approx([1.0, 5.0, 60.0, 2.0, 2.0, 0.1])
    by_index = ask(vehicle, encoder().param_request_read_encode(1, 1, b"", 4))
    assert len(by_index) == 1 and by_index[0].param_id == "U_MAX"
    by_name = ask(vehicle, encoder().param_request_read_encode(1, 1, b"FS_HB_TIMEOUT", -1))
    assert len(by_name) == 1 and by_name[0].param_value == pytest.approx(5.0)
    assert ask(vehicle, encoder().param_request_read_encode(1, 1, b"NOPE", -1)) == []
    assert ask(vehicle, encoder().param_request_list_encode(7, 1)) == []  # another system's


def values_and_texts(answers):
    assembler = StatustextAssembler()
    texts = [assembler.add(m) for m in answers if m.get_type() == "STATUSTEXT"]
    return [m for m in answers if m.get_type() == "PARAM_VALUE"], [t for t in texts if t is not None]


def test_param_set_echoes_and_takes_effect(vehicle):
    values, texts = values_and_texts(ask(vehicle, encoder().param_set_encode(1, 1, b"FS_SP_TIMEOUT", 2.5,
                                                                             mavlink.MAV_PARAM_TYPE_REAL32)))
    assert len(values) == 1 and values[0].param_id == "FS_SP_TIMEOUT" and values[0].param_value == pytest.approx(2.5)
    assert vehicle.autopilot.setpoint_timeout_s == pytest.approx(2.5)
    assert texts == ["param FS_SP_TIMEOUT set to 2.5"]
    values, _ = values_and_texts(ask(vehicle, encoder().param_set_encode(1, 1, b"FS_LAND_AFTER", -1.0,
                                                                         mavlink.MAV_PARAM_TYPE_REAL32)))
    assert values[0].param_value == -1.0 and not vehicle.autopilot.land_on_companion_loss
    ask(vehicle, encoder().param_set_encode(1, 1, b"FS_LAND_AFTER", 30.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert vehicle.autopilot.land_on_companion_loss and vehicle.autopilot.land_after_s == 30.0


@pytest.mark.parametrize("name, value, problem", [
    ("U_MAX", 5.0, "U_MAX is read-only"),
    ("FS_HB_TIMEOUT", 0.0, "FS_HB_TIMEOUT = 0 refused: allowed 0.5-300"),
    ("FS_SP_TIMEOUT", math.nan, "refused"),
    ("FS_LAND_AFTER", -5.0, "or -1"),
])
def test_a_refused_param_set_answers_the_unchanged_value_and_why(vehicle, name, value, problem):
    before = vehicle.parameters.value(vehicle.parameters.index_of(name))
    values, texts = values_and_texts(ask(vehicle, encoder().param_set_encode(1, 1, name.encode(), value,
                                                                             mavlink.MAV_PARAM_TYPE_REAL32)))
    assert len(values) == 1 and values[0].param_value == pytest.approx(before)
    assert len(texts) == 1 and problem in texts[0]


def test_an_unknown_param_set_gets_one_warning(vehicle):
    values, texts = values_and_texts(ask(vehicle, encoder().param_set_encode(1, 1, b"WPNAV_SPEED", 5.0,
                                                                             mavlink.MAV_PARAM_TYPE_REAL32)))
    assert values == [] and texts == ["param set: no parameter 'WPNAV_SPEED'"]


def command_long(command, *params, target=(1, 1)):
    p = list(params) + [0.0] * (7 - len(params))
    return encoder().command_long_encode(target[0], target[1], command, 0, *p)


def test_request_message_answers_the_message_then_one_ack(vehicle):
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    assert [m.get_type() for m in answers] == ["AUTOPILOT_VERSION", "COMMAND_ACK"]
    version = answers[0]
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    ack = answers[1]
    assert (ack.command, ack.result) == (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == GCS_IDS
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT))
    assert answers[0].autopilot == mavlink.MAV_AUTOPILOT_PX4
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, 99999))
    assert [(m.get_type(), m.result) for m in answers] == [("COMMAND_ACK", mavlink.MAV_RESULT_DENIED)]
    home = mavlink.MAVLINK_MSG_ID_HOME_POSITION
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, home))  # no home before an estimate
    assert [(m.get_type(), m.result) for m in answers] == [("COMMAND_ACK", mavlink.MAV_RESULT_DENIED)]
    vehicle.autopilot.note_estimate(9.0, np.array([100.0, 200.0, -300.0]))
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, home))
    assert [m.get_type() for m in answers] == ["HOME_POSITION", "COMMAND_ACK"] and answers[0].z == -300.0


def test_command_int_is_answered_like_command_long(vehicle):
    msg = encoder().command_int_encode(1, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                                       0, 0, 1.0, 0, 0, 0, 0, 0, 0.0)
    answers = ask(vehicle, msg)
    assert [m.get_type() for m in answers] == ["AUTOPILOT_VERSION", "COMMAND_ACK"]
    assert answers[1].result == mavlink.MAV_RESULT_ACCEPTED


def test_random_commands_get_exactly_one_ack_and_never_raise(vehicle):
    """Every COMMAND_LONG addressed to the vehicle gets exactly one COMMAND_ACK for its command; none for
    other systems; no input raises."""
    rng = np.random.default_rng(11)
    specials = [np.nan, np.inf, -np.inf, 3e38, -1.0, 0.0, 1e9]
    for _ in range(400):
        command = int(rng.choice([int(rng.integers(0, 65536)), mavlink.MAV_CMD_REQUEST_MESSAGE, 400, 176, 21, 20,
                                   511, 510, 192, 300, 224]))
        params = [float(rng.choice(specials)) if rng.random() < 0.3 else float(rng.normal(0, 1e3)) for _ in range(7)]
        target = (int(rng.choice([0, 1, 2])), int(rng.choice([0, 1, 5])))
        answers = ask(vehicle, command_long(command, *params, target=target))
        acks = [m for m in answers if m.get_type() == "COMMAND_ACK"]
        if target[0] in (0, 1) and target[1] in (0, 1):
            assert len(acks) == 1 and acks[0].command == command
        else:
            assert answers == []


def set_mode(main, sub=0, target=(1, 1)):
    """MAV_CMD_DO_SET_MODE as MAVSDK and pymavlink's ``set_mode_px4`` send it."""
    return command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub,
                        target=target)


def from_companion(vehicle, t_s, msg):
    vehicle.link.sent.clear()
    vehicle.handle_link(t_s, 0.0, [parsed(msg, (1, 191))])
    return [parsed(m, (1, 1)) for m in vehicle.link.sent]


def companion_setpoint(stamp_ms, u=(0.5, 0.0, 0.0)):
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=191).set_position_target_local_ned_encode(
        stamp_ms, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3135, 0, 0, 0, 0, 0, 0, *u, 0, 0)


def acks(answers):
    return [(m.command, m.result) for m in answers if m.get_type() == "COMMAND_ACK"]


def heartbeat_mode(answers):
    return [flight_mode_name(m.custom_mode) for m in answers if m.get_type() == "HEARTBEAT"]


def test_offboard_is_entered_the_px4_way(vehicle):
    """The vehicle starts in Hold; OFFBOARD is refused without a fresh setpoint stream and granted with one,
    with one ACK, a STATUSTEXT naming who asked and a HEARTBEAT showing the mode at once."""
    assert vehicle.autopilot.mode == HOLD
    offboard = (PX4_MAIN_MODES["OFFBOARD"], 0)
    answers = from_companion(vehicle, 1.0, set_mode(*offboard))
    assert acks(answers) == [(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)]
    assert vehicle.autopilot.mode == HOLD
    from_companion(vehicle, 1.0, companion_setpoint(1000))
    answers = from_companion(vehicle, 1.0, set_mode(*offboard))
    assert acks(answers) == [(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED)]
    assert heartbeat_mode(answers) == ["Offboard"] and vehicle.autopilot.mode == OFFBOARD
    assert values_and_texts(answers)[1] == ["mode Offboard (asked by the companion)"]


@pytest.mark.parametrize("request_msg, mode", [
    (set_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["LOITER"]), HOLD),
    (set_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["LAND"]), LAND),
    (command_long(mavlink.MAV_CMD_NAV_LAND), LAND),
    (command_long(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH), RETURN),
    (set_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["RTL"]), RETURN),
    (encoder().set_mode_encode(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FLIGHT_MODES["Return"]), RETURN),
])
def test_a_ground_station_takes_control(vehicle, request_msg, mode):
    from_companion(vehicle, 1.0, companion_setpoint(1000))
    from_companion(vehicle, 1.0, set_mode(PX4_MAIN_MODES["OFFBOARD"]))
    vehicle.autopilot.note_estimate(9.0, np.array([100.0, 200.0, -500.0]))
    vehicle.autopilot.set_home(np.zeros(3))
    answers = ask(vehicle, request_msg)  # at t = 10 s
    command = getattr(request_msg, "command", mavlink.MAV_CMD_DO_SET_MODE)
    assert acks(answers) == [(command, mavlink.MAV_RESULT_ACCEPTED)]
    assert vehicle.autopilot.mode == mode and not vehicle.autopilot.failsafe
    u, _ = vehicle.autopilot.command(1.1, np.array([100.0, 200.0, -500.0, 5.0, 0.0, 0.0]))
    assert not np.allclose(u, [0.5, 0.0, 0.0])  # the companion's setpoint is no longer flown


def test_modes_the_vehicle_cannot_fly_or_enter_are_refused(vehicle):
    answers = ask(vehicle, set_mode(PX4_MAIN_MODES["POSCTL"]))
    assert acks(answers) == [(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_DENIED)]
    vehicle.autopilot.set_home(np.zeros(3))
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH))  # no estimate yet
    assert acks(answers) == [(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)]
    assert values_and_texts(answers)[1] == ["mode change to Return refused: no position estimate"]
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_DO_SET_MODE, 0, PX4_MAIN_MODES["OFFBOARD"]))  # no custom flag
    assert acks(answers) == [(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_DENIED)]
    assert vehicle.autopilot.mode == HOLD


def test_arm_and_disarm(vehicle):
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert acks(ask(vehicle, command_long(arm, 1))) == [(arm, mavlink.MAV_RESULT_ACCEPTED)]  # armed already
    answers = ask(vehicle, command_long(arm, 0))
    assert acks(answers) == [(arm, mavlink.MAV_RESULT_DENIED)] and vehicle.armed  # not in the air
    answers = ask(vehicle, command_long(arm, 0, 21196))
    assert acks(answers) == [(arm, mavlink.MAV_RESULT_DENIED)] and vehicle.armed
    vehicle.landed = True
    answers = ask(vehicle, command_long(arm, 0))
    assert acks(answers) == [(arm, mavlink.MAV_RESULT_ACCEPTED)] and not vehicle.armed
    (heartbeat,) = [m for m in answers if m.get_type() == "HEARTBEAT"]
    assert not heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert acks(ask(vehicle, command_long(arm, 1))) == [(arm, mavlink.MAV_RESULT_DENIED)]  # the flight is over


def test_reposition_holds_at_the_point_given(vehicle):
    from dualnav.terrain.terrain_map import local_to_geodetic

    reposition = mavlink.MAV_CMD_DO_REPOSITION
    lat, lon = local_to_geodetic(1500.0, 2500.0, vehicle.origin)
    command = encoder().command_int_encode(1, 1, mavlink.MAV_FRAME_GLOBAL_INT, reposition, 0, 0, -1, 1, 0, 0,
                                           round(float(lat) * 1e7), round(float(lon) * 1e7), 450.0)
    assert acks(ask(vehicle, command)) == [(reposition, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)]  # no estimate
    vehicle.autopilot.note_estimate(9.5, np.array([1000.0, 2000.0, -500.0]))
    vehicle.send_velocity(9.5, np.zeros(3), 0.1)
    assert acks(ask(vehicle, command)) == [(reposition, mavlink.MAV_RESULT_ACCEPTED)]
    assert vehicle.autopilot.mode == HOLD
    np.testing.assert_allclose(vehicle.autopilot.hold_goal, [1500.0, 2500.0, -450.0], atol=0.02)
    u, _ = vehicle.autopilot.command(10.0, np.array([1000.0, 2000.0, -500.0, 0.0, 0.0, 0.0]))
    assert u[0] > 0 and u[1] > 0 and u[2] > 0  # towards it: north, east and down (450 m is 50 m lower)
    keep = command_long(reposition, -1, 1, 0, 0, np.nan, np.nan, np.nan)  # NaN everywhere: hold here
    assert acks(ask(vehicle, keep)) == [(reposition, mavlink.MAV_RESULT_ACCEPTED)]
    np.testing.assert_allclose(vehicle.autopilot.hold_goal, [1000.0, 2000.0, -500.0], atol=1.0)


# ------------------------------------------------------------------------------------------ telemetry


def fly_frames(vehicle, seconds, frame_s=0.1):
    """Run the vehicle's streams over ``seconds`` of 100 ms frames; the GCS messages by type."""
    vehicle.gcs.sent.clear()
    for k in range(round(seconds / frame_s)):
        vehicle.send_streams(k * frame_s)
    counts = {}
    for m in vehicle.gcs.sent:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def test_streams_at_their_default_rates_and_set_message_interval_changes_them(vehicle):
    counts = fly_frames(vehicle, 10.0)
    # No estimate yet: no LOCAL_POSITION_NED, GLOBAL_POSITION_INT or HOME_POSITION; no truth given: no HIL_STATE
    assert counts == {"SYS_STATUS": 10, "EXTENDED_SYS_STATE": 10, "ATTITUDE": 50}
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYS_STATUS,
                                        200_000))
    assert [(m.get_type(), m.result) for m in answers] == [("COMMAND_ACK", mavlink.MAV_RESULT_ACCEPTED)]
    assert fly_frames(vehicle, 10.0)["SYS_STATUS"] == 50
    ask(vehicle, command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, -1))
    assert "EXTENDED_SYS_STATE" not in fly_frames(vehicle, 10.0)
    ask(vehicle, command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 0))
    assert fly_frames(vehicle, 10.0)["SYS_STATUS"] == 10  # the default again
    answers = ask(vehicle, command_long(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                                        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE))
    assert [m.get_type() for m in answers] == ["MESSAGE_INTERVAL", "COMMAND_ACK"] and answers[0].interval_us == -1
    for bad in ([mavlink.MAVLINK_MSG_ID_VFR_HUD, 100_000], [mavlink.MAVLINK_MSG_ID_SYS_STATUS, 5.0],
                [mavlink.MAVLINK_MSG_ID_SYS_STATUS, np.nan]):
        answers = ask(vehicle, command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, *bad))
        assert [m.result for m in answers] == [mavlink.MAV_RESULT_DENIED]


def test_local_position_is_the_companions_fresh_estimate(vehicle):
    mean = np.array([1000.0, 2000.0, -600.0, 1.0, 2.0, 0.0])
    vehicle.handle_link(0.0, 0.0, [parsed(EstimateOdometry(0.0, mean, np.eye(6)).encode(vehicle.link.mav), (1, 191))])
    vehicle.send_velocity(1.0, np.array([1.0, 2.0, 0.0]), 0.1)
    vehicle.gcs.sent.clear()
    vehicle.send_streams(1.0)
    local = [parsed(m, (1, 1)) for m in vehicle.gcs.sent if m.get_type() == "LOCAL_POSITION_NED"]
    # The fix dead-reckoned 1 s with the velocity reading
    assert len(local) == 1 and [local[0].x, local[0].y, local[0].z, local[0].vy] == pytest.approx([1001, 2002, -600, 2])
    vehicle.gcs.sent.clear()
    vehicle.send_streams(7.0)  # the estimate is 7 s old: stale
    assert not [m for m in vehicle.gcs.sent if m.get_type() == "LOCAL_POSITION_NED"]


def test_global_and_home_position_from_the_map_origin_and_truth_only_to_the_gcs(vehicle):
    from dualnav.terrain.terrain_map import local_to_geodetic

    mean = np.array([1000.0, 2000.0, -600.0, 0.0, 0.0, 0.0])
    vehicle.handle_link(0.0, 0.0, [parsed(EstimateOdometry(0.0, mean, np.eye(6)).encode(vehicle.link.mav), (1, 191))])
    vehicle.send_velocity(0.0, np.zeros(3), 0.1)
    vehicle.send_setpoint_echo(0.0, np.array([2.0, 0.0, 0.0]))  # accelerating north
    truth = np.array([1100.0, 1900.0, -610.0, 3.0, -4.0, 0.0])
    vehicle.link.sent.clear()
    vehicle.gcs.sent.clear()
    vehicle.send_streams(0.0, truth)
    got = {m.get_type(): parsed(m, (1, 1)) for m in vehicle.gcs.sent}
    lat, lon = local_to_geodetic(1000.0, 2000.0, vehicle.origin)
    position = got["GLOBAL_POSITION_INT"]
    assert (position.lat, position.lon) == (round(float(lat) * 1e7), round(float(lon) * 1e7))
    assert position.alt == 600_000 and position.relative_alt == 0  # home: the first estimate
    home = got["HOME_POSITION"]
    assert (home.latitude, home.longitude, home.x, home.y) == (position.lat, position.lon, 1000.0, 2000.0)
    attitude = got["ATTITUDE"]
    assert attitude.pitch == pytest.approx(-np.arctan2(2.0, 9.80665)) and attitude.roll == pytest.approx(0.0)
    sim_state = got["HIL_STATE_QUATERNION"]
    lat, lon = local_to_geodetic(1100.0, 1900.0, vehicle.origin)
    assert (sim_state.lat, sim_state.lon, sim_state.alt) == (round(float(lat) * 1e7), round(float(lon) * 1e7), 610_000)
    assert (sim_state.vx, sim_state.vy, sim_state.true_airspeed) == (300, -400, 500)
    assert vehicle.link.sent == []  # none of it goes to the companion


def test_extended_sys_state_and_health_follow_the_flight(vehicle):
    vehicle.send_altitude(0.1, None)  # off the map: the altimeter is unhealthy
    vehicle.gcs.sent.clear()
    vehicle.send_streams(0.0)
    status = {m.get_type(): parsed(m, (1, 1)) for m in vehicle.gcs.sent}
    assert status["EXTENDED_SYS_STATE"].landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    laser = mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    assert status["SYS_STATUS"].onboard_control_sensors_present & laser
    assert not status["SYS_STATUS"].onboard_control_sensors_health & laser
    vehicle.send_altitude(0.2, 300.0)
    vehicle.landed = True
    vehicle.gcs.sent.clear()
    vehicle.send_streams(2.0)
    status = {m.get_type(): parsed(m, (1, 1)) for m in vehicle.gcs.sent}
    assert status["EXTENDED_SYS_STATE"].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert status["SYS_STATUS"].onboard_control_sensors_health & laser


@pytest.mark.parametrize("clearance, expected_cm", [(300.25, 30025), (655.0, 65500), (700.0, None), (None, None)])
def test_distance_sensor_goes_to_the_gcs_within_its_range(vehicle, clearance, expected_cm):
    vehicle.gcs.sent.clear()
    vehicle.link.sent.clear()
    vehicle.send_altitude(1.5, clearance)
    sensors = [parsed(m, (1, 1)) for m in vehicle.gcs.sent if m.get_type() == "DISTANCE_SENSOR"]
    assert not [m for m in vehicle.link.sent if m.get_type() == "DISTANCE_SENSOR"]
    if expected_cm is None:
        assert sensors == []
    else:
        (sensor,) = sensors
        assert sensor.current_distance == expected_cm and sensor.time_boot_ms == 1500
        assert sensor.orientation == mavlink.MAV_SENSOR_ROTATION_PITCH_270 and sensor.covariance == 255
        assert sensor.type == mavlink.MAV_DISTANCE_SENSOR_RADAR and sensor.max_distance == 65535
