"""Scenario configuration: dataclass defaults, then a JSON file, then flags.

Each field carries its help text and unit in its metadata, so the command
line, the run folder and the docs are built from this one place.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.ekf import CHI2_2DOF_99
from agent.filter import ControlNoise, MeasurementNoise
from agent.node import AgentSettings
from agent.fusion import ALL_FUSION_RULES
from agent.ordering import DEFAULT_SIGHT_MARGIN_SIGMA
from protocol.ids import IdError, team_ids, validate_team
from protocol.messages import MAX_INPUT_GAP_S, MAX_SPEED_MPS, MAX_TURN_RATE_RADPS
from protocol.schedule import MAX_PERIODS, Schedule

# How the simhub paces its steps, and how long it waits for the agents.
LOCKSTEP, REALTIME = "lockstep", "realtime"
DEFAULT_STARTUP_TIMEOUT_S = 60.0  # every agent up and ready
DEFAULT_BARRIER_TIMEOUT_S = 10.0  # lockstep: an agent silent this long is dropped

OMEGA_LAWS = ("per-robot", "per-step")
BORDER_POLICIES = ("steer", "none")
LANDMARK_LAYOUTS = ("corners", "none")


# The paper's noise defaults, which the simulator draws with and the filters assume.
_CONTROL, _MEASUREMENT = ControlNoise(), MeasurementNoise()

# Bound on every float setting: far beyond any real team, far below overflow.
MAX_ABS_VALUE = 1e6


def landmark_ids(config: ScenarioConfig) -> tuple[str, ...]:
    """The ids of the scenario's known landmarks: L1..L4 at the corners, or none."""
    return () if config.landmarks == "none" else ("L1", "L2", "L3", "L4")


class ConfigError(ValueError):
    """A configuration value that is missing, malformed or out of range.

    ``setting`` names the setting at fault (None: several), so that the
    command line can name its flag and a file its key.
    """

    def __init__(self, text: str, setting: str | None = None) -> None:
        super().__init__(text if setting is None else f"{setting} {text}")
        self.setting = setting
        self.text = text


def _f(default: Any, help_text: str, unit: str = "", choices: tuple[str, ...] | None = None) -> Any:
    return field(default=default, metadata={"help": help_text, "unit": unit, "choices": choices})


