"""The MAVLink contract round-trips: every message both sides exchange, encoded by one side's codec,
packed to bytes, parsed by a fresh pymavlink parser and decoded by the other's, without sockets."""

import math

import numpy as np
import pytest

from dualnav.link.contract import (ACCEL_ONLY_TYPE_MASK, AccelerationSetpoint, AltimeterReading, Diagnostic,
                                    EstimateOdometry, StatustextAssembler, VelocityReading,
                                    covariance_from_upper_triangle, covariance_upper_triangle, mavlink,
                                    statustext_chunks)

VEHICLE, COMPANION = (1, 1), (1, 191)


def over_the_wire(message, sender=VEHICLE):
    """Pack ``message`` as ``sender`` would, parse the bytes with a fresh MAVLink 2 parser."""
    packer = mavlink.MAVLink(None, srcSystem=sender[0], srcComponent=sender[1])
    data = message.pack(packer)
    parser = mavlink.MAVLink(None)
    parsed = parser.parse_buffer(data)
    assert parsed is not None and len(parsed) == 1
    assert data[0] == 0xFD  # MAVLink 2
    return parsed[0]


def encoder():
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def f32(x):
    return float(np.float32(x))


@pytest.mark.parametrize("clearance", [857.25, 0.0, None, -1.0, float("nan")])
def test_altimeter_round_trip_and_no_measurement(clearance):
    got = AltimeterReading.decode(over_the_wire(AltimeterReading.at(12.3, clearance).encode(encoder())))
    assert got.stamp_us == 12_300_000 and got.time_s == pytest.approx(12.3)
    if clearance is None or not math.isfinite(clearance) or clearance < 0:
        assert got.clearance_m is None
    else:
        assert got.clearance_m == pytest.approx(f32(clearance))


def test_altitude_carries_nothing_but_the_clearance():
    """The barometric fields are unknown (NaN): the SITL has no barometer, and the true altitude
    (which they used to carry, equal to truth.csv to 3e-5 m) must not reach the companion."""
    msg = over_the_wire(AltimeterReading.at(1.0, 700.0).encode(encoder()))
    assert all(math.isnan(getattr(msg, f)) for f in
               ("altitude_monotonic", "altitude_amsl", "altitude_local", "altitude_relative"))
    assert msg.altitude_terrain == pytest.approx(700.0) and msg.bottom_clearance == pytest.approx(700.0)
    none = over_the_wire(AltimeterReading.at(1.0, None).encode(encoder()))
    assert math.isnan(none.altitude_terrain) and none.bottom_clearance == -1.0


def test_velocity_round_trip():
    reading = VelocityReading.isotropic(3.5, [1.5, -2.25, 0.125], 0.1)
    got = VelocityReading.decode(over_the_wire(reading.encode(encoder())))
    assert got.stamp_us == 3_500_000
    np.testing.assert_allclose(got.velocity_ned, [1.5, -2.25, 0.125])
    np.testing.assert_allclose(got.cov, 0.01 * np.eye(3), rtol=1e-6)


def test_velocity_as_local_position_round_trip():
    reading = VelocityReading.isotropic(12.3, [1.5, -2.25, 0.125], 0.1)
    msg = over_the_wire(reading.encode_local_position(encoder()))
    assert msg.get_type() == "LOCAL_POSITION_NED" and msg.time_boot_ms == 12300
    assert all(math.isnan(v) for v in (msg.x, msg.y, msg.z))  # no position estimate: unknown
    back = VelocityReading.decode_local_position(msg, 0.1)
    assert back.stamp_us == reading.stamp_us
    np.testing.assert_array_equal(back.velocity_ned, reading.velocity_ned)
    np.testing.assert_allclose(back.cov, 0.01 * np.eye(3))
    with_fix = over_the_wire(reading.encode_local_position(encoder(), [100.0, 200.0, -50.0]))
    assert (with_fix.x, with_fix.y, with_fix.z) == (100.0, 200.0, -50.0)
    with pytest.raises(ValueError, match="whole"):
        VelocityReading(1500, np.zeros(3), np.eye(3)).encode_local_position(encoder())


@pytest.mark.parametrize("clearance, expected", [(312.34, 312.34), (0.1, None), (700.0, None)])
def test_distance_sensor_round_trip_within_its_range(clearance, expected):
    message = AltimeterReading.at(4.2, clearance).encode_distance_sensor(encoder())
    if expected is None:
        assert message is None  # outside 0.2-655.35 m: not sent
        return
    back = AltimeterReading.decode_distance_sensor(over_the_wire(message))
    assert back.stamp_us == 4_200_000 and back.clearance_m == pytest.approx(expected, abs=0.005)


def test_a_distance_sensor_not_looking_down_or_out_of_its_range_is_no_altimeter_reading():
    forward = encoder().distance_sensor_encode(1000, 20, 4000, 1500, mavlink.MAV_DISTANCE_SENSOR_LASER, 0,
                                               mavlink.MAV_SENSOR_ROTATION_NONE, 255)
    assert AltimeterReading.decode_distance_sensor(over_the_wire(forward)) is None
    beyond = encoder().distance_sensor_encode(1000, 20, 4000, 4001, mavlink.MAV_DISTANCE_SENSOR_LASER, 0,
                                              mavlink.MAV_SENSOR_ROTATION_PITCH_270, 255)
    reading = AltimeterReading.decode_distance_sensor(over_the_wire(beyond))
    assert reading.stamp_us == 1_000_000 and reading.clearance_m is None


