"""Wire messages: one frozen dataclass each, encoded as a msgpack map.

Every message carries a header: ``kind``, schema version ``v = [major,
minor]``, ``sender`` (a robot id, or ``simhub``) and ``stamp_s``. A message
is validated when it is built, so an invalid one cannot exist in memory;
``decode`` either returns a valid message or raises ``ProtocolError`` with a
text that says what is wrong.

Compatibility: a different major version is rejected. Unknown fields are
ignored when they come from a newer minor version, and rejected otherwise
(they are then a typo or a bug, not an extension).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Mapping

import msgpack

from protocol.ids import IdError, validate_robot_id

SCHEMA_MAJOR = 1
SCHEMA_MINOR = 1  # 1.1: the Sensors message

# Tolerances for covariance checks on decode: values come from filters that
# keep symmetry by construction, so only rounding is forgiven.
_SYMMETRY_TOL = 1e-9
_PSD_TOL = 1e-12


class ProtocolError(ValueError):
    """A message that cannot be decoded or is not valid."""


# Validation has a fast path, for the messages of every step: straight-line
# checks that only say "all fine". When one fails, the field-by-field checks
# run and accept the value or raise the precise error, so both accept exactly
# the same messages (tests/test_protocol.py compares them).
# Ids that passed validate_robot_id: a team has a handful, so most checks are
# one set lookup. Bounded, in case a sender makes up new ids.
_VALID_IDS: set[str] = {"simhub"}
_MAX_CACHED_IDS = 4096


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"{name} must be a number, got {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:
        raise ProtocolError(f"{name} must be finite, got an integer too large for a float") from None
    if not math.isfinite(value):
        raise ProtocolError(f"{name} must be finite, got {value}")
    return value


def _non_negative(name: str, value: float) -> None:
    if value < 0.0:
        raise ProtocolError(f"{name} must be >= 0, got {value}")


def _int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{name} must be an integer, got {type(value).__name__}")
    return value


def _robot_id(name: str, value: Any) -> str:
    if type(value) is str and value in _VALID_IDS:
        return value
    try:
        validate_robot_id(value)
    except IdError as exc:
        raise ProtocolError(f"{name}: {exc}") from None
    if type(value) is str:  # a str subclass could compare or hash its own way
        if len(_VALID_IDS) >= _MAX_CACHED_IDS:
            _VALID_IDS.clear()
            _VALID_IDS.add("simhub")
        _VALID_IDS.add(value)
    return value


def check_cov3_rowmajor(name: str, cov: Any) -> tuple[float, ...]:
    """Validate a 3x3 covariance given as 9 numbers, row-major; return them as floats."""
    if cov.__class__ is tuple and len(cov) == 9:
        # The fast path: 9 finite floats, exactly symmetric (as filters send them), PSD.
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = cov
        if (a00.__class__ is float and a01.__class__ is float and a02.__class__ is float
                and a10.__class__ is float and a11.__class__ is float and a12.__class__ is float
                and a20.__class__ is float and a21.__class__ is float and a22.__class__ is float
                and a01 == a10 and a02 == a20 and a12 == a21
                and (a00 - a00) + (a01 - a01) + (a02 - a02) + (a11 - a11) + (a12 - a12) + (a22 - a22) == 0.0
                and _is_psd(a00, a01, a02, a11, a12, a22)):
            return cov
    return _check_cov3_slowly(name, cov)


def _is_psd(a00: float, a01: float, a02: float, a11: float, a12: float, a22: float) -> bool:
    """Positive semi-definite iff all principal minors are >= 0 (up to rounding)."""
    scale = max(abs(a00), abs(a11), abs(a22), 1e-300)
    tol = _PSD_TOL * scale
    det = (
        a00 * (a11 * a22 - a12 * a12)
        - a01 * (a01 * a22 - a12 * a02)
        + a02 * (a01 * a12 - a11 * a02)
    )
    return (min(a00, a11, a22) >= -tol
            and min(a00 * a11 - a01 * a01, a00 * a22 - a02 * a02, a11 * a22 - a12 * a12) >= -tol * scale
            and det >= -tol * scale * scale)


def _check_cov3_slowly(name: str, cov: Any) -> tuple[float, ...]:
    """``check_cov3_rowmajor`` field by field, raising the precise error."""
    if not isinstance(cov, (list, tuple)) or len(cov) != 9:
        raise ProtocolError(f"{name} must be 9 numbers (3x3 row-major)")
    c = tuple(_finite(f"{name}[{k}]", v) for k, v in enumerate(cov))
    for i, j in ((0, 1), (0, 2), (1, 2)):
        a, b = c[3 * i + j], c[3 * j + i]
        if abs(a - b) > _SYMMETRY_TOL * max(1.0, abs(a), abs(b)):
            raise ProtocolError(f"{name} is not symmetric ([{i}][{j}]={a} vs [{j}][{i}]={b})")
    if not _is_psd(c[0], c[1], c[2], c[4], c[5], c[8]):
        raise ProtocolError(f"{name} is not positive semi-definite")
    return c


def encode_map(body: Mapping[str, Any]) -> bytes:
    """The wire form of a message's ``to_map()``, perhaps with a field updated.

    For a sender that prepares a message ahead and fills in one last field
    (the simhub stamps ``Sensors.sent_s`` as it publishes).
    """
    return msgpack.packb(body, use_bin_type=True)


# String fields that hold a robot (or landmark) id.
_ID_FIELDS = frozenset({"sender", "target", "stationary"})

# Field checks by declared type, computed once per message class.
_FIELD_CHECKS: dict[type, tuple[tuple[str, str], ...]] = {}


def _field_checks(cls: type) -> tuple[tuple[str, str], ...]:
    checks = _FIELD_CHECKS.get(cls)
    if checks is None:
        checks = tuple((f.name, str(f.type)) for f in dataclasses.fields(cls))
        _FIELD_CHECKS[cls] = checks
    return checks


def _fast_check_source(cls: type) -> str:
    """Python source of ``cls``'s fast field check: one line per field, no calls.

    It returns True only if every field passes its check in
    ``Message._check_fields_slowly``; it may return False for a valid value
    (an int where a float belongs, a str subclass, an id not seen yet), which
    the slow checks then accept. ``v - v != 0.0`` is true for NaN and
    infinities only.
    """
    lines = ["def fast_check(m):", "    try:"]
    for name, kind in _field_checks(cls):
        if kind == "float":
            lines += [f"        v = m.{name}", "        if v.__class__ is not float or v - v != 0.0: return False"]
        elif kind == "int":
            lines += [f"        v = m.{name}", "        if v.__class__ is not int or v < 0: return False"]
        elif kind == "str" and name in _ID_FIELDS:
            lines.append(f"        if m.{name} not in valid_ids: return False")
        elif kind == "str":
            lines.append(f"        if m.{name}.__class__ is not str: return False")
    lines += ["    except TypeError:  # an unhashable value where an id belongs", "        return False",
              "    return True"]
    return "\n".join(lines)


def _compiled(source: str, name: str, **names: Any) -> Callable[..., Any]:
    """The function ``name`` defined by ``source`` (our own code, generated from
    a class's field names), with ``names`` as its globals."""
    namespace: dict[str, Any] = dict(names)
    exec(source, namespace)  # noqa: S102 - our own source, from field names
    return namespace[name]


_FAST_CHECKS: dict[type, Callable[[Any], bool]] = {}


def _fast_check(cls: type) -> Callable[[Any], bool]:
    """``cls``'s fast field check, compiled once (as ``dataclasses`` builds ``__init__``).

    Generated straight-line code because a step's messages are decoded after
    the process slept: with cold caches, each helper call and loop of a
    generic check costs far more than its warm time (scripts/bench_decode.py).
    """
    check = _FAST_CHECKS.get(cls)
    if check is None:
        check = _FAST_CHECKS[cls] = _compiled(_fast_check_source(cls), "fast_check", valid_ids=_VALID_IDS)
    return check


@dataclass(frozen=True, slots=True)
class Message:
    """Header shared by every message.

    Every ``float`` field must be finite, every ``int`` field (a step, a
    count) an integer >= 0, and every id field a valid robot id; ``sender``
    may also be ``simhub``. ``_validate`` adds the rules of one kind.
    """

    KIND: ClassVar[str] = ""
    sender: str
    stamp_s: float

    def __post_init__(self) -> None:
        if not _fast_check(type(self))(self):
            self._check_fields_slowly()
        self._validate()

    def _check_fields_slowly(self) -> None:
        """Each field by its declared type; raises the precise ProtocolError."""
        for name, kind in _field_checks(type(self)):
            value = getattr(self, name)
            if kind == "float":
                _finite(name, value)
            elif kind == "int":
                _non_negative(name, _int(name, value))
            elif kind == "str":
                if name in _ID_FIELDS and not (name == "sender" and value == "simhub"):
                    _robot_id(name, value)
                elif not isinstance(value, str):
                    raise ProtocolError(f"{name} must be a string, got {type(value).__name__}")

    def _validate(self) -> None:
        """Checks of the payload beyond the field types, per message kind."""

    def to_map(self) -> dict[str, Any]:
        body: dict[str, Any] = {"kind": self.KIND, "v": [SCHEMA_MAJOR, SCHEMA_MINOR]}
        for name, _ in _field_checks(type(self)):
            value = getattr(self, name)
            body[name] = list(value) if isinstance(value, tuple) else value
        return body

    def encode(self) -> bytes:
        return encode_map(self.to_map())


@dataclass(frozen=True, slots=True)
class Tick(Message):
    """The simulation clock: step ``step`` ends at ``stamp_s``; who stands still."""

    KIND: ClassVar[str] = "tick"
    step: int
    dt_s: float
    stationary: str

    def _validate(self) -> None:
        if self.dt_s <= 0.0:
            raise ProtocolError(f"dt_s must be > 0, got {self.dt_s}")


@dataclass(frozen=True, slots=True)
class Odometry(Message):
    """Measured control over the interval (stamp_s - dt_s, stamp_s].

    ``n_detections`` says how many Detection messages of this robot belong
    to the same step, so the agent knows when its inputs are complete
    whatever order they arrive in.
    """

    KIND: ClassVar[str] = "odom"
    step: int
    v_mps: float
    omega_radps: float
    dt_s: float
    n_detections: int

    def _validate(self) -> None:
        _non_negative("dt_s", self.dt_s)


@dataclass(frozen=True, slots=True)
class Detection(Message):
    """Range and bearing of ``target`` (a robot or landmark) seen by ``sender``."""

    KIND: ClassVar[str] = "detection"
    step: int
    target: str
    range_m: float
    bearing_rad: float

    def _validate(self) -> None:
        _check_detection(self.sender, self.target, self.range_m, self.bearing_rad)


_MAX_FLOAT = 1.7976931348623157e308
_MAX_BEARING = math.pi + 1e-9


def _check_detection(sender: str, target: str, range_m: float, bearing_rad: float) -> None:
    if target == sender:
        raise ProtocolError(f"robot {sender!r} cannot detect itself")
    _non_negative("range_m", range_m)
    if abs(bearing_rad) > _MAX_BEARING:
        raise ProtocolError(f"bearing_rad must be in [-pi, pi], got {bearing_rad}")


@dataclass(frozen=True, slots=True)
class Sensors(Message):
    """One robot's inputs of one step in one message: its odometry and detections.

    The simhub sends this instead of an Odometry and its Detection messages:
    one delivery per robot and step, which halves an agent's wake-ups (see
    README, "Real time"). ``detections`` holds (target, range_m, bearing_rad)
    triples. ``sent_s`` is the sender's wall clock (Unix time) when it
    published the message, so that a receiver on the same host can measure
    end-to-end latency; 0.0 if unknown. It plays no part in the estimate.
    """

    KIND: ClassVar[str] = "sensors"
    step: int
    v_mps: float
    omega_radps: float
    dt_s: float
    detections: tuple[tuple[str, float, float], ...]
    sent_s: float

    def _validate(self) -> None:
        _non_negative("dt_s", self.dt_s)
        _non_negative("sent_s", self.sent_s)
        if not self._detections_look_valid():
            self._check_detections_slowly()

    def _detections_look_valid(self) -> bool:
        """The fast path: True only if every detection passes the checks below; stores them as tuples."""
        dets = self.detections
        if type(dets) not in (tuple, list):
            return False
        sender = self.sender
        triples = []
        for d in dets:
            if type(d) not in (tuple, list) or len(d) != 3:
                return False
            target, range_m, bearing_rad = d
            if not (type(target) is str and target in _VALID_IDS and target != sender
                    and type(range_m) is float and 0.0 <= range_m <= _MAX_FLOAT
                    and type(bearing_rad) is float and -_MAX_BEARING <= bearing_rad <= _MAX_BEARING):
                return False
            triples.append((target, range_m, bearing_rad))
        object.__setattr__(self, "detections", tuple(triples))
        return True

    def _check_detections_slowly(self) -> None:
        if not isinstance(self.detections, (list, tuple)):
            raise ProtocolError("detections must be a list of [target, range_m, bearing_rad]")
        triples = []
        for n, d in enumerate(self.detections):
            if not isinstance(d, (list, tuple)) or len(d) != 3:
                raise ProtocolError(f"detections[{n}] must be [target, range_m, bearing_rad]")
            target = _robot_id(f"detections[{n}].target", d[0])
            range_m = _finite(f"detections[{n}].range_m", d[1])
            bearing_rad = _finite(f"detections[{n}].bearing_rad", d[2])
            _check_detection(self.sender, target, range_m, bearing_rad)
            triples.append((target, range_m, bearing_rad))
        object.__setattr__(self, "detections", tuple(triples))

    @classmethod
    def bundle(cls, odometry: "Odometry", detections: "tuple[Detection, ...] | list[Detection]",
               sent_s: float = 0.0) -> "Sensors":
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
    step: int
    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class Estimate(Message):
    """A robot's belief: pose and its 3x3 covariance (row-major, x y yaw)."""

    KIND: ClassVar[str] = "estimate"
    step: int
    x_m: float
    y_m: float
    yaw_rad: float
    cov: tuple[float, ...]

    def _validate(self) -> None:
        check_cov3_rowmajor("cov", self.cov)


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
    step: int
    period: int
    x_m: float
    y_m: float


@dataclass(frozen=True, slots=True)
class BeliefRequest(Message):
    """``sender`` detected ``target`` at ``step`` and asks for its belief.

    ``distance_m`` is the sender's rank key: the distance of its predicted
    position to the anchor. Ties are broken by robot id.
    """

    KIND: ClassVar[str] = "belief_request"
    step: int
    target: str
    distance_m: float

    def _validate(self) -> None:
        _non_negative("distance_m", self.distance_m)


@dataclass(frozen=True, slots=True)
class Belief(Message):
    """``sender``'s final belief at ``step``, for ``target`` that asked for it."""

    KIND: ClassVar[str] = "belief"
    step: int
    target: str
    distance_m: float
    x_m: float
    y_m: float
    yaw_rad: float
    cov: tuple[float, ...]

    def _validate(self) -> None:
        _non_negative("distance_m", self.distance_m)
        check_cov3_rowmajor("cov", self.cov)


REFUSAL_REASONS = ("order", "stale", "stationary")


@dataclass(frozen=True, slots=True)
class Refusal(Message):
    """``sender`` will not give ``target`` its belief at ``step``.

    ``order``: the sender ranks after the target ("not before you").
    ``stale``: the step is no longer held (real time, after a deadline).
    """

    KIND: ClassVar[str] = "refusal"
    step: int
    target: str
    reason: str

    def _validate(self) -> None:
        if self.reason not in REFUSAL_REASONS:
            raise ProtocolError(f"reason must be one of {REFUSAL_REASONS}, got {self.reason!r}")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.KIND: cls
    for cls in (Tick, Odometry, Detection, Sensors, Truth, Estimate, Prior, Ready, Anchor, BeliefRequest, Belief, Refusal)
}


