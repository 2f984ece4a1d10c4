"""The mission protocol as a ground station drives it (upload, download, clear, current item), and the
vehicle flying the mission in Mission mode on its position estimate.

The vehicle runs on capturing fake endpoints (real pymavlink encoders); requests are packed by a GCS-side
encoder and parsed back, as on the wire.
"""

import numpy as np
import pytest

from dualnav.link.contract import EstimateOdometry, StatustextAssembler, mavlink
from dualnav.link.flight_modes import FLIGHT_MODES, do_set_mode_params
from dualnav.link.mission_items import MissionItem
from dualnav.sim.autopilot import HOLD, MISSION, OFFBOARD, RETURN, Autopilot
from capturing_endpoint import GCS_IDS, CapturingEndpoint, parsed

from dualnav.sim.vehicle import VehicleProtocol
from dualnav.terrain.terrain_map import GeodeticOrigin

GCS = GCS_IDS
ORIGIN = GeodeticOrigin(45.0, 6.0, 100.0)


def gcs():
    return mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])


@pytest.fixture
def vehicle():
    autopilot = Autopilot(2.0, setpoint_timeout_s=1.0, heartbeat_timeout_s=5.0, land_after_s=60.0, damping_c=0.1,
                          land_speed_m_s=2.0)
    return VehicleProtocol(CapturingEndpoint(), autopilot, (1, 191), (1, 1), 0.1, gcs=CapturingEndpoint(),
                           origin=ORIGIN)


def ask(vehicle, msg, t_s=1.0, wall_s=0.0):
    vehicle.gcs.sent.clear()
    vehicle.handle_gcs(t_s, wall_s, [parsed(msg)])
    return [parsed(m, (1, 1)) for m in vehicle.gcs.sent]


def waypoints(points, command=mavlink.MAV_CMD_NAV_WAYPOINT, **params):
    return [MissionItem.at_ned(i, command, p, ORIGIN, **params) for i, p in enumerate(points)]


def upload(vehicle, items):
    """A ground station's upload, answering each MISSION_REQUEST_INT; returns every answer in order."""
    answers = ask(vehicle, gcs().mission_count_encode(1, 1, len(items), 0))
    log = list(answers)
    for _ in range(len(items) + 2):
        requests = [m for m in answers if m.get_type() == "MISSION_REQUEST_INT"]
        if not requests:
            break
        answers = ask(vehicle, items[requests[-1].seq].encode_int(gcs(), (1, 1)))
        log += answers
    return log


def texts(answers):
    assembler = StatustextAssembler()
    return [t for t in (assembler.add(m) for m in answers if m.get_type() == "STATUSTEXT") if t is not None]


POINTS = [(1000.0, 0.0, -500.0), (1000.0, 1000.0, -500.0), (0.0, 1000.0, -520.0)]


def test_upload_download_and_clear(vehicle):
    items = waypoints(POINTS)
    log = upload(vehicle, items)
    assert [m.seq for m in log if m.get_type() == "MISSION_REQUEST_INT"] == [0, 1, 2]
    acks = [m for m in log if m.get_type() == "MISSION_ACK"]
    assert [(a.type, a.target_system, a.target_component) for a in acks] == [(mavlink.MAV_MISSION_ACCEPTED, *GCS)]
    assert len(vehicle.mission) == 3 and vehicle.mission.current == 0
    np.testing.assert_allclose(vehicle.mission.items[1].ned(ORIGIN, 0.0), POINTS[1], atol=0.02)
    (count,) = ask(vehicle, gcs().mission_request_list_encode(1, 1, 0))
    assert count.get_type() == "MISSION_COUNT" and count.count == 3
    for seq in range(3):
        (item,) = ask(vehicle, gcs().mission_request_int_encode(1, 1, seq, 0))
        assert item.get_type() == "MISSION_ITEM_INT" and item.seq == seq
        assert (item.x, item.y, item.command) == (items[seq].lat_e7, items[seq].lon_e7, mavlink.MAV_CMD_NAV_WAYPOINT)
    (old_style,) = ask(vehicle, gcs().mission_request_encode(1, 1, 2, 0))
    assert old_style.get_type() == "MISSION_ITEM" and old_style.x == pytest.approx(items[2].lat_e7 / 1e7)
    (bad,) = ask(vehicle, gcs().mission_request_int_encode(1, 1, 7, 0))
    assert bad.get_type() == "MISSION_ACK" and bad.type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    answers = ask(vehicle, gcs().mission_clear_all_encode(1, 1, 0))
    assert [m.type for m in answers if m.get_type() == "MISSION_ACK"] == [mavlink.MAV_MISSION_ACCEPTED]
    assert len(vehicle.mission) == 0


def test_an_item_the_vehicle_does_not_fly_refuses_the_upload_and_keeps_the_old_mission(vehicle):
    upload(vehicle, waypoints(POINTS[:2]))
    generation = vehicle.mission.generation
    takeoff = MissionItem.at_ned(1, mavlink.MAV_CMD_NAV_TAKEOFF, POINTS[1], ORIGIN)
    log = upload(vehicle, [waypoints(POINTS)[0], takeoff, waypoints(POINTS)[2]])
    acks = [m.type for m in log if m.get_type() == "MISSION_ACK"]
    assert acks == [mavlink.MAV_MISSION_UNSUPPORTED]
    assert texts(log) == [f"mission refused: item 1: command {mavlink.MAV_CMD_NAV_TAKEOFF} "
                          "is not one this vehicle flies"]
    assert len(vehicle.mission) == 2 and vehicle.mission.generation == generation


