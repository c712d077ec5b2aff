"""Messages: round trips, and one clear ProtocolError for every bad input."""

from __future__ import annotations

import math

import msgpack
import pytest

from protocol.ids import IdError, validate_robot_id
from protocol.messages import (
    MESSAGE_TYPES,
    SCHEMA_MAJOR,
    SCHEMA_MINOR,
    Detection,
    Estimate,
    Odometry,
    Anchor,
    Belief,
    BeliefRequest,
    Prior,
    ProtocolError,
    Ready,
    Refusal,
    Sensors,
    Tick,
    Truth,
    decode,
    encode_map,
)

COV = (0.01, 0.001, 0.0, 0.001, 0.02, 0.0, 0.0, 0.0, 0.005)
EXAMPLES = [
    Tick("simhub", 0.05, 0, 0.05, "r1"),
    Odometry("r2", 0.05, 0, 0.2, -0.4, 0.05, 2),
    Detection("r1", 0.05, 0, "r3", 2.5, -3.1),
    Detection("r1", 0.05, 0, "L2", 7.0, math.pi),
    Truth("r4", 1.0, 19, 1.5, -2.0, 0.3),
    Estimate("r5", 1.0, 19, 1.5, -2.0, 0.3, COV),
    Prior("r5", 0.0, 0, 1.5, -2.0, 0.3, COV),
    Ready("r3", 0.0),
    Anchor("r2", 5.05, 100, 1, 0.5, -0.25),
    BeliefRequest("r1", 0.05, 0, "r2", 1.25),
    Belief("r2", 0.05, 0, "r1", 0.5, 1.5, -2.0, 0.3, COV),
    Refusal("r2", 0.05, 0, "r1", "order"),
    Sensors("r1", 0.05, 0, 0.2, -0.4, 0.05, (("r3", 2.5, -3.1), ("L2", 7.0, math.pi)), 1.7e9),
    Sensors("r4", 0.05, 0, 0.2, 0.0, 0.05, (), 0.0),
]


def test_every_kind_has_an_example():
    assert {type(m) for m in EXAMPLES} == set(MESSAGE_TYPES.values())


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.KIND)
def test_round_trip(msg):
    raw = msg.encode()
    back = decode(raw)
    assert back == msg
    assert type(back) is type(msg)
    assert back.encode() == raw


def _map(msg) -> dict:
    return msgpack.unpackb(msg.encode())


def _bad(data: dict) -> bytes:
    return msgpack.packb(data)


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.KIND)
def test_nan_and_inf_are_rejected_in_every_float_field(msg):
    data = _map(msg)
    floats = [k for k, v in data.items() if isinstance(v, float)]
    assert floats
    for key in floats:
        for bad in (math.nan, math.inf, -math.inf):
            with pytest.raises(ProtocolError, match=key):
                decode(_bad({**data, key: bad}))


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.KIND)
def test_missing_fields_are_rejected(msg):
    data = _map(msg)
    for key in data:
        if key in ("kind",):
            continue
        broken = {k: v for k, v in data.items() if k != key}
        with pytest.raises(ProtocolError):
            decode(_bad(broken))


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.KIND)
def test_wrong_types_are_rejected(msg):
    data = _map(msg)
    for key, value in data.items():
        if key in ("kind", "v"):
            continue
        wrong = "text" if not isinstance(value, str) else 12
        with pytest.raises(ProtocolError):
            decode(_bad({**data, key: wrong}))
    if "step" in data:
        with pytest.raises(ProtocolError, match="step must be an integer"):
            decode(_bad({**data, "step": 1.5}))


def test_versions():
    data = _map(EXAMPLES[1])
    with pytest.raises(ProtocolError, match="major version 2"):
        decode(_bad({**data, "v": [SCHEMA_MAJOR + 1, 0]}))
    with pytest.raises(ProtocolError, match="unknown fields"):
        decode(_bad({**data, "extra": 1}))
    # A newer minor version may add fields: they are ignored.
    newer = decode(_bad({**data, "v": [SCHEMA_MAJOR, SCHEMA_MINOR + 1], "extra": 1}))
    assert newer == EXAMPLES[1]
    for bad_v in (None, [1], "1.0", [1, "0"], [True, 0]):
        with pytest.raises(ProtocolError, match="schema version"):
            decode(_bad({**data, "v": bad_v}))


