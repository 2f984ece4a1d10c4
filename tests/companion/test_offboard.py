"""The companion's offboard state machine: ask for Offboard, notice a ground station taking it, get it back."""

from dualnav.companion.offboard import ACQUIRING, IN_CONTROL, STANDBY, OffboardControl
from dualnav.link.contract import mavlink
from dualnav.link.flight_modes import FLIGHT_MODES

ACTIVE, CRITICAL, STANDBY_STATUS = mavlink.MAV_STATE_ACTIVE, mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_STANDBY


def test_asks_after_the_first_setpoint_then_once_a_second_until_offboard():
    control = OffboardControl(retry_ms=1000)
    assert control.on_heartbeat(FLIGHT_MODES["Hold"], ACTIVE) is None and control.state == ACQUIRING
    assert control.request_due(0) and not control.request_due(100) and not control.request_due(900)
    assert control.on_ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_TEMPORARILY_REJECTED) is not None
    assert control.request_due(1000) and control.requests == 2 and control.refusals == 1
    assert "flies it" in control.on_heartbeat(FLIGHT_MODES["Offboard"], ACTIVE)
    assert control.state == IN_CONTROL and control.flying and not control.request_due(5000)
    assert control.on_ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED) is None


def test_a_failsafe_hold_is_not_a_handover_but_a_ground_stations_mode_is():
    control = OffboardControl()
    control.on_heartbeat(FLIGHT_MODES["Offboard"], ACTIVE)
    assert control.on_heartbeat(FLIGHT_MODES["Hold"], CRITICAL) is None and control.flying
    control.on_heartbeat(FLIGHT_MODES["Offboard"], ACTIVE)
    text = control.on_heartbeat(FLIGHT_MODES["Return"], ACTIVE)
    assert "Return" in text and "stands by" in text and control.state == STANDBY and not control.flying
    assert not control.request_due(10_000)  # it never takes control back itself
    assert control.on_heartbeat(FLIGHT_MODES["Land"], ACTIVE) is None and control.handovers == 1
    assert "flies again" in control.on_heartbeat(FLIGHT_MODES["Offboard"], ACTIVE) and control.flying


def test_on_the_ground_it_stands_by():
    control = OffboardControl()
    control.on_heartbeat(FLIGHT_MODES["Offboard"], ACTIVE)
    assert "on the ground" in control.on_heartbeat(FLIGHT_MODES["Land"], STANDBY_STATUS)
    assert control.state == STANDBY
