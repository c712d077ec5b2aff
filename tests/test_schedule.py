"""The stationary schedule: a pure function every process computes alone."""

from __future__ import annotations

import subprocess
import sys

import pytest

from protocol.schedule import stationary_robot

TEAM = ("r1", "r2", "r3", "r4", "r5")


def test_constant_within_a_period_and_changes_between():
    k = 100
    for q in range(200):
        owners = {stationary_robot(3, s, TEAM, k) for s in range(q * k, (q + 1) * k)}
        assert len(owners) == 1
        if q:
            assert owners != {stationary_robot(3, q * k - 1, TEAM, k)}


def test_every_robot_serves_and_seeds_differ():
    picks = [stationary_robot(0, q * 10, TEAM, 10) for q in range(500)]
    assert set(picks) == set(TEAM)
    counts = [picks.count(r) for r in TEAM]
    assert min(counts) > 60  # about 100 each: no robot is starved
    other = [stationary_robot(1, q * 10, TEAM, 10) for q in range(500)]
    assert picks != other


def test_order_of_calls_does_not_matter():
    late_first = [stationary_robot(5, s, TEAM, 7) for s in (9000, 5, 700, 0)]
    stationary_robot.__globals__["_PICKS"].clear()
    early_first = [stationary_robot(5, s, TEAM, 7) for s in (0, 700, 5, 9000)]
    assert late_first == [early_first[3], early_first[2], early_first[1], early_first[0]]


def test_same_in_another_process():
    code = "from protocol.schedule import stationary_robot as f; print([f(11, s, ('a','b','c'), 3) for s in range(60)])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == str([stationary_robot(11, s, ("a", "b", "c"), 3) for s in range(60)])


def test_single_robot_team():
    assert stationary_robot(0, 123, ("solo",), 10) == "solo"


def test_the_schedule_value_is_the_function_and_knows_its_periods():
    from protocol.schedule import Schedule

    s = Schedule(3, TEAM, 10)
    assert [s.stationary_at(k) for k in range(200)] == [stationary_robot(3, k, TEAM, 10) for k in range(200)]
    assert [s.period_of(k) for k in (0, 9, 10, 25)] == [0, 0, 1, 2]
    with pytest.raises(ValueError):
        Schedule(3, TEAM, 0)
    with pytest.raises(ValueError):
        Schedule(3, (), 10)


def test_a_step_past_the_schedules_last_period_is_an_error_not_a_hash_of_every_period_before_it():
    from protocol.schedule import MAX_PERIODS, stationary_robot

    team = ("a", "b", "c")
    with pytest.raises(ValueError, match="past the schedule's 1000000"):
        stationary_robot(0, MAX_PERIODS * 100, team, 100)
    assert stationary_robot(0, 10**5 * 100, team, 100) in team  # a long run's period is still computed