@dataclass(frozen=True)
class ScenarioConfig:
    """The paper's simulation (Han et al., section V) with every knob exposed."""

    robots: int = _f(5, "number of robots N")
    robot_ids: str = _f("", "the robots' names, comma-separated, in the team's order; empty: r1..rN. "
                            "Sets the number of robots")
    steps: int = _f(1000, "number of time steps")
    dt_s: float = _f(0.05, "duration of one step", "s")
    v_mps: float = _f(0.2, "commanded forward speed of every robot", "m/s")
    omega_law: str = _f("per-robot", "how the turn rate is drawn: once per robot, or every step", choices=OMEGA_LAWS)
    omega_std_radps: float = _f(0.5, "std of the commanded turn rate, omega = std * randn", "rad/s")
    area_width_m: float = _f(10.0, "width of the area, centred on the origin", "m")
    area_height_m: float = _f(10.0, "height of the area, centred on the origin", "m")
    border: str = _f("steer", "border policy: steer back near the wall (shows in the odometry), or none", choices=BORDER_POLICIES)
    border_margin_m: float = _f(1.0, "distance from the wall at which steering starts", "m")
    max_turn_radps: float = _f(1.0, "largest turn rate used to steer back", "rad/s")
    p: float = _f(0.2, "probability that an ordered pair of robots yields a detection per step")
    sigma_v_mps: float = _f(_CONTROL.sigma_v_mps, "std of the white odometry noise on v, per step", "m/s")
    sigma_omega_radps: float = _f(_CONTROL.sigma_omega_radps, "std of the white odometry noise on omega, per step", "rad/s")
    period_steps: int = _f(100, "stationary period K: one robot stands still for K steps", "steps")
    init_pos_std_m: float = _f(5.0, "std of the true initial x and y (5*randn)", "m")
    init_yaw_std_rad: float = _f(2.0, "std of the true initial yaw (2*randn)", "rad")
    init_err_pos_std_m: float = _f(0.01, "std of the initial estimate's error in x and y", "m")
    init_err_yaw_std_rad: float = _f(0.01, "std of the initial estimate's error in yaw", "rad")
    range_std_m: float = _f(_MEASUREMENT.range_std_m, "std of the range noise", "m")
    bearing_std_rad: float = _f(_MEASUREMENT.bearing_std_rad, "std of the bearing noise", "rad")
    landmarks: str = _f("corners", "known landmarks: the area's 4 corners, or none; L-EKF (sim) fixes on them, "
                        "DE-EKF's agents do not, the viewer draws them", choices=LANDMARK_LAYOUTS)
    landmark_p: float = _f(-1.0, "probability that a robot detects a landmark per step; < 0 means the same as p")
    max_range_m: float = _f(0.0, "sensor range limit; 0 means unlimited", "m")
    fov_deg: float = _f(360.0, "sensor field of view, centred on the heading", "deg")
    gate_nis: float = _f(CHI2_2DOF_99, "chi-square(2) gate on the innovation; 9.21 is 99 %")
    fusion: str = _f("ekf", "how an observer fuses a teammate's belief: " + "; ".join(
        f"{name}: {text}" for name, text in ALL_FUSION_RULES.items()), choices=tuple(ALL_FUSION_RULES))
    sight_margin_sigma: float = _f(
        DEFAULT_SIGHT_MARGIN_SIGMA, "DE-EKF asks no belief of a teammate that the observer's own detection places farther from the "
        "anchor than itself by more than this many standard deviations (it would refuse); 0 always asks", "std")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not (math.isfinite(value) and abs(value) <= MAX_ABS_VALUE):
                raise ConfigError(f"must be finite and at most {MAX_ABS_VALUE:g} in size, got {value}", f.name)
        checks = [
            (self.robots >= 1, "robots", "must be >= 1"),
            (self.steps >= 1, "steps", "must be >= 1"),
            (self.dt_s > 0, "dt_s", "must be > 0"),
            (self.area_width_m > 0, "area_width_m", "must be > 0"),
            (self.area_height_m > 0, "area_height_m", "must be > 0"),
            (self.border_margin_m >= 0, "border_margin_m", "must be >= 0"),
            (2 * self.border_margin_m < min(self.area_width_m, self.area_height_m), "border_margin_m",
             "must be under half the area"),
            (self.max_turn_radps > 0, "max_turn_radps", "must be > 0"),
            (self.border != "steer" or self.v_mps < self.max_turn_radps * self.border_margin_m, None,
             "with border steer, the turn radius v_mps / max_turn_radps must be under border_margin_m"),
            (0.0 <= self.p <= 1.0, "p", "must be in [0, 1]"),
            (self.landmark_p <= 1.0, "landmark_p", "must be <= 1"),
            (self.period_steps >= 1, "period_steps", "must be >= 1"),
            (self.steps <= MAX_PERIODS * self.period_steps, "steps",
             f"must be at most {MAX_PERIODS} periods of period_steps (the stationary schedule's length)"),
            (self.max_range_m >= 0, "max_range_m", "must be >= 0"),
            (0 < self.fov_deg <= 360, "fov_deg", "must be in (0, 360]"),
            (self.gate_nis > 0, "gate_nis", "must be > 0"),
            (self.sight_margin_sigma >= 0, "sight_margin_sigma", "must be >= 0 (0 always asks)"),
            (self.range_std_m > 0, "range_std_m", "must be > 0"),
            (self.bearing_std_rad > 0, "bearing_std_rad", "must be > 0"),
            # What the protocol takes (protocol.messages): past it, every agent would refuse the odometry.
            # A measured control is the command plus its noise, taken here out to 10 standard deviations.
            (self.v_mps + 10 * self.sigma_v_mps <= MAX_SPEED_MPS, "v_mps",
             f"plus 10 sigma_v_mps must be at most {MAX_SPEED_MPS:g} m/s (the protocol's bound on a speed)"),
            (max(10 * self.omega_std_radps, self.max_turn_radps) + 10 * self.sigma_omega_radps <= MAX_TURN_RATE_RADPS,
             "omega_std_radps", f"times 10 (or max_turn_radps, if larger), plus 10 sigma_omega_radps, must be at most "
             f"{MAX_TURN_RATE_RADPS:g} rad/s (the protocol's bound on a turn rate)"),
            (self.dt_s <= MAX_INPUT_GAP_S, "dt_s", f"must be at most {MAX_INPUT_GAP_S:g} s (the protocol's bound)"),
        ]
        for f in dataclasses.fields(self):
            choices = f.metadata.get("choices")
            if choices:
                checks.append((getattr(self, f.name) in choices, f.name, f"must be one of {', '.join(choices)}"))
        for name in ("v_mps", "omega_std_radps", "sigma_v_mps", "sigma_omega_radps", "init_pos_std_m", "init_yaw_std_rad"):
            checks.append((getattr(self, name) >= 0, name, "must be >= 0"))
        # A zero initial covariance makes the standing robot's belief singular.
        for name in ("init_err_pos_std_m", "init_err_yaw_std_rad"):
            checks.append((getattr(self, name) > 0, name, "must be > 0"))
        for ok, setting, text in checks:
            if not ok:
                raise ConfigError(text, setting)
        if self.robot_ids:
            try:
                names = validate_team(self.robot_ids.split(","))
            except IdError as exc:
                raise ConfigError(f"is not a list of robot names: {exc}", "robot_ids") from None
            if len(names) != self.robots:
                raise ConfigError(f"names {len(names)} robots, but robots is {self.robots}", "robot_ids")
            clash = sorted(set(names) & set(landmark_ids(self)))
            if clash:
                raise ConfigError(f"names {', '.join(clash)}, which is also a landmark's id", "robot_ids")

    @property
    def team(self) -> tuple[str, ...]:
        """The robots' ids, in the team's order: ``robot_ids``, or r1..rN."""
        return tuple(self.robot_ids.split(",")) if self.robot_ids else team_ids(self.robots)

    def schedule(self, seed: int) -> Schedule:
        """Who stands still when, in a run of this scenario with this seed."""
        return Schedule(seed, self.team, self.period_steps)

    def control_noise(self) -> ControlNoise:
        """The control noise the filters assume: the simulator's odometry noise."""
        return ControlNoise("fixed", self.sigma_v_mps, self.sigma_omega_radps)

    def measurement_noise(self) -> MeasurementNoise:
        return MeasurementNoise(self.range_std_m, self.bearing_std_rad)

    # The settings ``agent_settings`` reads: all an agent needs of a scenario.
    AGENT_SETTINGS = ("robots", "robot_ids", "period_steps", "sigma_v_mps", "sigma_omega_radps", "range_std_m",
                      "bearing_std_rad", "gate_nis", "sight_margin_sigma", "fusion")

    def agent_settings(self, robot_id: str, seed: int, reply_timeout_s: float | None = None,
                       observers: tuple[str, ...] = ()) -> AgentSettings:
        """What the agent of ``robot_id`` needs to know of this scenario: the
        team and its schedule, the noise models, the gate and the sight rule."""
        return AgentSettings(robot_id, self.schedule(seed), self.control_noise(), self.measurement_noise(),
                             self.gate_nis, self.sight_margin_sigma, reply_timeout_s, observers=observers,
                             fusion=self.fusion)

    @property
    def effective_landmark_p(self) -> float:
        return self.p if self.landmark_p < 0 else self.landmark_p

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