def test_an_unanswered_request_is_sent_again_then_the_upload_is_abandoned(vehicle):
    ask(vehicle, gcs().mission_count_encode(1, 1, 2, 0), wall_s=0.0)
    resent = []
    for k in range(1, 12):
        vehicle.gcs.sent.clear()
        vehicle.mission_tick(float(k))
        resent += [parsed(m, (1, 1)) for m in vehicle.gcs.sent]
    kinds = [m.get_type() for m in resent]
    assert kinds == ["MISSION_REQUEST_INT"] * 4 + ["MISSION_ACK", "STATUSTEXT"]  # 5 tries in all, then given up
    (ack,) = [m for m in resent if m.get_type() == "MISSION_ACK"]
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED and len(vehicle.mission) == 0


def test_fence_and_rally_lists_are_empty_and_other_systems_get_no_answer(vehicle):
    (count,) = ask(vehicle, gcs().mission_request_list_encode(1, 1, mavlink.MAV_MISSION_TYPE_FENCE))
    assert count.count == 0 and count.mission_type == mavlink.MAV_MISSION_TYPE_FENCE
    (ack,) = ask(vehicle, gcs().mission_count_encode(1, 1, 0, mavlink.MAV_MISSION_TYPE_RALLY))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert ask(vehicle, gcs().mission_request_list_encode(7, 1, 0)) == []


def test_mission_mode_flies_the_items_on_the_estimate_and_holds_after_the_last(vehicle):
    """Mission mode is refused without a mission, then flies the three items on the companion's (biased) fix:
    MISSION_ITEM_REACHED for each in order, MISSION_CURRENT following, then Hold."""
    ap = vehicle.autopilot
    answers = ask(vehicle, gcs().command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                     *do_set_mode_params("Mission"), 0, 0, 0, 0))
    assert [m.result for m in answers if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
    upload(vehicle, waypoints(POINTS, param2=15.0))
    x = np.array([0.0, 0.0, -500.0, 0.0, 0.0, 0.0])
    bias = np.array([8.0, -6.0, 1.0])
    reached_log = []
    dt = 0.1
    for k in range(8000):
        t = k * dt
        if k % 10 == 0:
            estimate = EstimateOdometry(t, np.concatenate([x[:3] + bias, x[3:]]), np.eye(6)).encode(vehicle.link.mav)
            vehicle.handle_link(t, 0.0, [parsed(estimate, (1, 191))])
        vehicle.send_velocity(t, x[3:].copy(), 0.1)
        if k == 5:
            answers = ask(vehicle, gcs().command_long_encode(1, 1, mavlink.MAV_CMD_MISSION_START,
                                                             0, 0, 0, 0, 0, 0, 0, 0), t_s=t)
            assert [m.result for m in answers if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_RESULT_ACCEPTED]
            assert ap.mode == MISSION
        vehicle.gcs.sent.clear()
        vehicle.fly_mission(t)
        u, _ = ap.command(t, x)
        reached_log += [parsed(m, (1, 1)) for m in vehicle.gcs.sent]
        x[3:] += dt * (u - 0.1 * x[3:])
        x[:3] += dt * x[3:]
        if ap.mode == HOLD and k > 10:
            break
    reached = [m.seq for m in reached_log if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [0, 1, 2] and [s for _, s in vehicle.items_reached] == [0, 1, 2]
    currents = [m.seq for m in reached_log if m.get_type() == "MISSION_CURRENT"]
    assert [c for i, c in enumerate(currents) if i == 0 or c != currents[i - 1]] == [1, 2, 3]
    assert ap.mode == HOLD and "mission complete" in texts(reached_log)
    # The last item as the estimate saw it: within its 15 m acceptance radius
    assert np.hypot(*(x[:2] + bias[:2] - np.array(POINTS[2][:2]))) < 16.0
    (heartbeat,) = [m for m in reached_log if m.get_type() == "HEARTBEAT"][-1:]
    assert heartbeat.custom_mode == FLIGHT_MODES["Hold"]


def test_a_return_item_hands_over_to_return(vehicle):
    ap = vehicle.autopilot
    items = waypoints(POINTS[:1]) + [MissionItem(1, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0.0)]
    upload(vehicle, items)
    estimate = EstimateOdometry(0.0, np.array([995.0, 3.0, -500.0, 0, 0, 0]), np.eye(6)).encode(vehicle.link.mav)
    vehicle.handle_link(0.0, 0.0, [parsed(estimate, (1, 191))])
    ap.set_home(np.zeros(3))
    vehicle.send_velocity(0.0, np.zeros(3), 0.1)
    ask(vehicle, gcs().command_long_encode(1, 1, mavlink.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0), t_s=0.0)
    vehicle.fly_mission(0.0)  # item 0 reached at once (5.8 m away)
    vehicle.fly_mission(0.1)  # the return item
    assert ap.mode == RETURN and [s for _, s in vehicle.items_reached] == [0, 1]
    assert ap.mode != OFFBOARD
