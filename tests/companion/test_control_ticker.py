"""The control ticker: ticks every control period of reading time, once the readings of that instant are in,
learning which streams send one at a tick from the readings' own timestamps."""

import pytest

from dualnav.companion.control_ticker import ControlTicker, expected_at


def feed(ticker, stream, stamps_ms):
    for t in stamps_ms:
        ticker.reading(stream, t)


def test_expected_at_whole_periods_within_a_millisecond_per_period():
    assert expected_at(1000, 900, 100) and expected_at(1000, 500, 100)
    assert not expected_at(1000, 950, 100)  # half a period: not due
    assert expected_at(1000, 667, 333)  # 3 Hz in whole milliseconds: 333/334 ms apart
    assert expected_at(1000, 0, 333)  # three periods, 1 ms off
    assert not expected_at(1000, 0, 330)  # three periods, 10 ms off
    assert expected_at(1000, 1000, 100) and expected_at(1000, 1200, 100)  # already in
    assert expected_at(1000, -1, None)  # unknown period: expected


def test_the_first_tick_waits_for_both_sensors():
    ticker = ControlTicker(1000)
    ticker.reading("altimeter", 0)
    assert not ticker.complete(0)
    assert not ticker.due(0, wall_s=10.0)
    ticker.reading("velocity", 0)
    assert ticker.due(0, wall_s=10.0)
    ticker.ticked(0)
    assert ticker.next_ms == 1000 and ticker.waiting_since is None


def test_streams_learnt_from_their_stamps_decide_completeness():
    ticker = ControlTicker(1000)
    feed(ticker, "altimeter", range(0, 1000, 100))  # 10 Hz
    feed(ticker, "velocity", range(0, 1000, 500))  # 2 Hz
    assert ticker.period_ms_of("altimeter") == 100 and ticker.period_ms_of("velocity") == 500
    ticker.reading("altimeter", 1000)
    assert not ticker.complete(1000)  # velocity's reading at 1000 is due
    ticker.reading("velocity", 1000)
    assert ticker.complete(1000)


def test_a_stream_slower_than_the_control_period_is_waited_for_only_when_it_is_due():
    ticker = ControlTicker(1000)
    feed(ticker, "altimeter", range(0, 3001, 100))
    feed(ticker, "velocity", [0, 2000])  # 0.5 Hz
    assert ticker.complete(3000)  # velocity is not due at 3 s
    assert not ticker.complete(4000)  # but at 4 s


def test_a_lost_reading_lengthens_one_interval_only():
    ticker = ControlTicker(1000)
    feed(ticker, "altimeter", [0, 100, 300, 400, 500])  # 200 lost
    assert ticker.period_ms_of("altimeter") == 100


def test_an_incomplete_tick_is_decided_after_the_wait():
    ticker = ControlTicker(1000, wait_s=0.25)
    feed(ticker, "altimeter", range(0, 1001, 100))
    feed(ticker, "velocity", range(0, 901, 100))  # its reading of 1000 was lost
    ticker.next_ms = 1000
    assert not ticker.due(1000, wall_s=5.0)
    assert not ticker.due(1000, wall_s=5.2)
    assert ticker.due(1000, wall_s=5.26)


def test_a_reading_past_the_tick_decides_it_at_once():
    ticker = ControlTicker(1000)
    feed(ticker, "altimeter", range(0, 1101, 100))
    feed(ticker, "velocity", range(0, 901, 100))
    ticker.next_ms = 1000
    assert ticker.due(1100, wall_s=0.0)  # the vehicle's clock is past the tick: nothing more is coming for it
    ticker.ticked(1100)
    assert ticker.next_ms == 2000


def test_restart_decides_the_tick_at_or_before_the_resumption():
    ticker = ControlTicker(1000)
    ticker.restart(12_345)
    assert ticker.next_ms == 12_000


def test_stale_stamps_do_not_shorten_the_period():
    ticker = ControlTicker(1000)
    feed(ticker, "altimeter", [0, 100, 200, 150, 200, 300])
    assert ticker.period_ms_of("altimeter") == 100


def test_a_non_positive_period_is_refused():
    with pytest.raises(ValueError, match="control period"):
        ControlTicker(0)
