"""The simulated world: determinism, the stationary robot, borders, sensors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.models import range_bearing
from protocol.messages import Detection, decode
from simhub.config import ConfigError, ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import truth_array


def _stream_bytes(scenario) -> list[bytes]:
    return [m.encode() for m in scenario.messages()]


def test_same_seed_gives_the_identical_stream():
    cfg = dataclasses.replace(ScenarioConfig(), steps=200)
    assert _stream_bytes(simulate(cfg, 4)) == _stream_bytes(simulate(cfg, 4))
    assert _stream_bytes(simulate(cfg, 4)) != _stream_bytes(simulate(cfg, 5))


def test_stream_survives_encode_decode(short_scenario):
    for msg in short_scenario.messages():
        assert decode(msg.encode()) == msg


def test_stream_order_and_stamps(short_scenario):
    sc = short_scenario
    assert [p.sender for p in sc.priors] == list(sc.team)
    for k, step in enumerate(sc.steps):
        assert step.tick.step == k
        assert step.tick.stamp_s == pytest.approx((k + 1) * sc.config.dt_s)
        assert [o.sender for o in step.odometry] == list(sc.team)
        assert [t.sender for t in step.truth] == list(sc.team)
        assert all(m.step == k and m.stamp_s == step.tick.stamp_s for m in step.odometry + step.detections + step.truth)


def test_stationary_robot_stands_still_and_reads_zero(short_scenario):
    sc = short_scenario
    prev = {t.sender: t for t in sc.initial_truth}
    for step in sc.steps:
        still = step.tick.stationary
        now = {t.sender: t for t in step.truth}
        assert (now[still].x_m, now[still].y_m, now[still].yaw_rad) == (prev[still].x_m, prev[still].y_m, prev[still].yaw_rad)
        odo = next(o for o in step.odometry if o.sender == still)
        assert (odo.v_mps, odo.omega_radps) == (0.0, 0.0)
        for rid in sc.team:
            if rid != still:
                assert (now[rid].x_m, now[rid].y_m) != (prev[rid].x_m, prev[rid].y_m)
        prev = now


def test_detections_are_nested_across_p():
    """The same seed at a larger p keeps every detection of the smaller p."""
    base = dataclasses.replace(ScenarioConfig(), steps=150)
    low = simulate(dataclasses.replace(base, p=0.2), 9)
    high = simulate(dataclasses.replace(base, p=0.6), 9)
    key = lambda d: (d.step, d.sender, d.target)  # noqa: E731
    low_set = {key(d): d for s in low.steps for d in s.detections if d.target.startswith("r")}
    high_set = {key(d): d for s in high.steps for d in s.detections if d.target.startswith("r")}
    assert set(low_set) < set(high_set)
    assert all(low_set[k] == high_set[k] for k in low_set)
    assert np.array_equal(truth_array(low), truth_array(high))


def test_detection_rate_and_noise_match_config():
    cfg = dataclasses.replace(ScenarioConfig(), steps=400, p=0.3, landmark_p=0.5)
    sc = simulate(cfg, 2)
    truth = {(t.step, t.sender): t for s in sc.steps for t in s.truth}
    rob = [d for s in sc.steps for d in s.detections if d.target in sc.team]
    lm = [d for s in sc.steps for d in s.detections if d.target in sc.landmarks]
    assert len(rob) / (400 * 20) == pytest.approx(0.3, abs=0.02)
    assert len(lm) / (400 * 5 * 4) == pytest.approx(0.5, abs=0.02)
    res_r, res_b = [], []
    for d in rob:
        o, t = truth[(d.step, d.sender)], truth[(d.step, d.target)]
        from agent.models import Pose, wrap_angle_rad

        rb = range_bearing(Pose(o.x_m, o.y_m, o.yaw_rad), t.x_m, t.y_m)
        res_r.append(d.range_m - rb.range_m)
        res_b.append(wrap_angle_rad(d.bearing_rad - rb.bearing_rad))
    assert np.std(res_r) == pytest.approx(0.01, rel=0.05)
    assert np.std(res_b) == pytest.approx(0.01, rel=0.05)
    assert abs(np.mean(res_r)) < 0.001


def test_robots_stay_inside_the_area():
    cfg = dataclasses.replace(ScenarioConfig(), steps=4000, omega_std_radps=0.05)
    for seed in range(3):
        t = truth_array(simulate(cfg, seed))
        assert np.all(np.abs(t[..., :2]) <= 5.0), np.abs(t[..., :2]).max()
    # Without the border policy, near-straight paths leave it.
    free = dataclasses.replace(cfg, border="none", init_pos_std_m=1.0)
    assert np.abs(truth_array(simulate(free, 0))[..., :2]).max() > 5.0


def test_steering_shows_in_the_odometry():
    cfg = dataclasses.replace(ScenarioConfig(), steps=3000, omega_std_radps=0.01, sigma_omega_radps=0.0)
    sc = simulate(cfg, 1)
    turns = [o.omega_radps for s in sc.steps for o in s.odometry]
    assert max(abs(w) for w in turns) == pytest.approx(cfg.max_turn_radps)


def test_sensor_range_and_field_of_view():
    cfg = dataclasses.replace(ScenarioConfig(), steps=200, p=1.0, max_range_m=4.0, fov_deg=90.0)
    sc = simulate(cfg, 3)
    dets = [d for s in sc.steps for d in s.detections]
    assert dets
    # 3 sigma of noise around the limits.
    assert max(d.range_m for d in dets) <= 4.0 + 0.05
    assert max(abs(d.bearing_rad) for d in dets) <= math.radians(45) + 0.05
    unlimited = simulate(dataclasses.replace(cfg, max_range_m=0.0, fov_deg=360.0), 3)
    assert sum(len(s.detections) for s in unlimited.steps) > 2 * len(dets)


def test_per_step_turn_rate_law():
    cfg = dataclasses.replace(ScenarioConfig(), steps=50, omega_law="per-step", border="none", sigma_omega_radps=0.0)
    sc = simulate(cfg, 0)
    moving = [o.omega_radps for s in sc.steps for o in s.odometry if o.sender != s.tick.stationary]
    assert len(set(moving)) == len(moving)


@pytest.mark.parametrize(
    "change",
    [dict(robots=0), dict(p=1.5), dict(dt_s=0.0), dict(omega_law="x"), dict(fov_deg=0.0),
     dict(border_margin_m=6.0), dict(range_std_m=0.0), dict(sigma_v_mps=math.nan)],
)
def test_bad_config_is_a_config_error(change):
    with pytest.raises(ConfigError):
        dataclasses.replace(ScenarioConfig(), **change)


@pytest.mark.parametrize("change, setting", [
    (dict(v_mps=150.0, border="none"), "v_mps"), (dict(v_mps=99.0, sigma_v_mps=0.2, border="none"), "v_mps"),
    (dict(omega_std_radps=20.0), "omega_std_radps"), (dict(max_turn_radps=150.0), "omega_std_radps"),
    (dict(dt_s=601.0), "dt_s")])
def test_a_scenario_whose_odometry_the_protocol_would_refuse_is_a_config_error(change, setting):
    """Else the swarm's agents would refuse every step's Sensors, and the run would stall."""
    with pytest.raises(ConfigError, match="the protocol's bound") as caught:
        dataclasses.replace(ScenarioConfig(), **change)
    assert caught.value.setting == setting
    dataclasses.replace(ScenarioConfig(), v_mps=90.0, omega_std_radps=9.0, border="none")  # within it


def test_a_run_longer_than_the_stationary_schedule_is_a_config_error():
    """Else the simhub would fail at the schedule's end, some 14 hours into a run of one-step periods."""
    from protocol.schedule import MAX_PERIODS

    with pytest.raises(ConfigError, match="the stationary schedule's length") as caught:
        dataclasses.replace(ScenarioConfig(), steps=MAX_PERIODS + 1, period_steps=1)
    assert caught.value.setting == "steps"
    dataclasses.replace(ScenarioConfig(), steps=MAX_PERIODS, period_steps=1)  # within it


def test_detection_messages_are_valid(short_scenario):
    for step in short_scenario.steps:
        for d in step.detections:
            assert isinstance(d, Detection)
            assert d.sender != d.target
            assert d.range_m >= 0


def test_simhub_publishes_the_stationary_robot_first_then_the_team_in_order(short_scenario):
    from simhub.process import sensors_in_publish_order

    for step in short_scenario.steps[:50]:
        order = [m.sender for m in sensors_in_publish_order(step)]
        still = step.tick.stationary
        assert order == [still] + [r for r in short_scenario.team if r != still]
        # The same messages as the stream's, only reordered.
        assert sorted(sensors_in_publish_order(step), key=lambda m: m.sender) == \
            sorted(step.sensors(), key=lambda m: m.sender)
