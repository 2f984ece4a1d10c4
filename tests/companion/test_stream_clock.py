"""The companion's anchoring of reading stamps to the stream: a stray far-future stamp is held, never raising
the bar; a real jump (the vehicle's clock ran on through a gap) is confirmed by the stream."""

from dualnav.companion.stream_clock import StreamClock


def test_a_single_far_future_stamp_is_held_and_the_stream_goes_on():
    clock = StreamClock(jump_ms=2000, confirm=3)
    assert all(clock.admit(t, t / 1000) for t in (0, 100, 200))
    assert not clock.admit(2**32 - 2, 0.25)
    assert all(clock.admit(t, t / 1000) for t in (300, 400, 500)) and clock.newest_ms == 500
    assert clock.held == 1 and clock.jumps == 0


def test_a_real_jump_is_confirmed_by_three_readings_of_the_new_clock():
    clock = StreamClock(jump_ms=2000, confirm=3)
    clock.admit(10_000, 1.0)
    held = [clock.admit(t, 1.1) for t in (40_000, 40_000, 40_100)]
    assert held == [False, False, True] and clock.newest_ms == 40_100 and clock.jumps == 1
    assert clock.admit(40_200, 1.2)


def test_inconsistent_jumps_never_confirm_and_a_stale_candidate_expires():
    clock = StreamClock(jump_ms=2000, confirm=3, window_ms=3000, expire_s=5.0)
    clock.admit(0, 0.0)
    assert not any(clock.admit(t, 0.1) for t in (10**6, 5 * 10**6, 10**6 + 100, 9 * 10**6))
    assert not clock.admit(20_000, 1.0) and not clock.admit(20_100, 7.0)  # the second after the window's expiry
    assert clock.newest_ms == 0 and clock.jumps == 0


def test_in_real_time_the_allowance_grows_with_the_wall_time_since_the_last_reading():
    clock = StreamClock(jump_ms=2000, rate=2.0)
    clock.admit(0, 0.0)
    assert clock.admit(30_000, 20.0)  # 20 s of wall time without readings: up to 42 s of sim time is expected
    assert not clock.admit(200_000, 20.1)
