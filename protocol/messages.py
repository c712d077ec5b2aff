"""Wire messages: one frozen dataclass each, encoded as a msgpack map.

Every message carries a header: ``kind``, schema version ``v = [major,
minor]``, ``sender`` (a robot id, or ``simhub``) and ``stamp_s``. Each field
declares its rule next to its type (``Annotated[type, Rule]``), and a
message is checked against those rules when it is built, so an invalid one
cannot exist in memory. ``decode`` either returns a valid message or raises
``ProtocolError`` with a text that says what is wrong. ``docs/protocol.md``
describes the same messages for implementers in other languages.

Compatibility: a different major version is rejected. Unknown fields are
ignored when they come from a newer minor version, and rejected otherwise
(they are then a typo or a bug, not an extension).
"""

from __future__ import annotations

import math
import operator
import typing
from dataclasses import MISSING, dataclass, fields
from typing import Annotated, Any, Callable, ClassVar, Mapping, NamedTuple, Sequence, TypeVar

import msgpack

from protocol.ids import SIMHUB, IdError, validate_robot_id

SCHEMA_MAJOR = 1
SCHEMA_MINOR = 8  # 1.1: Sensors; 1.2: time-stamped inputs (Motion, Frame, Through, Seen, Answer, Duty); 1.3: End;
# 1.4: Missed; 1.5: Belief.shared (optional: a field with a default may be left out);
# 1.6: Seen.factor, Answer.factor and corrects "both" (the pairwise rule), Answer.shared;
# 1.7: the sender's fusion rule in Belief, Seen and Answer (``rule``);
# 1.8: the relay rule's inputs in Seen and Answer (``held``, ``relayed``, ``more``), corrects "inputs"

# Tolerances for covariance checks on decode: values come from filters that
# keep symmetry by construction, so only rounding is forgiven.
SYMMETRY_TOL = 1e-9
PSD_TOL = 1e-12
MAX_BEARING_RAD = math.pi + 1e-9
# No message of the protocol comes near this; a larger payload is refused before it is unpacked.
MAX_MESSAGE_BYTES = 64 * 1024


class ProtocolError(ValueError):
    """A message that cannot be decoded or is not valid."""

    kind = "undecodable"  # its kind of refusal (protocol.rejections)


class TooLarge(ProtocolError):
    """A message over MAX_MESSAGE_BYTES, refused unread."""

    kind = "too-large"


class WrongSender(ProtocolError):
    """A message that names another sender than its key does."""

    kind = "wrong-sender"


def encode_map(body: Mapping[str, Any]) -> bytes:
    """The wire form of a message's ``to_map()``. A sender that builds a
    message ahead may set one last field in the map as it publishes (the
    simhub stamps ``Sensors.sent_s``); the field's rule is then its own to keep."""
    return msgpack.packb(body, use_bin_type=True)


# --- field rules: each takes (field name, value) and returns the value as kept


def finite(name: str, value: Any) -> float:
    """A finite number, kept as a float (an integer is accepted)."""
    if value.__class__ is float and value - value == 0.0:  # the common case; NaN and inf fail it
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"{name} must be a number, got {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:
        raise ProtocolError(f"{name} must be finite, got an integer too large for a float") from None
    if not math.isfinite(value):
        raise ProtocolError(f"{name} must be finite, got {value}")
    return value


def non_negative(name: str, value: Any) -> float:
    value = finite(name, value)
    if value < 0.0:
        raise ProtocolError(f"{name} must be >= 0, got {value}")
    return value


def positive(name: str, value: Any) -> float:
    value = finite(name, value)
    if not value > 0.0:
        raise ProtocolError(f"{name} must be > 0, got {value}")
    return value


def bearing(name: str, value: Any) -> float:
    value = finite(name, value)
    if abs(value) > MAX_BEARING_RAD:
        raise ProtocolError(f"{name} must be in [-pi, pi], got {value}")
    return value


def count(name: str, value: Any) -> int:
    """An integer >= 0: a step, a period, a number of things."""
    if value.__class__ is int and value >= 0:
        return value
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{name} must be an integer, got {type(value).__name__}")
    if value < 0:
        raise ProtocolError(f"{name} must be >= 0, got {value}")
    return value


def robot_id(name: str, value: Any) -> str:
    try:
        return validate_robot_id(value)
    except IdError as exc:
        raise ProtocolError(f"{name}: {exc}") from None


