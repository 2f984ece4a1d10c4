"""The companion's download of the vehicle's mission: the request sequence, retries, giving up, refreshing."""

from dualnav.companion.mission_client import MissionDownload
from dualnav.link.contract import mavlink
from dualnav.link.mission_items import MissionItem
from dualnav.terrain import GeodeticOrigin

VEHICLE = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
ORIGIN = GeodeticOrigin(45.0, 6.0, 0.0)


def wire(msg):
    return mavlink.MAVLink(None).parse_buffer(msg.pack(VEHICLE))[0]


def items(n):
    return [MissionItem.at_ned(i, mavlink.MAV_CMD_NAV_WAYPOINT, (100.0 * i, 50.0, -500.0), ORIGIN) for i in range(n)]


def test_download_requests_each_item_then_acknowledges():
    copy = MissionDownload()
    assert copy.start(0.0) == [("mission_request_list", ())] and copy.start(0.0) == []  # one at a time
    plan = items(2)
    assert copy.handle(wire(VEHICLE.mission_count_encode(1, 191, 2, 0)), 0.1) == [("mission_request_int", (0,))]
    assert copy.handle(wire(plan[0].encode_int(VEHICLE, (1, 191))), 0.2) == [("mission_request_int", (1,))]
    assert copy.handle(wire(plan[1].encode_int(VEHICLE, (1, 191))), 0.3) == [("mission_ack", ())]
    assert copy.items == plan and copy.version == 1 and copy.known


def test_unanswered_requests_are_retried_then_given_up():
    copy = MissionDownload(retry_s=1.0, retries=3)
    copy.start(0.0)
    assert copy.tick(0.5) == [] and copy.tick(1.0) == [("mission_request_list", ())]
    assert copy.tick(2.0) == [("mission_request_list", ())] and copy.tick(3.0) == []
    assert copy.failed and copy.known and copy.items is None


def test_a_new_plan_on_the_vehicle_is_fetched_again():
    copy = MissionDownload(refresh_s=10.0)
    copy.start(0.0)
    copy.handle(wire(VEHICLE.mission_count_encode(1, 191, 0, 0)), 0.1)
    assert copy.items == [] and copy.version == 1
    # MISSION_CURRENT showing three items: not the copy, which is stale until the new one is in
    assert copy.handle(wire(VEHICLE.mission_current_encode(0, 3, 0, 0)), 1.0) == [("mission_request_list", ())]
    assert copy.stale
    plan = items(1)
    copy.handle(wire(VEHICLE.mission_count_encode(1, 191, 1, 0)), 1.1)
    copy.handle(wire(plan[0].encode_int(VEHICLE, (1, 191))), 1.2)
    assert copy.items == plan and copy.version == 2 and not copy.stale
    assert copy.handle(wire(VEHICLE.mission_current_encode(0, 1, 0, 0)), 2.0) == []
    assert copy.tick(5.0) == [] and copy.tick(11.2) == [("mission_request_list", ())]  # the periodic check
    copy.handle(wire(VEHICLE.mission_count_encode(1, 191, 1, 0)), 11.3)
    copy.handle(wire(plan[0].encode_int(VEHICLE, (1, 191))), 11.4)
    assert copy.version == 2  # the same plan: nothing changed


def test_the_current_item_comes_with_the_download():
    copy = MissionDownload()
    copy.start(0.0)
    plan = items(3)
    copy.handle(wire(VEHICLE.mission_count_encode(1, 191, 3, 0)), 0.1)
    for item in plan:
        copy.handle(wire(item.encode_int(VEHICLE, (1, 191), current=item.seq == 1)), 0.2)
    assert copy.items == plan and copy.vehicle_current == 1
