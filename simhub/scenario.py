"""The paper's world as a stream of protocol messages.

Step k covers the interval (k dt, (k+1) dt]. Its messages, in publish order:

1. ``Tick``: the step, its end stamp and the stationary robot.
2. ``Odometry`` of every robot over the interval (the stationary robot's
   wheels stand still and read exactly zero), with its count of detections.
3. ``Detection`` of robots and landmarks, made at the end of the interval.
4. ``Truth`` of every robot at the end of the interval.

Before step 0 the stream holds each robot's ``Prior`` and initial ``Truth``.
The same (config, seed) gives the identical stream. Each random quantity
draws from its own child generator, so changing p changes which detections
happen but not the motion, and the detections at p = 0.2 are a subset of
those at p = 0.5.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from agent.models import Pose, motion_step, range_bearing, rowmajor_of, wrap_angle_rad
from protocol.messages import Detection, Message, Odometry, Prior, Sensors, Tick, Truth
from protocol.ids import SIMHUB
from protocol.schedule import Schedule
from simhub.config import ScenarioConfig, landmark_ids
from simhub.world import sensor_sees, steer_turn_rate_radps

# Child generators, by purpose. Appending a purpose keeps old streams intact.
_STREAMS = ("init_truth", "init_error", "omega", "odometry", "robot_detections", "landmark_detections")
_MAX_INIT_DRAWS = 10_000


def landmark_positions(config: ScenarioConfig) -> dict[str, tuple[float, float]]:
    """Known landmarks: id -> (x_m, y_m), at the area's corners."""
    hw, hh = 0.5 * config.area_width_m, 0.5 * config.area_height_m
    corners = ((-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh))
    return dict(zip(landmark_ids(config), corners))


@dataclass(frozen=True)
class StepEvents:
    tick: Tick
    odometry: tuple[Odometry, ...]
    detections: tuple[Detection, ...]
    truth: tuple[Truth, ...]

    def messages(self) -> Iterator[Message]:
        yield self.tick
        yield from self.odometry
        yield from self.detections
        yield from self.truth

    def sensors(self, sent_s: float = 0.0) -> list[Sensors]:
        """Each robot's odometry and detections of this step as one message, in team order."""
        mine: dict[str, list[Detection]] = {o.sender: [] for o in self.odometry}
        for d in self.detections:
            mine[d.sender].append(d)
        return [Sensors.bundle(o, mine[o.sender], sent_s) for o in self.odometry]


@dataclass(frozen=True)
class Scenario:
    config: ScenarioConfig
    seed: int
    team: tuple[str, ...]
    landmarks: dict[str, tuple[float, float]]
    priors: tuple[Prior, ...]
    initial_truth: tuple[Truth, ...]
    steps: tuple[StepEvents, ...]

    @property
    def schedule(self) -> Schedule:
        return self.config.schedule(self.seed)

    def messages(self) -> Iterator[Message]:
        yield from self.priors
        yield from self.initial_truth
        for step in self.steps:
            yield from step.messages()


def _initial_positions(config: ScenarioConfig, rng: np.random.Generator) -> np.ndarray:
    """True initial x, y: std * randn, redrawn until inside the area's margin."""
    n = config.robots
    xy = rng.standard_normal((n, 2)) * config.init_pos_std_m
    if config.border == "none":
        return xy
    limit = np.array([0.5 * config.area_width_m, 0.5 * config.area_height_m]) - config.border_margin_m
    for i in range(n):
        draws = 0
        while np.any(np.abs(xy[i]) > limit):
            draws += 1
            if draws > _MAX_INIT_DRAWS:
                xy[i] = np.clip(xy[i], -limit, limit)
                break
            xy[i] = rng.standard_normal(2) * config.init_pos_std_m
    return xy


def simulate(config: ScenarioConfig, seed: int) -> Scenario:
    """Generate the whole event stream of one seeded run, in memory."""
    header, steps = open_stream(config, seed)
    return dataclasses.replace(header, steps=tuple(steps))


