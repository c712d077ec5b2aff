"""A real log as a source: its settings, and its inputs in time order.

The replay gives each robot what its own sensors gave it, at their stamps:
odometry samples (irregular dt, duplicates, gaps) and camera frames (several
detections at one stamp). Inputs are ordered by stamp; at equal stamps
odometry comes before detections, then robots in team order. A robot starts
at its first odometry stamp where truth is known, from that true pose (or
the log's initial estimate of it, ``simhub.mrclam``) with the stated
initial covariance; its inputs before then are counted and left out. Truth
is for the evaluator and the viewer only.
"""

from __future__ import annotations

import json
import math
import operator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from agent.anchors import ANCHOR_POLICIES
from agent.ekf import CHI2_2DOF_999
from agent.filter import ControlNoise, MeasurementNoise
from agent.models import Cov3, Pose
from agent.timeline import FRAME, MOTION

if TYPE_CHECKING:  # the log's reader is numpy's: the settings, which every command's flags name, are not
    from simhub.mrclam import MrclamLog

SOURCE_PREFIX = "mrclam:"
MAX_ODOMETRY_DELAY_S = 2.0  # a robot that answers its commands later than this is not a delay to model


class ReplayError(ValueError):
    """Settings a replay cannot run with."""


@dataclass(frozen=True)
class ReplayConfig:
    """How a log is replayed and estimated. The defaults are physical, not tuned
    to one log: ``docs/design.md`` ("Real logs") gives the reasons."""

    anchors: str = "landmarks"
    until_s: float | None = None  # replay only the first seconds of the log
    blind: tuple[str, ...] = ()  # robots whose landmark detections are withheld
    # Control noise as white-noise densities: state noise grows with dt, not with
    # the sample rate (67 Hz or 8 Hz alike), and never vanishes on zero odometry.
    density_v_m2ps: float = 1e-4  # 1 cm per sqrt(s): 15 % of a typical 0.065 m/s
    density_omega_rad2ps: float = 1e-3  # 0.03 rad per sqrt(s): 20 % of a typical 0.15 rad/s
    # Range noise grows with range; bearing noise is flat.
    range_std_m: float = 0.02
    range_std_per_m: float = 0.035
    bearing_std_rad: float = 0.01
    gate_nis: float = CHI2_2DOF_999
    # The initial belief: truth (or the log's initial estimate) at the robot's first odometry stamp,
    # with this spread.
    initial_std_m: float = 0.02
    initial_yaw_std_rad: float = 0.02
    # How much later than its stamp a robot moves as its odometry says: a commanded velocity
    # leads the motion it commands (``swarmloc calibrate`` measures it against truth).
    odometry_delay_s: float = 0.0
    # Where the evaluation samples the estimates, and the TUM files are written.
    sample_period_s: float = 0.1

    def __post_init__(self) -> None:
        if self.anchors not in ANCHOR_POLICIES:
            raise ReplayError(f"anchors must be one of {', '.join(ANCHOR_POLICIES)}, got {self.anchors!r}")
        if self.until_s is not None and not (math.isfinite(self.until_s) and self.until_s > 0):
            raise ReplayError(f"until_s must be a number > 0, got {self.until_s}")
        for name in ("density_v_m2ps", "density_omega_rad2ps", "range_std_m", "bearing_std_rad", "gate_nis",
                     "initial_std_m", "initial_yaw_std_rad", "sample_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ReplayError(f"{name} must be a number > 0, got {value}")
        if not (math.isfinite(self.odometry_delay_s) and 0.0 <= self.odometry_delay_s <= MAX_ODOMETRY_DELAY_S):
            raise ReplayError(f"odometry_delay_s must be a number from 0 to {MAX_ODOMETRY_DELAY_S} s, "
                              f"got {self.odometry_delay_s}")

    def control_noise(self) -> ControlNoise:
        return ControlNoise("density", density_v_m2ps=self.density_v_m2ps,
                            density_omega_rad2ps=self.density_omega_rad2ps)

    def measurement_noise(self) -> MeasurementNoise:
        return MeasurementNoise(self.range_std_m, self.bearing_std_rad, self.range_std_per_m)

    def initial_cov(self) -> Cov3:
        s2, y2 = self.initial_std_m ** 2, self.initial_yaw_std_rad ** 2
        return (s2, 0.0, 0.0, s2, 0.0, y2)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["blind"] = list(self.blind)
        return out


# The settings of the time-stamped filter a --filter-config file may give.
FILTER_SETTINGS = ("density_v_m2ps", "density_omega_rad2ps", "range_std_m", "range_std_per_m", "bearing_std_rad",
                   "gate_nis", "initial_std_m", "initial_yaw_std_rad", "odometry_delay_s")


def filter_settings(data: Any, where: str) -> dict[str, float]:
    """A JSON object of FILTER_SETTINGS, each a number; anything else is a ReplayError naming it."""
    if not isinstance(data, dict):
        raise ReplayError(f"{where}: a filter config is a JSON object of settings")
    unknown = sorted(set(data) - set(FILTER_SETTINGS))
    if unknown:
        raise ReplayError(f"{where}: unknown settings {unknown}; known: {', '.join(FILTER_SETTINGS)}")
    out = {}
    for name, value in data.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ReplayError(f"{where}: {name} must be a finite number, got {value!r}")
        out[name] = float(value)
    return out


def read_filter_settings(path: Path) -> dict[str, float]:
    """A --filter-config file's settings; a file that cannot be read, or that is no filter config, is a ReplayError."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from None
    return filter_settings(data, str(path))


def parse_source(text: str) -> str:
    """The folder of a ``mrclam:DIR`` source."""
    if not text.startswith(SOURCE_PREFIX) or not text[len(SOURCE_PREFIX):]:
        raise ReplayError(f"a source is mrclam:DIR (a folder of an MRCLAM log), got {text!r}")
    return text[len(SOURCE_PREFIX):]


ODOMETRY = MOTION
_ORDER = operator.itemgetter(0, 1, 2)  # an input's place: (stamp_s, kind, robot_index)


class Start(NamedTuple):
    stamp_s: float
    pose: Pose


class Input(NamedTuple):
    """One input of one robot: a sample of odometry, or a camera frame."""

    stamp_s: float
    kind: int  # ODOMETRY or FRAME
    robot_index: int  # in the team's order
    v_mps: float  # odometry only (0 for a frame)
    omega_radps: float
    sightings: tuple[tuple[str, float, float], ...]  # frame only: (target, range_m, bearing_rad)


@dataclass
class ReplayInputs:
    team: tuple[str, ...]
    starts: dict[str, Start]  # robots that start; the others have no truth at any odometry stamp
    inputs: list[Input]
    end_s: float  # the last stamp of any input
    before_start: dict[str, int]  # inputs of each robot before its start, left out
    withheld: dict[str, int]  # landmark detections withheld from blind robots


def _frames(sightings: list, blind: bool, withheld: list[int]) -> list[tuple[float, tuple]]:
    """Detections grouped by stamp (a camera frame each)."""
    frames: list[tuple[float, list]] = []
    for s in sightings:
        if blind and s.target.startswith("lm"):
            withheld[0] += 1
            continue
        if frames and frames[-1][0] == s.stamp_s:
            frames[-1][1].append((s.target, s.range_m, s.bearing_rad))
        else:
            frames.append((s.stamp_s, [(s.target, s.range_m, s.bearing_rad)]))
    return [(t, tuple(rows)) for t, rows in frames]


def replay_inputs(log: MrclamLog, config: ReplayConfig) -> ReplayInputs:
    """Every robot's inputs in the replay's order, each robot from its start."""
    unknown = [r for r in config.blind if r not in log.team]
    if unknown:
        raise ReplayError(f"blind robot(s) {unknown} are not in the log's team {list(log.team)}")
    if config.odometry_delay_s:
        log = log.odometry_later(config.odometry_delay_s)
    if config.until_s is not None:
        log = log.until(config.until_s)
    starts: dict[str, Start] = {}
    inputs: list[Input] = []
    before: dict[str, int] = {}
    withheld: dict[str, int] = {}
    for index, rid in enumerate(log.team):
        start = None
        for sample in log.odometry[rid]:
            pose = log.truth[rid].at(sample.stamp_s)
            if pose is not None:
                start = Start(sample.stamp_s, log.initial_estimates.get(rid, pose))
                break
        n_before = 0
        count = [0]
        if start is not None:
            starts[rid] = start
            for s in log.odometry[rid]:
                if s.stamp_s < start.stamp_s:
                    n_before += 1
                else:
                    inputs.append(Input(s.stamp_s, ODOMETRY, index, s.v_mps, s.omega_radps, ()))
            for stamp_s, rows in _frames(log.detections[rid], rid in config.blind, count):
                if stamp_s < start.stamp_s:
                    n_before += len(rows)
                else:
                    inputs.append(Input(stamp_s, FRAME, index, 0.0, 0.0, rows))
        else:
            n_before = len(log.odometry[rid]) + len(log.detections[rid])
        before[rid] = n_before
        withheld[rid] = count[0]
    inputs.sort(key=_ORDER)
    end_s = inputs[-1].stamp_s if inputs else 0.0
    return ReplayInputs(log.team, starts, inputs, end_s, before, withheld)


class Round(NamedTuple):
    """One round of a lockstep replay: each robot's inputs, in order, up to and
    including a frame that sees a teammate (the meeting), or to the end."""

    inputs: dict[str, list[Input]]  # per robot, those of this round
    meeting: tuple[str, float] | None  # (observer, stamp) of the frame that ends it; None: the last round
    seen: tuple[str, ...]  # the teammates that frame sees: they are told their inputs are complete


def lockstep_rounds(replay: ReplayInputs) -> list[Round]:
    """The replay cut at every frame that sees a teammate.

    A round's inputs may all go out at once: nothing in it depends on another
    robot, except the meeting frame, which comes last. The robots it sees are
    sent a Through at its stamp, and the round ends when the observer has
    estimated after it.
    """
    team = replay.team
    members = set(team)
    rounds: list[Round] = []
    batch: dict[str, list[Input]] = {r: [] for r in team}
    for item in replay.inputs:
        rid = team[item.robot_index]
        batch[rid].append(item)
        if item.kind == FRAME:
            seen = tuple(dict.fromkeys(t for t, _, _ in item.sightings if t in members and t != rid))
            if seen:
                rounds.append(Round(batch, (rid, item.stamp_s), seen))
                batch = {r: [] for r in team}
    rounds.append(Round(batch, None, tuple(team)))
    return rounds