def sender_id(name: str, value: Any) -> str:
    """A robot id, or the simhub's name."""
    return value if value == SIMHUB else robot_id(name, value)


def covariance(name: str, value: Any) -> tuple[float, ...]:
    """A 3x3 covariance as 9 numbers, row-major (x, y, yaw): symmetric and
    positive semi-definite up to rounding."""
    if not isinstance(value, (list, tuple)) or len(value) != 9:
        raise ProtocolError(f"{name} must be 9 numbers (3x3 row-major)")
    c = tuple(value)
    for k, v in enumerate(c):
        if not (v.__class__ is float and v - v == 0.0):
            c = tuple(finite(f"{name}[{k}]", v) for k, v in enumerate(c))  # converts, or says which is bad
            break
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = c
    if not (a00 <= MAX_VARIANCE and a11 <= MAX_VARIANCE and a22 <= MAX_VARIANCE):
        raise ProtocolError(f"{name} holds a variance above {MAX_VARIANCE:g}: ({a00}, {a11}, {a22})")
    if not (a01 == a10 and a02 == a20 and a12 == a21):  # as filters send them; else within rounding
        for i, j in ((0, 1), (0, 2), (1, 2)):
            a, b = c[3 * i + j], c[3 * j + i]
            if abs(a - b) > SYMMETRY_TOL * max(1.0, abs(a), abs(b)):
                raise ProtocolError(f"{name} is not symmetric ([{i}][{j}]={a} vs [{j}][{i}]={b})")
    if not is_psd3(a00, a01, a02, a11, a12, a22):
        raise ProtocolError(f"{name} is not positive semi-definite")
    return c


def is_psd3(a00: float, a01: float, a02: float, a11: float, a12: float, a22: float,
            scale: float | None = None) -> bool:
    """Positive semi-definite iff all principal minors are >= 0 (up to rounding, relative to ``scale``: by
    default the largest variance; that of the operands for a difference of two covariances)."""
    scale = max(abs(a00), abs(a11), abs(a22), 1e-300) if scale is None else max(scale, 1e-300)
    tol = PSD_TOL * scale
    det = (a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02))
    return (min(a00, a11, a22) >= -tol
            and min(a00 * a11 - a01 * a01, a00 * a22 - a02 * a02, a11 * a22 - a12 * a12) >= -tol * scale
            and det >= -tol * scale * scale)


Row = TypeVar("Row")


def rows(name: str, value: Any, shape: str, parse: Callable[[Sequence[Any]], Row], least: int = 0,
         most: int | None = None) -> tuple[Row, ...]:
    """A list of rows, each a list as ``shape`` shows it (its width: the fields between commas)
    that ``parse`` checks; an error names the row. ``least`` to ``most`` rows, if ``most`` is given."""
    if not isinstance(value, (list, tuple)) or (most is not None and not least <= len(value) <= most):
        raise ProtocolError(f"{name} must be a list of {'' if most is None else f'{least} to {most} '}{shape}")
    width = shape.count(",") + 1
    out = []
    for n, row in enumerate(value):
        if not isinstance(row, (list, tuple)) or len(row) != width:
            raise ProtocolError(f"{name}[{n}] must be {shape}")
        try:
            out.append(parse(row))
        except ProtocolError as exc:
            raise ProtocolError(f"{name}[{n}].{exc}") from None
    return tuple(out)


def sightings(name: str, value: Any) -> tuple[tuple[str, float, float], ...]:
    """Detections as [target, range_m, bearing_rad] triples."""
    return rows(name, value, "[target, range_m, bearing_rad]", lambda d: (
        robot_id("target", d[0]), non_negative("range_m", d[1]), bearing("bearing_rad", d[2])))


# Bounds of a robot's control, beyond any ground or aerial robot's: a control past them is a fault (a
# bridge's bug, a unit mistaken), and a filter that predicted with it could overflow its covariance.
MAX_SPEED_MPS = 100.0
MAX_TURN_RATE_RADPS = 100.0
# The longest time between two of a robot's inputs that is not a fault: the most a control's dt_s may
# be, and how far ahead of the last input its agent took a time-stamped input may be stamped.
MAX_INPUT_GAP_S = 600.0