def open_stream(config: ScenarioConfig, seed: int) -> tuple[Scenario, Iterator[StepEvents]]:
    """The run's header (team, priors, initial truth) and its steps, generated lazily.

    The simhub publishes from the iterator, so a long run never sits in memory.
    """
    rngs = dict(zip(_STREAMS, (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(_STREAMS)))))
    team = config.team
    landmarks = landmark_positions(config)
    n = len(team)
    dt = config.dt_s

    xy0 = _initial_positions(config, rngs["init_truth"])
    yaw0 = rngs["init_truth"].standard_normal(n) * config.init_yaw_std_rad
    truth = [Pose(float(xy0[i, 0]), float(xy0[i, 1]), wrap_angle_rad(float(yaw0[i]))) for i in range(n)]
    err = rngs["init_error"].standard_normal((n, 3)) * np.array(
        [config.init_err_pos_std_m, config.init_err_pos_std_m, config.init_err_yaw_std_rad]
    )
    var_p = config.init_err_pos_std_m**2
    var_t = config.init_err_yaw_std_rad**2
    prior_cov = rowmajor_of((var_p, 0.0, 0.0, var_p, 0.0, var_t))
    priors = tuple(
        Prior(team[i], 0.0, 0, truth[i].x_m + float(err[i, 0]), truth[i].y_m + float(err[i, 1]),
              wrap_angle_rad(truth[i].yaw_rad + float(err[i, 2])), prior_cov)
        for i in range(n)
    )
    initial_truth = tuple(Truth(team[i], 0.0, 0, *truth[i]) for i in range(n))

    omega_nominal = rngs["omega"].standard_normal(n) * config.omega_std_radps
    lm_items = list(landmarks.items())
    p_lm = config.effective_landmark_p
    header = Scenario(config, seed, team, landmarks, priors, initial_truth, ())
    return header, _steps(config, config.schedule(seed), truth, omega_nominal, rngs, lm_items, p_lm)


def _steps(
    config: ScenarioConfig,
    schedule: Schedule,
    truth: list[Pose],
    omega_nominal: np.ndarray,
    rngs: dict[str, np.random.Generator],
    lm_items: list[tuple[str, tuple[float, float]]],
    p_lm: float,
) -> Iterator[StepEvents]:
    team = schedule.team
    n = len(team)
    dt = config.dt_s
    hw, hh = 0.5 * config.area_width_m, 0.5 * config.area_height_m
    for k in range(config.steps):
        stamp = (k + 1) * dt
        still = schedule.stationary_at(k)
        if config.omega_law == "per-step":
            omega_nominal = rngs["omega"].standard_normal(n) * config.omega_std_radps
        odo_noise = rngs["odometry"].standard_normal((n, 2))
        controls: list[tuple[float, float]] = []  # measured (v, omega) per robot
        for i, rid in enumerate(team):
            if rid == still:
                controls.append((0.0, 0.0))
                continue
            omega = float(omega_nominal[i])
            if config.border == "steer":
                omega = steer_turn_rate_radps(truth[i], omega, hw, hh, config.border_margin_m, config.max_turn_radps)
            truth[i] = motion_step(truth[i], config.v_mps, omega, dt).pose
            controls.append(
                (
                    config.v_mps + config.sigma_v_mps * float(odo_noise[i, 0]),
                    omega + config.sigma_omega_radps * float(odo_noise[i, 1]),
                )
            )
        detections: list[Detection] = []
        # Draw for every pair every step, so the streams stay aligned across p.
        u_rob = rngs["robot_detections"].random((n, n))
        n_rob = rngs["robot_detections"].standard_normal((n, n, 2))
        for i, obs in enumerate(team):
            for j, tgt in enumerate(team):
                if i == j or u_rob[i, j] >= config.p:
                    continue
                d = _detect(config, truth[i], truth[j].x_m, truth[j].y_m, obs, tgt, stamp, k, n_rob[i, j])
                if d is not None:
                    detections.append(d)
        if lm_items:
            u_lm = rngs["landmark_detections"].random((n, len(lm_items)))
            n_lm = rngs["landmark_detections"].standard_normal((n, len(lm_items), 2))
            for i, obs in enumerate(team):
                for m, (lid, (lx, ly)) in enumerate(lm_items):
                    if u_lm[i, m] >= p_lm:
                        continue
                    d = _detect(config, truth[i], lx, ly, obs, lid, stamp, k, n_lm[i, m])
                    if d is not None:
                        detections.append(d)
        per_observer = {rid: 0 for rid in team}
        for d in detections:
            per_observer[d.sender] += 1
        odometry = tuple(
            Odometry(rid, stamp, k, v, w, dt, per_observer[rid]) for rid, (v, w) in zip(team, controls)
        )
        yield StepEvents(
            tick=Tick(SIMHUB, stamp, k, dt, still),
            odometry=odometry,
            detections=tuple(detections),
            truth=tuple(Truth(team[i], stamp, k, *truth[i]) for i in range(n)),
        )


def _detect(
    config: ScenarioConfig,
    observer: Pose,
    target_x_m: float,
    target_y_m: float,
    observer_id: str,
    target_id: str,
    stamp_s: float,
    step: int,
    noise: np.ndarray,
) -> Detection | None:
    try:
        rb = range_bearing(observer, target_x_m, target_y_m)
    except ValueError:
        return None  # coincident positions: no bearing exists
    if not sensor_sees(rb.range_m, rb.bearing_rad, config.max_range_m, config.fov_deg):
        return None
    range_m = max(0.0, rb.range_m + config.range_std_m * float(noise[0]))
    bearing_rad = wrap_angle_rad(rb.bearing_rad + config.bearing_std_rad * float(noise[1]))
    return Detection(observer_id, stamp_s, step, target_id, range_m, bearing_rad)
