"""Section timers of the SLAM loop."""

import time

from spslam.timing import NULL_TIMERS, Timers


def test_sections_accumulate_and_summarise_in_report_order():
    t = Timers()
    for _ in range(3):
        with t.section("map_forward"):
            time.sleep(0.002)
    with t.section("encode"):
        pass
    t.add("custom", 0.5)
    s = t.summary(frames=2)
    assert list(s) == ["encode", "map_forward", "custom"]
    assert s["map_forward"]["calls"] == 3 and s["map_forward"]["s"] >= 0.006
    assert s["custom"]["ms_per_frame"] == 250.0


def test_a_section_that_raises_is_still_counted():
    t = Timers()
    try:
        with t.section("selection"):
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    assert t.calls == {"selection": 1}


def test_state_dict_round_trip_and_null_timers():
    t = Timers()
    t.add("encode", 1.25)
    u = Timers()
    u.load_state_dict(t.state_dict())
    assert u.summary(1) == t.summary(1)
    with NULL_TIMERS.section("encode"):
        pass
    NULL_TIMERS.add("encode", 1.0)
    assert NULL_TIMERS.seconds == {} and NULL_TIMERS.calls == {}