def within(limit: float, unit: str) -> Callable[[str, Any], float]:
    """A rule: a finite number of magnitude at most ``limit``."""
    def rule(name: str, value: Any) -> float:
        if value.__class__ is float and -limit <= value <= limit:  # the common case; NaN fails it
            return value
        value = finite(name, value)
        if abs(value) > limit:
            raise ProtocolError(f"{name} must be within +-{limit:g} {unit}, got {value}")
        return value
    rule.__doc__ = f"finite, within +-{limit:g} {unit}"
    return rule


# A position is within a million kilometres of the world frame's origin: further is a fault, and the
# squares a filter takes of it could overflow.
MAX_COORDINATE_M = 1e9
coordinate = within(MAX_COORDINATE_M, "m")
# A stamp is within some 3000 years of its clock's zero (Unix time, or the team's start): further is a fault,
# and a grid of samples or duties counted from it would not fit an integer.
MAX_STAMP_S = 1e11
stamp = within(MAX_STAMP_S, "s")
# No variance is larger than the square of the largest coordinate: one that is says nothing a filter can use,
# and the products a check of positive definiteness takes of it would overflow.
MAX_VARIANCE = MAX_COORDINATE_M ** 2
speed = within(MAX_SPEED_MPS, "m/s")
turn_rate = within(MAX_TURN_RATE_RADPS, "rad/s")


def interval(name: str, value: Any) -> float:
    """A control's duration: 0 to MAX_INPUT_GAP_S."""
    if value.__class__ is float and 0.0 <= value <= MAX_INPUT_GAP_S:  # the common case; NaN fails it
        return value
    value = non_negative(name, value)
    if value > MAX_INPUT_GAP_S:
        raise ProtocolError(f"{name} must be at most {MAX_INPUT_GAP_S:g} s, got {value}")
    return value


# A Missed message holds at most this many steps: 1000 of them is some 40 kB,
# well within MAX_MESSAGE_BYTES.
MAX_MISSED_STEPS = 1000


def controls(name: str, value: Any) -> tuple[tuple[float, float, float, float], ...]:
    """Odometry of consecutive steps as [stamp_s, v_mps, omega_radps, dt_s] quadruples, 1 to MAX_MISSED_STEPS."""
    return rows(name, value, "[stamp_s, v_mps, omega_radps, dt_s]", lambda c: (
        stamp("stamp_s", c[0]), speed("v_mps", c[1]), turn_rate("omega_radps", c[2]), interval("dt_s", c[3])),
        least=1, most=MAX_MISSED_STEPS)


# What a fusion rule sends beside a belief (agent.fusion.FusionRule.shared) is at most this many numbers.
MAX_SHARED_NUMBERS = 64


def numbers(name: str, value: Any) -> tuple[float, ...]:
    """A list of 0 to MAX_SHARED_NUMBERS finite numbers."""
    if not isinstance(value, (list, tuple)) or len(value) > MAX_SHARED_NUMBERS:
        raise ProtocolError(f"{name} must be a list of at most {MAX_SHARED_NUMBERS} numbers")
    return tuple(finite(f"{name}[{k}]", v) for k, v in enumerate(value))


# The relay rule (agent.relay) moves robots' inputs. A place in the order of the team's inputs is
# (stamp_s, rank), rank = kind * N + the robot's index in the team (kind 0: motion, 1: frame).
Held = tuple[tuple[str, float, int, int], ...]  # (robot, bound stamp_s, bound rank, count)
RelayedInput = tuple[float, float, float] | tuple[float, tuple[tuple[str, float, float], ...]]
# (robot, bound stamp_s, bound rank, first, start, inputs); start: () or (stamp_s, x_m, y_m, yaw_rad, 9 cov numbers)
RelayedSection = tuple[str, float, int, int, tuple[float, ...], tuple[RelayedInput, ...]]
START_NUMBERS = 13


def held(name: str, value: Any) -> Held:
    """What a robot holds of each robot: [robot, bound_stamp_s, bound_rank, count] quadruples."""
    return rows(name, value, "[robot, bound_stamp_s, bound_rank, count]", lambda h: (
        robot_id("robot", h[0]), stamp("bound_stamp_s", h[1]), count("bound_rank", h[2]), count("count", h[3])))


