"""The sim's pace per frame (sim/flight.py frame_pace): real time at its factor, lockstep as fast as the companion
answers or under its cap, and never faster than the catch-up speed while flying around a companion that missed
a deadline."""

from dualnav.sim.flight import CATCH_UP_SPEED, frame_pace


def test_real_time_keeps_its_factor_whatever_happens():
    assert frame_pace("realtime", 3.0, None, flying_around=False) == 3.0
    assert frame_pace("realtime", 3.0, 2.0, flying_around=True) == 3.0


def test_lockstep_is_unpaced_or_capped():
    assert frame_pace("lockstep", 1.0, None, flying_around=False) is None
    assert frame_pace("lockstep", 1.0, 10.0, flying_around=False) == 10.0


def test_flying_around_a_missed_deadline_slows_to_the_catch_up_speed():
    assert frame_pace("lockstep", 1.0, None, flying_around=True) == CATCH_UP_SPEED
    assert frame_pace("lockstep", 1.0, 100.0, flying_around=True) == CATCH_UP_SPEED
    assert frame_pace("lockstep", 1.0, 2.0, flying_around=True) == 2.0  # a lower cap stands
