"""The simhub's odometry history: what a returning agent missed, in Missed messages."""

from __future__ import annotations

import pytest

from protocol.messages import MAX_MISSED_STEPS, Missed, Odometry, decode
from simhub.history import OdometryHistory

TEAM = ("r1", "r2")


def _odometry(step: int) -> list[Odometry]:
    return [Odometry(r, 0.05 * (step + 1), step, 0.1 * i + step * 1e-3, -0.2 * i, 0.05, 0) for i, r in enumerate(TEAM)]


def test_the_steps_after_the_last_estimate_come_in_messages_of_at_most_the_limit():
    history = OdometryHistory(TEAM, capacity=3000)
    for k in range(2600):
        history.record(k, _odometry(k))
    missed = history.missed("r2", 99)
    assert [m.first_step for m in missed] == [100, 100 + MAX_MISSED_STEPS, 100 + 2 * MAX_MISSED_STEPS]
    assert sum(len(m.controls) for m in missed) == 2500
    again = [decode(m.encode()) for m in missed]  # each fits on the wire
    assert again == missed and all(isinstance(m, Missed) and m.sender == "r2" for m in again)
    o = _odometry(1234)[1]
    assert missed[1].controls[1234 - missed[1].first_step] == (o.stamp_s, o.v_mps, o.omega_radps, o.dt_s)
    assert history.missed("r1", 2599) == []  # it missed nothing


def test_only_the_last_capacity_steps_are_kept():
    history = OdometryHistory(TEAM, capacity=50)
    for k in range(200):
        history.record(k, _odometry(k))
    (m,) = history.missed("r1", -1)
    assert m.first_step == 150 and len(m.controls) == 50 and m.controls[-1][0] == pytest.approx(0.05 * 200)


def test_steps_are_recorded_in_order():
    history = OdometryHistory(TEAM)
    history.record(0, _odometry(0))
    with pytest.raises(ValueError, match="recorded after"):
        history.record(2, _odometry(2))