def test_setpoint_round_trip_and_echo():
    setpoint = AccelerationSetpoint(123456, np.array([0.5, -1.25, 0.01]), VEHICLE)
    msg = over_the_wire(setpoint.encode(encoder()), sender=COMPANION)
    assert msg.type_mask == ACCEL_ONLY_TYPE_MASK and msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert AccelerationSetpoint.refusal(msg, VEHICLE) is None
    got = AccelerationSetpoint.decode(msg)
    assert got.stamp_ms == 123456 and got.target == VEHICLE
    np.testing.assert_allclose(got.u_ned, [0.5, -1.25, f32(0.01)])
    echo = AccelerationSetpoint.decode(over_the_wire(setpoint.encode_echo(encoder())))
    assert echo.stamp_ms == 123456 and echo.target == (0, 0)
    np.testing.assert_allclose(echo.u_ned, got.u_ned)


def test_setpoint_refusals_name_the_problem():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    nan = float("nan")

    def message(target=(1, 1), frame=mavlink.MAV_FRAME_LOCAL_NED, mask=ACCEL_ONLY_TYPE_MASK, a=(0.1, 0.2, 0.3)):
        return over_the_wire(mav.set_position_target_local_ned_encode(
            5, target[0], target[1], frame, mask, nan, nan, nan, nan, nan, nan, *a, nan, nan), sender=COMPANION)

    assert AccelerationSetpoint.refusal(message(target=(0, 0)), VEHICLE) is None  # broadcast
    assert "addressed to 2/1" in AccelerationSetpoint.refusal(message(target=(2, 1)), VEHICLE)
    assert "MAV_FRAME_LOCAL_NED" in AccelerationSetpoint.refusal(message(frame=mavlink.MAV_FRAME_BODY_NED), VEHICLE)
    assert "type_mask 0" in AccelerationSetpoint.refusal(message(mask=0), VEHICLE)
    assert AccelerationSetpoint.refusal(message(a=(0.1, nan, 0.3)), VEHICLE) == "non-finite acceleration"
    with pytest.raises(ValueError, match="non-finite"):
        AccelerationSetpoint(1, np.array([np.inf, 0.0, 0.0])).encode(mav)


def test_odometry_round_trip_of_mean_and_diagonal_blocks():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    cov = a @ a.T * 100.0
    mean = np.array([17000.5, 21000.25, -1300.0, 3.0, -2.0, 0.5])
    got = EstimateOdometry.decode(over_the_wire(EstimateOdometry(42.0, mean, cov).encode(encoder()), COMPANION))
    assert got.time_s == pytest.approx(42.0)
    np.testing.assert_allclose(got.mean, mean.astype(np.float32))
    np.testing.assert_allclose(got.cov[:3, :3], cov[:3, :3], rtol=1e-6)
    np.testing.assert_allclose(got.cov[3:, 3:], cov[3:, 3:], rtol=1e-6)
    assert np.all(got.cov[:3, 3:] == 0)  # cross terms are not carried


def test_covariance_layout_is_the_row_major_upper_triangle():
    cov = np.arange(36.0).reshape(6, 6)
    cov = cov + cov.T
    values = covariance_upper_triangle(cov)
    assert len(values) == 21 and values[:6] == list(cov[0]) and values[6] == cov[1, 1]
    np.testing.assert_array_equal(covariance_from_upper_triangle(values), cov)


def test_diagnostic_round_trip_and_name_limit():
    got = Diagnostic.decode(over_the_wire(Diagnostic(900, "sigma_h_m", 12.5).encode(encoder()), COMPANION))
    assert got == Diagnostic(900, "sigma_h_m", 12.5)
    assert math.isnan(Diagnostic.decode(over_the_wire(Diagnostic(1, "x", float("inf")).encode(encoder()))).value)
    with pytest.raises(ValueError, match="10 ASCII"):
        Diagnostic(1, "much_too_long", 1.0).encode(encoder())


@pytest.mark.parametrize("length", [0, 49, 50, 51, 100, 149, 260])
def test_statustext_chunks_reassemble_to_the_whole_text(length):
    text = "".join(chr(ord("a") + i % 26) for i in range(length))
    mav = encoder()
    assembler = StatustextAssembler()
    results = []
    for chunk, message_id, seq in statustext_chunks(text, 7):
        msg = over_the_wire(mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, chunk, message_id, seq))
        results.append(assembler.add(msg))
    assert results[-1] == text and all(r is None for r in results[:-1])
    chunks = statustext_chunks(text, 7)
    assert (len(chunks) == 1 and chunks[0][1] == 0) == (length <= 50)


def test_statustext_assembler_marks_a_lost_chunk_and_keeps_senders_apart():
    text = "x" * 50 + "y" * 50 + "z" * 10
    mav_a, mav_b = encoder(), mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    chunks = statustext_chunks(text, 3)
    assembler = StatustextAssembler()
    first = over_the_wire(mav_a.statustext_encode(6, *chunks[0]))
    other = over_the_wire(mav_b.statustext_encode(6, b"from the companion", 0, 0), COMPANION)
    last = over_the_wire(mav_a.statustext_encode(6, *chunks[2]))
    assert assembler.add(first) is None
    assert assembler.add(other) == "from the companion"
    assert assembler.add(last) == "x" * 50 + "..." + "z" * 10