def _relayed_input(name: str, value: Any, robot: str) -> RelayedInput:
    if isinstance(value, (list, tuple)) and len(value) == 3:
        return stamp("stamp_s", value[0]), speed("v_mps", value[1]), turn_rate("omega_radps", value[2])
    if isinstance(value, (list, tuple)) and len(value) == 2:
        detections = sightings("detections", value[1])
        for target, _, _ in detections:  # as Frame.check
            _not_itself(robot, target)
        return stamp("stamp_s", value[0]), detections
    raise ProtocolError(f"{name} must be [stamp_s, v_mps, omega_radps] (motion) or [stamp_s, detections] (frame)")


def relayed(name: str, value: Any) -> tuple[RelayedSection, ...]:
    """Robots' inputs: [robot, bound_stamp_s, bound_rank, first, start, inputs] sections."""
    return rows(name, value, "[robot, bound_stamp_s, bound_rank, first, start, inputs]", _section)


def _start(value: Any) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) not in (0, START_NUMBERS):
        raise ProtocolError(f"start must be [] or {START_NUMBERS} numbers: stamp_s, x_m, y_m, yaw_rad "
                            "and a 3x3 covariance, row-major")
    if not value:
        return ()
    return (stamp("stamp_s", value[0]), coordinate("x_m", value[1]), coordinate("y_m", value[2]),
            finite("yaw_rad", value[3]), *covariance("cov", value[4:]))


def _section(sec: Sequence[Any]) -> RelayedSection:
    start = _start(sec[4])
    if not isinstance(sec[5], (list, tuple)):
        raise ProtocolError("inputs must be a list")
    robot = robot_id("robot", sec[0])
    inputs = tuple(_relayed_input(f"inputs[{k}]", i, robot) for k, i in enumerate(sec[5]))
    return (robot, stamp("bound_stamp_s", sec[1]), count("bound_rank", sec[2]), count("first", sec[3]), start,
            inputs)


def flag(name: str, value: Any) -> bool:
    """true or false."""
    if value is True or value is False:
        return value
    raise ProtocolError(f"{name} must be true or false, got {type(value).__name__}")


def one_of(*choices: str) -> Callable[[str, Any], str]:
    def rule(name: str, value: Any) -> str:
        if value not in choices:
            raise ProtocolError(f"{name} must be one of {choices}, got {value!r}")
        return value
    rule.__doc__ = f"one of {', '.join(choices)}"
    return rule


# The field types of the protocol, each with its rule.
Float = Annotated[float, finite]
NonNegative = Annotated[float, non_negative]
Positive = Annotated[float, positive]
Bearing = Annotated[float, bearing]
Count = Annotated[int, count]
RobotId = Annotated[str, robot_id]
SenderId = Annotated[str, sender_id]
Covariance = Annotated[tuple[float, ...], covariance]
Sightings = Annotated[tuple[tuple[str, float, float], ...], sightings]
Controls = Annotated[tuple[tuple[float, float, float, float], ...], controls]
Numbers = Annotated[tuple[float, ...], numbers]
Coordinate = Annotated[float, coordinate]
Stamp = Annotated[float, stamp]
Speed = Annotated[float, speed]
TurnRate = Annotated[float, turn_rate]
Interval = Annotated[float, interval]
REFUSAL_REASONS = ("order", "stale", "stationary")
Reason = Annotated[str, one_of(*REFUSAL_REASONS)]
Flag = Annotated[bool, flag]
Holdings = Annotated[Held, held]
Relayed = Annotated[tuple[RelayedSection, ...], relayed]
CORRECTS = ("observer", "target", "both", "inputs", "none")
Corrects = Annotated[str, one_of(*CORRECTS)]
OUTCOMES = ("fused", "gated", "degenerate", "none")
OutcomeName = Annotated[str, one_of(*OUTCOMES)]
# The fusion rules a belief can be sent under (agent.fusion.ALL_FUSION_RULES); "" is a sender before 1.7,
# which does not say.
FUSION_RULES = ("ekf", "ci", "split-ci", "pairwise", "relay")
RuleName = Annotated[str, one_of("", *FUSION_RULES)]

_RULES: dict[type, tuple[tuple[str, Callable[[str, Any], Any]], ...]] = {}


def field_rules(cls: type) -> tuple[tuple[str, Callable[[str, Any], Any]], ...]:
    """(field name, rule) of a message class, in declaration order."""
    rules = _RULES.get(cls)
    if rules is None:
        hints = typing.get_type_hints(cls, include_extras=True)
        rules = _RULES[cls] = tuple((f.name, hints[f.name].__metadata__[0]) for f in fields(cls))
    return rules