@pytest.mark.parametrize(
    "raw",
    [b"", b"\xc1", b"\x93\x01\x02\x03", msgpack.packb(5), msgpack.packb({"kind": "nope", "v": [1, 0]}),
     msgpack.packb({1: 2}), b"\xff" * 10,
     msgpack.packb({"kind": "ready", "v": [1, 1], "sender": "r1", "stamp_s": 0.0, b"x": 1, "y": 1})],
)
def test_garbage_is_a_protocol_error(raw):
    with pytest.raises(ProtocolError):
        decode(raw)


def test_covariance_checks():
    base = _map(EXAMPLES[5])
    asym = list(COV)
    asym[1] = 0.002
    with pytest.raises(ProtocolError, match="not symmetric"):
        decode(_bad({**base, "cov": asym}))
    not_psd = [1.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    with pytest.raises(ProtocolError, match="positive semi-definite"):
        decode(_bad({**base, "cov": not_psd}))
    negative = [-1e-3, 0, 0, 0, 1, 0, 0, 0, 1]
    with pytest.raises(ProtocolError, match="positive semi-definite"):
        decode(_bad({**base, "cov": negative}))
    with pytest.raises(ProtocolError, match="9 numbers"):
        decode(_bad({**base, "cov": [1.0, 0.0, 1.0]}))
    # A rank-deficient covariance (a landmark, a perfectly known yaw) is PSD.
    singular = [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 0.0]
    assert decode(_bad({**base, "cov": singular})).cov[8] == 0.0


def test_payload_rules():
    with pytest.raises(ProtocolError, match="cannot detect itself"):
        Detection("r1", 0.0, 0, "r1", 1.0, 0.0)
    with pytest.raises(ProtocolError, match="range_m"):
        Detection("r1", 0.0, 0, "r2", -1.0, 0.0)
    with pytest.raises(ProtocolError, match="bearing_rad"):
        Detection("r1", 0.0, 0, "r2", 1.0, 4.0)
    with pytest.raises(ProtocolError, match="dt_s"):
        Tick("simhub", 0.0, 0, 0.0, "r1")
    with pytest.raises(ProtocolError, match="step"):
        Odometry("r1", 0.0, -1, 0.0, 0.0, 0.05, 0)
    with pytest.raises(ProtocolError, match="n_detections"):
        Odometry("r1", 0.0, 1, 0.0, 0.0, 0.05, -1)
    with pytest.raises(ProtocolError, match="reason"):
        Refusal("r1", 0.0, 1, "r2", "because")
    with pytest.raises(ProtocolError, match="distance_m"):
        BeliefRequest("r1", 0.0, 1, "r2", -0.5)


@pytest.mark.parametrize("bad", ["", "a/b", "*", "r$", "r 1", "-r", "x" * 65, "r#", "r?", 5, None, "ü"])
def test_invalid_robot_ids(bad):
    with pytest.raises(IdError):
        validate_robot_id(bad)
    data = _map(EXAMPLES[1])
    with pytest.raises(ProtocolError, match="sender"):
        decode(_bad({**data, "sender": bad}))


@pytest.mark.parametrize("good", ["r1", "1", "robot_7", "A-b-9", "x" * 64])
def test_valid_robot_ids(good):
    assert validate_robot_id(good) == good


def test_sensors_bundle_one_robots_odometry_and_detections():
    odom = Odometry("r1", 0.05, 3, 0.2, -0.4, 0.05, 2)
    dets = [Detection("r1", 0.05, 3, "r3", 2.5, -3.1), Detection("r1", 0.05, 3, "L2", 7.0, 0.5)]
    s = Sensors.bundle(odom, dets, sent_s=12.5)
    back = decode(s.encode())
    # Everything the odometry and the detections said, and nothing lost.
    assert (back.sender, back.stamp_s, back.step, back.v_mps, back.omega_radps, back.dt_s, len(back.detections)) == \
        (odom.sender, odom.stamp_s, odom.step, odom.v_mps, odom.omega_radps, odom.dt_s, odom.n_detections)
    assert back.detections == tuple((d.target, d.range_m, d.bearing_rad) for d in dets)
    assert back.sent_s == 12.5
    # The odometry's count must match, and every detection be this robot's, of this step.
    with pytest.raises(ProtocolError, match="announces 2 detections, got 1"):
        Sensors.bundle(odom, dets[:1])
    with pytest.raises(ProtocolError, match="announces"):
        Sensors.bundle(odom, [dets[0], Detection("r2", 0.05, 3, "r3", 1.0, 0.0)])


@pytest.mark.parametrize("entry, why", [
    (["r1", 1.0, 0.0], "cannot detect itself"),
    (["r2", -1.0, 0.0], "range_m must be >= 0"),
    (["r2", 1.0, math.nan], r"detections\[0\].bearing_rad must be finite"),
    (["r2", math.inf, 0.0], r"detections\[0\].range_m must be finite"),
    (["r2", 1.0, 4.0], "bearing_rad must be in"),
    (["r/2", 1.0, 0.0], "invalid robot id"),
    (["r2", "1.0", 0.0], "must be a number"),
    (["r2", 1.0], r"detections\[0\] must be \[target, range_m, bearing_rad\]"),
    ("r2", r"detections\[0\] must be"),
])
def test_sensors_reject_a_bad_detection(entry, why):
    data = _map(EXAMPLES[-2])
    with pytest.raises(ProtocolError, match=why):
        decode(_bad({**data, "detections": [entry]}))


def test_a_prepared_map_with_a_late_field_encodes_like_the_message():
    """The simhub builds Sensors ahead and stamps sent_s as it publishes."""
    import dataclasses

    s = EXAMPLES[-2]
    body = s.to_map()
    body["sent_s"] = 1.8e9 + 0.25
    assert encode_map(body) == dataclasses.replace(s, sent_s=1.8e9 + 0.25).encode()
    assert decode(encode_map(body)).sent_s == 1.8e9 + 0.25


# --- the fast path of validation accepts nothing the field-by-field checks refuse


class _Id(str):
    pass


ODD_VALUES = [0, 1, -1, 0.0, 0.5, -0.5, 1e308, -1e308, math.nan, math.inf, -math.inf, True, False, None,
              2**63, 10**400, "", "r1", "simhub", "a/b", "x" * 65, _Id("r2"), [1], (1,), {"a": 1}, b"r1"]


def _unchecked(cls, fields):
    """An instance with the given fields and no validation at all."""
    msg = object.__new__(cls)
    for name, value in fields.items():
        object.__setattr__(msg, name, value)
    return msg


def _slow_verdict(check) -> bool:
    try:
        check()
    except ProtocolError:
        return False
    return True


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda m: m.KIND)
def test_fast_field_checks_pass_only_what_the_slow_checks_pass(example):
    from dataclasses import fields

    from protocol.messages import _fast_check

    cls = type(example)
    base = {f.name: getattr(example, f.name) for f in fields(cls)}
    assert _fast_check(cls)(_unchecked(cls, base))  # a valid message takes the fast path
    for name in base:
        for value in ODD_VALUES:
            msg = _unchecked(cls, {**base, name: value})
            fast = _fast_check(cls)(msg)
            slow = _slow_verdict(msg._check_fields_slowly)
            assert slow or not fast, f"{cls.__name__}.{name} = {value!r}: fast path accepts what is invalid"


