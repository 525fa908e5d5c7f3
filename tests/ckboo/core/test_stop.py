"""Stopping criteria: validation, kinds, counting, and the wall limit a sub-search inherits."""

import math
import time

import pytest

from ckboo.core.stop import Stop, StopError


def test_kinds_and_labels():
    assert Stop().kind == "none"
    assert Stop(time_limit_s=2).kind == "time"
    assert Stop(max_stall=10).kind == "work"
    assert Stop(max_stall=10, time_limit_s=5).kind == "work"  # the wall limit is then a cap
    assert Stop(deterministic_time=5).label() == "dtime 5"
    assert Stop(max_stall=3, time_limit_s=5).label() == "stall 3, 5 s cap"
    assert Stop.from_dict({"max_stall": 3}).as_dict() == {"max_stall": 3}


@pytest.mark.parametrize("bad", [{"time_limit_s": 0}, {"time_limit_s": math.inf},
                                 {"max_stall": -1}, {"max_iterations": 2.5},
                                 {"deterministic_time": "5"}, {"max_stall": True}])
def test_bad_values_name_field_and_value(bad):
    field, value = next(iter(bad.items()))
    with pytest.raises(StopError, match=field) as info:
        Stop(**bad)
    assert repr(value) in str(info.value)


def test_unknown_field_is_named():
    with pytest.raises(StopError, match=r"unknown field\(s\) \['max_kicks'\]"):
        Stop.from_dict({"max_kicks": 3}, "sweep.toml")


def test_tracker_counts_stall_and_iterations():
    t = Stop(max_stall=2, max_iterations=10).start()
    assert not t(5.0)  # improvement: stall 0
    assert not t(5.0)  # stall 1
    assert t(5.0)  # stall 2: stop
    assert t.stopped_by == "stall" and t.iterations == 3
    t = Stop(max_iterations=3).start()
    assert [t(10.0 - k) for k in range(3)] == [False, False, True]
    assert t.stopped_by == "iterations"


def test_child_never_outlives_the_parent():
    parent = Stop(time_limit_s=0.2).start()
    child = parent.child(Stop(max_stall=1000))
    assert child.stop.time_limit_s <= 0.2 and child.stop.max_stall == 1000
    time.sleep(0.25)
    assert child.out_of_time() and parent.out_of_time()
    free = Stop().start().child(Stop(max_stall=5))
    assert free.stop.time_limit_s is None