class _Layout(NamedTuple):
    names: tuple[str, ...]  # the fields, in order
    optional: frozenset[str]  # the fields with a default, which a map may leave out
    defaults: tuple[tuple[str, Any], ...]  # (field, default) of those: left out of the map when at their default
    keys: frozenset[str]  # the keys of its map: the fields, ``kind`` and ``v``
    values: Callable[[Mapping[str, Any]], tuple[Any, ...]]  # a map's values, in field order


_LAYOUTS: dict[type, _Layout] = {}


def layout(cls: type) -> _Layout:
    """How a message class sits in its map."""
    found = _LAYOUTS.get(cls)
    if found is None:
        names = tuple(name for name, _ in field_rules(cls))
        take = operator.itemgetter(*names)
        values = take if len(names) > 1 else (lambda data: (take(data),))
        defaults = tuple((f.name, f.default) for f in fields(cls) if f.default is not MISSING)
        found = _LAYOUTS[cls] = _Layout(names, frozenset(n for n, _ in defaults), defaults,
                                        frozenset(names) | {"kind", "v"}, values)
    return found


@dataclass(frozen=True, slots=True)
class Message:
    """Header shared by every message; ``check`` adds the rules of one kind
    that tie several fields together."""

    KIND: ClassVar[str] = ""
    sender: SenderId
    stamp_s: Stamp

    def __post_init__(self) -> None:
        for name, rule in field_rules(type(self)):
            value = getattr(self, name)
            kept = rule(name, value)
            if kept is not value:
                object.__setattr__(self, name, kept)
        self.check()

    def check(self) -> None:
        """Rules across fields, per message kind."""

    def to_map(self) -> dict[str, Any]:
        body: dict[str, Any] = {"kind": self.KIND, "v": [SCHEMA_MAJOR, SCHEMA_MINOR]}
        for name, _ in field_rules(type(self)):
            body[name] = getattr(self, name)
        for name, default in layout(type(self)).defaults:
            if body[name] == default:
                del body[name]  # the receiver takes the default: no bytes for it
        return body

    def encode(self) -> bytes:
        return encode_map(self.to_map())


@dataclass(frozen=True, slots=True)
class Tick(Message):
    """The simulation clock: step ``step`` ends at ``stamp_s``; who stands still."""

    KIND: ClassVar[str] = "tick"
    step: Count
    dt_s: Positive
    stationary: RobotId


@dataclass(frozen=True, slots=True)
class Odometry(Message):
    """Measured control over the interval (stamp_s - dt_s, stamp_s].

    ``n_detections`` says how many Detection messages of this robot belong
    to the same step, so the agent knows when its inputs are complete
    whatever order they arrive in.
    """

    KIND: ClassVar[str] = "odom"
    step: Count
    v_mps: Speed
    omega_radps: TurnRate
    dt_s: Interval
    n_detections: Count


# A cross-covariance factor of the pairwise rule: a 3x3 matrix, row-major.
FACTOR_NUMBERS = 9


def _a_factor_under_its_rule(factor: tuple[float, ...], rule: str) -> None:
    if len(factor) not in (0, FACTOR_NUMBERS):
        raise ProtocolError(f"factor must be {FACTOR_NUMBERS} numbers (a 3x3 matrix, row-major) or none, "
                            f"got {len(factor)}")
    if factor and rule not in ("", "pairwise"):
        raise ProtocolError(f"a factor goes with the pairwise rule, not {rule!r}")


def _relayed_under_its_rule(relaying: bool, rule: str) -> None:
    if relaying and rule != "relay":
        raise ProtocolError(f"relayed inputs go with the relay rule, not {rule or 'a rule not named'!r}")


def _not_itself(sender: str, target: str) -> None:
    if target == sender:
        raise ProtocolError(f"robot {sender!r} cannot detect itself")


@dataclass(frozen=True, slots=True)
class Detection(Message):
    """Range and bearing of ``target`` (a robot or landmark) seen by ``sender``."""

    KIND: ClassVar[str] = "detection"
    step: Count
    target: RobotId
    range_m: NonNegative
    bearing_rad: Bearing

    def check(self) -> None:
        _not_itself(self.sender, self.target)