_FIELD_NAMES: dict[type, frozenset[str]] = {}


def _field_names(cls: type) -> frozenset[str]:
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = _FIELD_NAMES[cls] = frozenset(f.name for f in dataclasses.fields(cls))
    return names


def from_map(data: Mapping[str, Any]) -> Message:
    """Build a message from a decoded map; raise ProtocolError if invalid."""
    if not isinstance(data, Mapping):
        raise ProtocolError(f"a message must be a map, got {type(data).__name__}")
    kind = data.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message kind {kind!r}")
    version = data.get("v")
    if (
        not isinstance(version, (list, tuple))
        or len(version) != 2
        or not all(isinstance(x, int) and not isinstance(x, bool) for x in version)
    ):
        raise ProtocolError(f"{kind}: schema version must be [major, minor], got {version!r}")
    major, minor = version
    if major != SCHEMA_MAJOR:
        raise ProtocolError(
            f"{kind}: schema major version {major} is not supported (this build speaks {SCHEMA_MAJOR})"
        )
    names = _field_names(cls)
    keys = data.keys()
    if len(keys) != len(names) + 2 or not names <= keys:
        unknown = set(keys) - names - {"kind", "v"}
        if unknown and minor <= SCHEMA_MINOR:  # keys may be str or bytes: sorted by their text
            raise ProtocolError(f"{kind}: unknown fields {sorted(unknown, key=repr)}")
        missing = names - set(keys)
        if missing:
            raise ProtocolError(f"{kind}: missing fields {sorted(missing)}")
    kwargs = {name: data[name] for name in names}
    for name, value in kwargs.items():
        if isinstance(value, list):
            kwargs[name] = tuple(value)
    try:
        return cls(**kwargs)
    except ProtocolError as exc:
        raise ProtocolError(f"{kind}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"{kind}: {exc}") from None


def _fast_from_map_source(cls: type) -> str:
    """Python source of ``cls``'s fast ``from_map``, for a map that is exactly this schema's.

    That is: ``v`` is [SCHEMA_MAJOR, an int], and the keys are ``kind``, ``v``
    and every field, nothing more. Then it builds the message as ``from_map``
    does, field by field in declaration order, with no loops or helper calls:
    a list becomes a tuple in a tuple field (elsewhere the message refuses
    either). It returns None for any other map, and for one the
    message refuses; ``from_map`` then decides, and explains.
    """
    checks = _field_checks(cls)
    lines = ["def fast_from_map(data):",
             "    v = data.get('v')",
             f"    if (len(data) != {len(checks) + 2} or v.__class__ is not list or len(v) != 2",
             f"            or v[0].__class__ is not int or v[1].__class__ is not int or v[0] != {SCHEMA_MAJOR}):",
             "        return None",
             "    try:"]
    for k, (name, kind) in enumerate(checks):
        lines.append(f"        a{k} = data[{name!r}]")
        if kind.startswith("tuple"):  # any other field refuses a list as it refuses a tuple
            lines.append(f"        if a{k}.__class__ is list: a{k} = tuple(a{k})")
    lines += [f"        return cls({', '.join(f'a{k}' for k in range(len(checks)))})",
              "    except (KeyError, ProtocolError, TypeError, ValueError):",
              "        return None"]
    return "\n".join(lines)


def _fast_from_map(cls: type) -> Callable[[dict[str, Any]], Message | None]:
    """``cls``'s fast ``from_map``, compiled once, like ``_fast_check``.

    ``from_map`` is generic: an ABC check, a loop over the keys, a dict of
    keyword arguments. After a sleep (as every step's first message finds an
    agent) that costs about a third more than this (scripts/bench_decode.py).
    """
    return _compiled(_fast_from_map_source(cls), "fast_from_map", cls=cls, ProtocolError=ProtocolError)


_FAST_FROM_MAP: dict[str, Callable[[dict[str, Any]], Message | None]] = {
    kind: _fast_from_map(cls) for kind, cls in MESSAGE_TYPES.items()}


def decode(raw: bytes) -> Message:
    """Decode one msgpack-encoded message, or raise ProtocolError."""
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise ProtocolError(f"not a msgpack message: {exc}") from None
    if data.__class__ is dict:
        kind = data.get("kind")
        fast = _FAST_FROM_MAP.get(kind) if kind.__class__ is str else None
        if fast is not None and (msg := fast(data)) is not None:
            return msg
    return from_map(data)
