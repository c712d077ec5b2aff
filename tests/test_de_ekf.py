"""DE-EKF's invariants (docs/design.md): fused at most once, near to far, no
cycles, and a stationary robot that does not change."""

from __future__ import annotations

import dataclasses
from collections import Counter, defaultdict

import numpy as np
import pytest

from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from agent.ordering import may_fuse
from swarmloc.eval.methods import FusionEvent, robot_detections_by_observer, run_de_ekf


@pytest.fixture(scope="module", params=[0.2, 1.0])
def traced(request):
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=400, p=request.param), seed=11)
    events: list[FusionEvent] = []
    result = run_de_ekf(sc, trace=events.append)
    return sc, result, events


def test_each_measurement_is_decided_once_and_fused_at_most_once(traced):
    sc, result, events = traced
    detections = Counter((d.step, d.sender, d.target) for s in sc.steps for d in s.detections if d.target in sc.team)
    decided = Counter((e.step, e.observer, e.target) for e in events)
    assert decided == detections
    assert max(decided.values()) == 1
    fused = sum(e.outcome == "fused" for e in events)
    assert fused == sum(result.fused.values()) > 0
    assert sum(e.outcome == "gated" for e in events) == sum(result.gated.values())
    assert sum(e.outcome == "skipped" for e in events) == sum(result.skipped.values()) > 0


def test_only_detections_that_break_the_order_are_skipped(traced):
    """Skipped: the target ranks after the observer, or the observer stands still.
    Some of those the observer's own detection already showed (``unasked_by_sight``):
    it does not ask. None of them is one the order allows."""
    sc, _, events = traced
    stationary = {s.tick.step: s.tick.stationary for s in sc.steps}
    for e in events:
        allowed = e.observer != stationary[e.step] and may_fuse(e.observer_key, e.target_key, e.target == stationary[e.step])
        assert (e.outcome != "skipped") == allowed
        assert not (e.unasked_by_sight and allowed)
    # The margin is wide: detections the order allows stay far below it.
    allowed_gaps = [e.gap_sigma for e in events if e.outcome != "skipped" and e.target != stationary[e.step]]
    assert max(allowed_gaps) < 3.0 < sc.config.sight_margin_sigma
    refused = sum(e.outcome == "skipped" and e.observer != stationary[e.step] for e in events)
    # Most refusals are seen coming (about 95 % at the default margin of 5 standard deviations).
    assert sum(e.unasked_by_sight for e in events) > 0.8 * refused


def test_information_flows_near_to_far(traced):
    sc, _, events = traced
    stationary = {s.tick.step: s.tick.stationary for s in sc.steps}
    for e in events:
        if e.outcome != "skipped":
            assert e.target == stationary[e.step] or e.target_key < e.observer_key
            assert e.observer != stationary[e.step]


def test_no_robot_fuses_its_own_information_back(traced):
    """Track, within each step, whose information each belief contains."""
    _, _, events = traced
    by_step: dict[int, list[FusionEvent]] = defaultdict(list)
    for e in events:
        by_step[e.step].append(e)
    for step_events in by_step.values():
        contains: dict[str, set[str]] = defaultdict(set)
        for e in step_events:  # in the order the filter decided them
            if e.outcome == "skipped":
                continue
            partner_info = contains[e.target] | {e.target}
            assert e.observer not in partner_info
            contains[e.observer] |= partner_info


def test_corrections_happen_in_order_of_distance(traced):
    """Within a step the anchor's detections come first, then the observers
    by rising distance to the anchor."""
    sc, _, events = traced
    stationary = {s.tick.step: s.tick.stationary for s in sc.steps}
    by_step: dict[int, list[FusionEvent]] = defaultdict(list)
    for e in events:
        by_step[e.step].append(e)
    for k, step_events in by_step.items():
        moving = [e.observer_key for e in step_events if e.observer != stationary[k]]
        anchor_positions = [n for n, e in enumerate(step_events) if e.observer == stationary[k]]
        assert anchor_positions == list(range(len(anchor_positions)))
        assert moving == sorted(moving)


def test_stationary_robot_does_not_change_while_it_stands(traced):
    sc, result, _ = traced
    index = {r: i for i, r in enumerate(sc.team)}
    checked = 0
    for k in range(1, len(sc.steps)):
        still = sc.steps[k].tick.stationary
        if sc.steps[k - 1].tick.stationary == still:
            i = index[still]
            assert np.array_equal(result.states[k, i], result.states[k - 1, i])
            checked += 1
    assert checked > 300


def test_detections_by_observer_ignores_landmarks(short_scenario):
    step = next(s for s in short_scenario.steps if any(d.target.startswith("L") for d in s.detections))
    grouped = robot_detections_by_observer(step.detections, short_scenario.team)
    assert all(d.target in short_scenario.team for ds in grouped.values() for d in ds)