@dataclass(frozen=True, slots=True)
class Sensors(Message):
    """One robot's inputs of one step in one message: its odometry and detections.

    ``detections`` holds (target, range_m, bearing_rad) triples. ``sent_s``
    is the sender's wall clock (Unix time) when it published the message, so
    that a receiver on the same host can measure end-to-end latency; 0.0 if
    unknown. It plays no part in the estimate.
    """

    KIND: ClassVar[str] = "sensors"
    step: Count
    v_mps: Speed
    omega_radps: TurnRate
    dt_s: Interval
    detections: Sightings
    sent_s: NonNegative

    def check(self) -> None:
        for target, _, _ in self.detections:
            _not_itself(self.sender, target)

    @classmethod
    def bundle(cls, odometry: Odometry, detections: tuple[Detection, ...] | list[Detection],
               sent_s: float = 0.0) -> Sensors:
        """Odometry and the detections it announces, as one message."""
        o = odometry
        if len(detections) != o.n_detections or any(d.sender != o.sender or d.step != o.step for d in detections):
            raise ProtocolError(f"odometry of {o.sender!r} at step {o.step} announces {o.n_detections} "
                                f"detections, got {len(detections)} of this robot and step")
        return cls(o.sender, o.stamp_s, o.step, o.v_mps, o.omega_radps, o.dt_s,
                   tuple((d.target, d.range_m, d.bearing_rad) for d in detections), sent_s)


@dataclass(frozen=True, slots=True)
class Truth(Message):
    """Ground-truth pose. Only the viewer and the evaluator read it."""

    KIND: ClassVar[str] = "truth"
    step: Count
    x_m: Coordinate
    y_m: Coordinate
    yaw_rad: Float


@dataclass(frozen=True, slots=True)
class Estimate(Message):
    """A robot's belief: pose and its 3x3 covariance (row-major, x y yaw)."""

    KIND: ClassVar[str] = "estimate"
    step: Count
    x_m: Coordinate
    y_m: Coordinate
    yaw_rad: Float
    cov: Covariance


@dataclass(frozen=True, slots=True)
class Prior(Estimate):
    """The initial belief of robot ``sender``, handed out before step 0."""

    KIND: ClassVar[str] = "prior"


@dataclass(frozen=True, slots=True)
class Ready(Message):
    """An agent has its prior and sees every teammate: it can take step 0."""

    KIND: ClassVar[str] = "ready"


@dataclass(frozen=True, slots=True)
class Anchor(Message):
    """The stationary robot's position for period ``period``, sent once when it begins."""

    KIND: ClassVar[str] = "anchor"
    step: Count
    period: Count
    x_m: Coordinate
    y_m: Coordinate


@dataclass(frozen=True, slots=True)
class BeliefRequest(Message):
    """``sender`` detected ``target`` at ``step`` and asks for its belief.

    ``distance_m`` is the sender's rank key: the distance of its predicted
    position to the anchor. Ties are broken by robot id.
    """

    KIND: ClassVar[str] = "belief_request"
    step: Count
    target: RobotId
    distance_m: NonNegative


@dataclass(frozen=True, slots=True)
class Belief(Message):
    """``sender``'s final belief at ``step``, for ``target`` that asked for it.

    ``shared``: what the sender's fusion rule sends beside it (empty for the
    paper's rule; split-ci: the independent part of ``cov``, its upper
    triangle). Since 1.5; a 1.4 sender leaves it out.

    ``rule``: the sender's fusion rule, one of ``FUSION_RULES``, so that a
    team that runs two rules is told. Since 1.7; an older sender leaves it
    out ("").
    """

    KIND: ClassVar[str] = "belief"
    step: Count
    target: RobotId
    distance_m: NonNegative
    x_m: Coordinate
    y_m: Coordinate
    yaw_rad: Float
    cov: Covariance
    shared: Numbers = ()
    rule: RuleName = ""


@dataclass(frozen=True, slots=True)
class Refusal(Message):
    """``sender`` will not give ``target`` its belief at ``step``.

    ``order``: the sender ranks after the target ("not before you").
    ``stale``: the step is no longer held (real time, after a deadline).
    """

    KIND: ClassVar[str] = "refusal"
    step: Count
    target: RobotId
    reason: Reason


# --- time-stamped inputs: a robot's own clock, no shared step (schema 1.2) ---------