SCENARIOS: dict[str, ScenarioConfig] = {"paper": ScenarioConfig()}


def check_settings(values: dict[str, Any], source: str) -> dict[str, Any]:
    """Check names and types of scenario settings; ints are accepted for floats."""
    defaults = ScenarioConfig()
    names = {f.name for f in dataclasses.fields(ScenarioConfig)}
    clean: dict[str, Any] = {}
    for key, value in values.items():
        if key not in names:
            raise ConfigError(f"{source}: unknown setting {key!r}")
        kind = type(getattr(defaults, key))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ConfigError(f"{source}: {key} must be {kind.__name__}, got {value!r}")
        clean[key] = value
    return clean


def config_from_mapping(base: ScenarioConfig, values: dict[str, Any]) -> ScenarioConfig:
    """Overlay ``values`` on ``base``. Names and types are the caller's to
    check (``check_settings``); a bad value raises ConfigError naming its
    setting. Names of robots set their number, unless it is given too."""
    if values.get("robot_ids") and "robots" not in values:
        values = {**values, "robots": len(values["robot_ids"].split(","))}
    return dataclasses.replace(base, **values)


def read_config_file(path: Path) -> dict[str, Any]:
    """Settings from a JSON file: a plain object of settings, or a run's config.json."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read config file {path}: {exc}") from None
    if isinstance(data, dict) and isinstance(data.get("config"), dict):
        data = data["config"]  # the config.json of an earlier run
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must hold a JSON object of settings")
    return check_settings(data, str(path))