def _cov_variants():
    yield COV
    yield list(COV)
    yield tuple(int(v) for v in (1, 0, 0, 0, 1, 0, 0, 0, 1))
    yield COV[:8]
    yield COV + (0.0,)
    for k in range(9):
        for bad in (math.nan, math.inf, True, "0.1", None, 10**400):
            c = list(COV)
            c[k] = bad
            yield tuple(c)
    for eps in (1e-15, 1e-6):  # asymmetric within and beyond the rounding tolerance
        c = list(COV)
        c[1] += eps
        yield tuple(c)
    yield (1.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # symmetric, not PSD
    yield (-1e-20, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # PSD up to rounding


@pytest.mark.parametrize("cov", list(_cov_variants()), ids=repr)
def test_fast_covariance_check_agrees_with_the_slow_one(cov):
    from protocol.messages import _check_cov3_slowly, check_cov3_rowmajor

    try:
        expected = _check_cov3_slowly("cov", cov)
    except ProtocolError as exc:
        with pytest.raises(ProtocolError) as got:
            check_cov3_rowmajor("cov", cov)
        assert str(got.value) == str(exc)
    else:
        assert check_cov3_rowmajor("cov", cov) == expected


def _detection_variants():
    good = ("r3", 2.5, -3.1)
    yield ()
    yield (good,)
    yield [list(good)]
    yield (good, ("L2", 7.0, math.pi))
    for k in range(3):
        for bad in ODD_VALUES:
            d = list(good)
            d[k] = bad
            yield (tuple(d),)
    yield (("r1", 1.0, 0.0),)  # itself
    yield (("r3", 1.0, math.pi + 1e-6),)
    yield (("r3", 1.0),)
    yield ("r3",)
    yield "r3"


@pytest.mark.parametrize("detections", list(_detection_variants()), ids=repr)
def test_fast_detection_checks_pass_only_what_the_slow_checks_pass(detections):
    example = EXAMPLES[-2]
    assert isinstance(example, Sensors)
    fields = {"sender": "r1", "stamp_s": 0.05, "step": 0, "v_mps": 0.2, "omega_radps": 0.0, "dt_s": 0.05,
              "detections": detections, "sent_s": 0.0}
    fast = _unchecked(Sensors, fields)._detections_look_valid()
    slow = _slow_verdict(_unchecked(Sensors, fields)._check_detections_slowly)
    assert slow or not fast
    if fast:  # and both keep the same triples
        a, b = _unchecked(Sensors, fields), _unchecked(Sensors, fields)
        a._detections_look_valid()
        b._check_detections_slowly()
        assert a.detections == b.detections


def _wire_variants(example):
    """The example's map, and maps one change away from it, as msgpack gives them back."""
    data = _map(example)
    variants = [data, {**data, "extra": 1}, {**data, "v": [SCHEMA_MAJOR, SCHEMA_MINOR + 1], "extra": 1}]
    variants += [{**data, "v": v} for v in (None, [1], [True, 0], [1.0, 0], [SCHEMA_MAJOR + 1, 0], [1, "0"],
                                            [SCHEMA_MAJOR, SCHEMA_MINOR, 0])]
    newer = [SCHEMA_MAJOR, SCHEMA_MINOR + 1]
    for key in data:
        dropped = {k: v for k, v in data.items() if k != key}
        variants += [dropped, {**dropped, "extra": 1}, {**dropped, "extra": 1, "v": newer}]  # same length, a field short
        variants += [{**data, key: value} for value in ODD_VALUES]
    variants += [{**data, b"extra": 1}, {**data, b"x": 1, "y": 1}]  # keys msgpack gives as bytes
    for variant in variants:
        try:
            raw = msgpack.packb(variant)
        except (OverflowError, TypeError):  # not sendable (10**400)
            continue
        yield raw, msgpack.unpackb(raw)


def _outcome(build):
    """What decoding gave: the error's text, or the message with the type of each field (1 == 1.0 == True)."""
    try:
        msg = build()
    except ProtocolError as exc:
        return "error", str(exc)
    from dataclasses import fields

    return type(msg), msg, [type(getattr(msg, f.name)) for f in fields(msg)]


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda m: m.KIND)
def test_decode_fast_path_builds_what_from_map_builds(example):
    """The generated decoder of each kind either declines (None) or builds the
    message ``from_map`` builds; ``decode`` then gives what ``from_map`` gives,
    the same message or the same error."""
    from protocol.messages import _FAST_FROM_MAP, from_map

    fast = _FAST_FROM_MAP[example.KIND]
    assert fast(_map(example)) == example  # a valid message takes the fast path
    declined = built = 0
    for raw, data in _wire_variants(example):
        expected = _outcome(lambda: from_map(data))
        got = fast(data) if data.get("kind") == example.KIND else None  # decode picks it by kind
        if got is None:
            declined += 1
        else:
            built += 1
            assert _outcome(lambda: got) == expected, data
        assert _outcome(lambda: decode(raw)) == expected, data
    assert declined > 0 and built > 0