@dataclass(frozen=True, slots=True)
class Motion(Message):
    """The control (v, omega) measured at ``stamp_s``, held until the next Motion."""

    KIND: ClassVar[str] = "motion"
    v_mps: Speed
    omega_radps: TurnRate


@dataclass(frozen=True, slots=True)
class Frame(Message):
    """One camera frame of ``sender``: every detection taken at ``stamp_s``."""

    KIND: ClassVar[str] = "frame"
    detections: Sightings

    def check(self) -> None:
        for target, _, _ in self.detections:
            _not_itself(self.sender, target)


@dataclass(frozen=True, slots=True)
class Through(Message):
    """A replay's promise to the agent whose inputs key it comes on: every input
    of that agent that comes before the detection by ``before`` at ``stamp_s``
    has been sent (detections at one stamp come in team order). A lockstep
    replay sends it; a live robot's bridge need not."""

    KIND: ClassVar[str] = "through"
    before: RobotId


@dataclass(frozen=True, slots=True)
class Seen(Message):
    """``sender`` detected ``target`` at ``stamp_s``, and gives its belief at that stamp.

    ``standing``: whether the sender serves as an anchor at that stamp
    (``agent.anchors``). The target decides which of the two is corrected and
    says so in its Answer.

    ``factor``: under the pairwise rule (``agent.pairwise``), the sender's
    3x3 cross-covariance factor for the target, row-major; empty otherwise.
    Since 1.6.

    ``rule``: the sender's fusion rule, as in Belief. Since 1.7.

    Under the relay rule (``agent.relay``), since 1.8: ``held``, what the
    sender holds of each robot's inputs; ``relayed``, the inputs it holds
    past what it last learned the target holds. A Seen too large for one
    message goes in parts: each carries a share of ``relayed``, and all but
    the last say ``more``; the target acts on the last.
    """

    KIND: ClassVar[str] = "seen"
    target: RobotId
    range_m: NonNegative
    bearing_rad: Bearing
    x_m: Coordinate
    y_m: Coordinate
    yaw_rad: Float
    cov: Covariance
    standing: Flag
    factor: Numbers = ()
    rule: RuleName = ""
    held: Holdings = ()
    relayed: Relayed = ()
    more: Flag = False

    def check(self) -> None:
        _not_itself(self.sender, self.target)
        _a_factor_under_its_rule(self.factor, self.rule)
        _relayed_under_its_rule(bool(self.held or self.relayed or self.more), self.rule)


@dataclass(frozen=True, slots=True)
class Answer(Message):
    """``sender``'s answer to the Seen of ``target`` at ``stamp_s``.

    ``corrects``: ``observer``, the observer fuses the belief given (the
    sender's at the stamp); ``target``, the sender corrected itself with the
    observer's belief (``outcome`` says how it went; the belief given is the
    corrected one); ``none``, neither (the sender had not started at the
    stamp, or no longer holds its belief of then); ``both``, the pairwise
    rule's joint update of the two (since 1.6): the belief given is the
    sender's *before* it, with ``factor``, the sender's cross-covariance
    factor for the observer, so that the observer computes the same update
    and takes its own half; ``outcome`` says how it went.

    ``shared``: with ``observer``, what the sender's fusion rule sends beside
    its belief, as in Belief (split-ci: its independent part). Since 1.6.

    ``rule``: the sender's fusion rule, as in Belief. Since 1.7.

    ``inputs`` (since 1.8), the relay rule's: ``relayed`` carries what the
    sender holds of robots' inputs that the observer's Seen said it lacks,
    and ``held`` what the sender holds, the Seen's inputs taken; each side
    runs its own filter on what it then holds. The belief given is
    the sender's; ``outcome`` is ``none``. An Answer too large for one
    message goes in parts, as a Seen does (``more``).
    """

    KIND: ClassVar[str] = "answer"
    target: RobotId
    corrects: Corrects
    outcome: OutcomeName
    x_m: Coordinate
    y_m: Coordinate
    yaw_rad: Float
    cov: Covariance
    factor: Numbers = ()
    shared: Numbers = ()
    rule: RuleName = ""
    relayed: Relayed = ()
    more: Flag = False
    held: Holdings = ()

    def check(self) -> None:
        if (self.relayed or self.more or self.held) and self.corrects != "inputs":
            raise ProtocolError(f"relayed inputs go with corrects 'inputs', not {self.corrects!r}")
        _relayed_under_its_rule(self.corrects == "inputs", self.rule)
        if self.shared and self.corrects != "observer":
            raise ProtocolError(f"shared numbers go with corrects 'observer', not {self.corrects!r}")
        if (self.corrects in ("target", "both")) != (self.outcome != "none"):
            raise ProtocolError(f"outcome {self.outcome!r} does not go with corrects {self.corrects!r}: "
                                "a correction of the sender has an outcome, nothing else has")
        if (self.corrects == "both") != bool(self.factor):
            raise ProtocolError(f"corrects {self.corrects!r} with {len(self.factor)} factor numbers: "
                                f"a joint update carries the {FACTOR_NUMBERS} of a factor, nothing else any")
        _a_factor_under_its_rule(self.factor, self.rule)


@dataclass(frozen=True, slots=True)
class Duty(Message):
    """For the controller of robot ``sender``: stand still from ``stamp_s`` to
    ``end_s`` (``--anchors schedule``). Published when the previous duty starts."""

    KIND: ClassVar[str] = "duty"
    end_s: Stamp

    def check(self) -> None:
        if not self.end_s > self.stamp_s:
            raise ProtocolError(f"end_s ({self.end_s}) must be after stamp_s ({self.stamp_s})")


@dataclass(frozen=True, slots=True)
class End(Message):
    """The source's last word to the agent whose inputs key it comes on: the
    run is over, after ``inputs`` inputs in all. An agent that loses its
    source without an End was cut off (a pause, a network fault): it waits
    for the source to come back instead of leaving."""

    KIND: ClassVar[str] = "end"
    inputs: Count


@dataclass(frozen=True, slots=True)
class Missed(Message):
    """The odometry of steps ``first_step`` onwards that a robot's agent missed
    while it was cut off (paused, or a network fault), sent to it once it is
    back, before any newer input. The team has passed those steps: the agent
    dead-reckons through them, with no exchange. ``sender`` is the robot, as
    in Sensors; ``stamp_s`` the last step's."""

    KIND: ClassVar[str] = "missed"
    first_step: Count
    controls: Controls


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.KIND: cls
    for cls in (Tick, Odometry, Detection, Sensors, Truth, Estimate, Prior, Ready, Anchor, BeliefRequest, Belief, Refusal,
                Motion, Frame, Through, Seen, Answer, Duty, End, Missed)
}


def from_map(data: Mapping[str, Any]) -> Message:
    """Build a message from a decoded map; raise ProtocolError if invalid."""
    if data.__class__ is not dict and not isinstance(data, Mapping):
        raise ProtocolError(f"a message must be a map, got {type(data).__name__}")
    kind = data.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message kind {kind!r}")
    version = data.get("v")
    if (not isinstance(version, (list, tuple)) or len(version) != 2
            or not all(x.__class__ is int for x in version)):
        raise ProtocolError(f"{kind}: schema version must be [major, minor], got {version!r}")
    major, minor = version
    if major != SCHEMA_MAJOR:
        raise ProtocolError(f"{kind}: schema major version {major} is not supported (this build speaks {SCHEMA_MAJOR})")
    fields_of = layout(cls)
    if data.keys() != fields_of.keys:
        unknown = data.keys() - fields_of.keys
        if unknown and minor <= SCHEMA_MINOR:  # keys may be str or bytes: sorted by their text
            raise ProtocolError(f"{kind}: unknown fields {sorted(unknown, key=repr)}")
        missing = [name for name in fields_of.names if name not in data]
        if [name for name in missing if name not in fields_of.optional]:
            raise ProtocolError(f"{kind}: missing fields {[n for n in missing if n not in fields_of.optional]}")
        if missing:
            try:
                return cls(**{name: data[name] for name in fields_of.names if name in data})
            except ProtocolError as exc:
                raise ProtocolError(f"{kind}: {exc}") from None
    try:
        return cls(*fields_of.values(data))
    except ProtocolError as exc:
        raise ProtocolError(f"{kind}: {exc}") from None


def decode(raw: bytes) -> Message:
    """Decode one msgpack-encoded message, or raise ProtocolError."""
    if len(raw) > MAX_MESSAGE_BYTES:
        raise TooLarge(f"a message of {len(raw)} bytes is over the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise ProtocolError(f"not a msgpack message: {exc}") from None
    return from_map(data)
