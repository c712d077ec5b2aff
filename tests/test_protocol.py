"""Messages: round trips, and one clear ProtocolError for every bad input."""

from __future__ import annotations

import math
from pathlib import Path

import msgpack
import pytest

from agent.fusion import ALL_FUSION_RULES
from protocol.ids import IdError, validate_robot_id
from protocol.messages import (
    FUSION_RULES,
    MAX_COORDINATE_M,
    MAX_INPUT_GAP_S,
    MAX_MISSED_STEPS,
    MAX_SPEED_MPS,
    MAX_STAMP_S,
    MAX_TURN_RATE_RADPS,
    MAX_VARIANCE,
    MAX_SHARED_NUMBERS,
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
    Answer,
    Duty,
    End,
    Frame,
    Missed,
    Motion,
    Seen,
    Through,
    decode,
    layout,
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
    Motion("robot1", 12.345, 0.2, -0.1),
    Frame("robot1", 12.5, (("robot2", 2.5, -3.1), ("lm7", 4.0, 0.2))),
    Through("simhub", 12.5, "robot1"),
    Seen("robot1", 12.5, "robot2", 2.5, -3.1, 1.5, -2.0, 0.3, COV, False),
    Answer("robot2", 12.5, "robot1", "target", "fused", 1.0, 0.5, -0.2, COV),
    Duty("robot3", 40.0, 50.0),
    End("simhub", 50.0, 1000),
    Missed("r2", 0.15, 1, ((0.1, 0.2, -0.4, 0.05), (0.15, 0.2, -0.3, 0.05))),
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
        if key in ("kind",) or key in layout(type(msg)).optional:
            continue
        broken = {k: v for k, v in data.items() if k != key}
        with pytest.raises(ProtocolError):
            decode(_bad(broken))


def test_a_belief_of_an_older_minor_version_without_shared_numbers_decodes_with_none_shared():
    """1.5 added Belief.shared; a 1.4 sender leaves it out, and a wrong one is refused."""
    data = _map(Belief("r2", 0.05, 0, "r1", 0.5, 1.5, -2.0, 0.3, COV, (0.1, 0.0, 0.0, 0.1, 0.0, 0.01)))
    assert decode(_bad(data)).shared == (0.1, 0.0, 0.0, 0.1, 0.0, 0.01)
    old = {k: v for k, v in data.items() if k != "shared"} | {"v": [1, 4]}
    assert decode(_bad(old)).shared == ()
    assert layout(Belief).optional == {"shared", "rule"}
    # At its default it is left out: the paper's rule sends the bytes of 1.4.
    plain = Belief("r2", 0.05, 0, "r1", 0.5, 1.5, -2.0, 0.3, COV)
    assert "shared" not in plain.to_map() and decode(plain.encode()) == plain
    for bad, why in (([0.1, math.nan], "shared\\[1\\] must be finite"), ("abc", "shared must be a list"),
                     ([0.0] * (MAX_SHARED_NUMBERS + 1), "at most")):
        with pytest.raises(ProtocolError, match=why):
            decode(_bad({**data, "shared": bad}))


def test_the_pairwise_rules_factor_goes_with_seen_and_a_joint_answer_and_is_left_out_otherwise():
    """1.6 added Seen.factor and Answer.factor, with corrects "both", and Answer.shared."""
    factor = tuple(0.1 * k for k in range(9))
    seen = Seen("robot1", 12.5, "robot2", 2.5, -3.1, 1.5, -2.0, 0.3, COV, False, factor)
    both = Answer("robot2", 12.5, "robot1", "both", "gated", 1.0, 0.5, -0.2, COV, factor)
    given = Answer("robot2", 12.5, "robot1", "observer", "none", 1.0, 0.5, -0.2, COV, shared=(0.1,) * 6)
    assert decode(seen.encode()) == seen and decode(both.encode()) == both and decode(given.encode()) == given
    assert layout(Seen).optional == {"factor", "rule", "held", "relayed", "more"}
    assert layout(Answer).optional == {"factor", "shared", "rule", "relayed", "more", "held"}
    plain = Seen("robot1", 12.5, "robot2", 2.5, -3.1, 1.5, -2.0, 0.3, COV, False)
    assert "factor" not in plain.to_map()  # the paper's rule sends the bytes of 1.5
    old = {k: v for k, v in _map(plain).items()} | {"v": [1, 5]}
    assert decode(_bad(old)).factor == ()
    for data, why in (({**_map(seen), "factor": [0.1] * 4}, "factor must be 9 numbers"),
                      ({**_map(both), "factor": []}, "a joint update carries"),
                      ({**_map(both), "corrects": "observer", "outcome": "none"}, "a joint update carries"),
                      ({**_map(both), "outcome": "none"}, "does not go with"),
                      ({**_map(both), "shared": [0.1] * 6}, "shared numbers go with corrects 'observer'")):
        with pytest.raises(ProtocolError, match=why):
            decode(_bad(data))


START = (0.0, 1.0, 2.0, 0.1, *COV)
SECTION = ("robot2", 12.0, 6, 4, START, ((11.9, 0.2, -0.1), (12.0, (("robot1", 2.0, 0.5), ("lm3", 4.0, -0.2)))))


def test_the_relay_rules_inputs_go_with_a_relay_seen_and_an_inputs_answer_and_bad_ones_are_refused():
    """1.8 added Seen.held, .relayed and .more, Answer.relayed and .more, and corrects "inputs"."""
    seen = Seen("robot1", 12.5, "robot2", 2.5, -3.1, 1.5, -2.0, 0.3, COV, False, (), "relay",
                (("robot1", 12.5, 5, 7), ("robot2", 12.0, 6, 4)), (SECTION,), True)
    answer = Answer("robot2", 12.5, "robot1", "inputs", "none", 1.0, 0.5, -0.2, COV, rule="relay",
                    relayed=(SECTION,), held=(("robot2", 12.5, 1, 3),))
    assert decode(seen.encode()) == seen and decode(answer.encode()) == answer
    plain = Seen("robot1", 12.5, "robot2", 2.5, -3.1, 1.5, -2.0, 0.3, COV, False)
    assert not {"held", "relayed", "more"} & set(plain.to_map())  # the other rules send the bytes of 1.7
    section = list(SECTION)
    for data, why in (({**_map(seen), "rule": "ekf"}, "relayed inputs go with the relay rule"),
                      ({**_map(answer), "corrects": "observer"}, "relayed inputs go with corrects 'inputs'"),
                      ({**_map(answer), "corrects": "none", "relayed": []}, "relayed inputs go with corrects"),
                      ({**_map(answer), "rule": "pairwise"}, "relayed inputs go with the relay rule"),
                      ({**_map(seen), "held": [["robot1", 12.5, 5]]}, r"held\[0\] must be"),
                      ({**_map(seen), "held": [["robot1", 12.5, -1, 3]]}, "bound_rank must be >= 0"),
                      ({**_map(seen), "relayed": [section[:5]]}, r"relayed\[0\] must be"),
                      ({**_map(seen), "relayed": [[*section[:4], [0.0, 1.0], section[5]]]}, "start must be"),
                      ({**_map(seen), "relayed": [[*section[:5], [[11.9, 0.2]]]]}, "detections must be a list"),
                      ({**_map(seen), "relayed": [[*section[:5], [[math.nan, 0.2, 0.1]]]]}, "stamp_s must be finite"),
                      ({**_map(seen), "relayed": [[*section[:5], [[1.0, 0.2, 1e3]]]]}, "omega_radps must be within"),
                      ({**_map(seen), "relayed": [[*section[:5], [[1.0, [["robot1", -2.0, 0.1]]]]]]},
                       "range_m must be >= 0"),
                      ({**_map(seen), "relayed": [[*section[:5], [[1.0, [["robot2", 2.0, 0.1]]]]]]},
                       "robot 'robot2' cannot detect itself"),
                      ({**_map(seen), "more": 1}, "more must be true or false")):
        with pytest.raises(ProtocolError, match=why):
            decode(_bad(data))


@pytest.mark.parametrize("msg", [m for m in EXAMPLES if m.KIND in ("odom", "sensors", "motion", "missed")],
                         ids=lambda m: m.KIND)
def test_a_control_beyond_any_robots_is_refused_as_a_fault(msg):
    """A speed, turn rate or step past its bound would overflow a filter's covariance: the message is refused."""
    limits = {"v_mps": MAX_SPEED_MPS, "omega_radps": MAX_TURN_RATE_RADPS, "dt_s": MAX_INPUT_GAP_S}
    data = _map(msg)
    for key, limit in limits.items():
        at_limit = -limit if key != "dt_s" else limit
        for value, ok in ((at_limit, True), (1.01 * at_limit, False), (1e160, False)):
            if msg.KIND == "missed":
                index = ("stamp_s", "v_mps", "omega_radps", "dt_s").index(key)
                controls = [list(c) for c in data["controls"]]
                controls[-1][index] = value
                changed = {**data, "controls": controls}
            elif key in data:
                changed = {**data, key: value}
            else:
                continue
            if ok:
                decode(_bad(changed))
            else:
                with pytest.raises(ProtocolError, match=f"{key} must be (within|at most)"):
                    decode(_bad(changed))


@pytest.mark.parametrize("msg", [m for m in EXAMPLES if "x_m" in _map(m)], ids=lambda m: m.KIND)
def test_a_position_beyond_a_million_kilometres_is_refused(msg):
    data = _map(msg)
    for key in ("x_m", "y_m"):
        decode(_bad({**data, key: -MAX_COORDINATE_M}))
        with pytest.raises(ProtocolError, match=f"{key} must be within"):
            decode(_bad({**data, key: 1.7e308}))


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.KIND)
def test_a_stamp_beyond_three_thousand_years_or_a_variance_beyond_a_coordinates_square_is_refused(msg):
    """A Prior stamped 1.7e308 s raised OverflowError in a time-stamped agent as it
    counted its grid from it; a variance of 1e200 overflowed the check of positive
    definiteness, and a covariance of 1e300 the agent's next prediction."""
    data = _map(msg)
    decode(_bad({**data, "stamp_s": -MAX_STAMP_S}))
    with pytest.raises(ProtocolError, match="stamp_s must be within"):
        decode(_bad({**data, "stamp_s": 1.7e308}))
    for key in [k for k in ("cov", "observer_cov") if k in data]:
        for k, variance in ((0, MAX_VARIANCE), (8, MAX_VARIANCE)):
            cov = [0.0] * 9
            cov[0] = cov[4] = cov[8] = 1.0
            cov[k] = variance
            decode(_bad({**data, key: cov}))
            cov[k] = 1e200
            with pytest.raises(ProtocolError, match=f"{key} holds a variance above"):
                decode(_bad({**data, key: cov}))


def test_a_belief_seen_and_answer_name_their_senders_fusion_rule_and_an_older_sender_names_none():
    """1.7 added ``rule`` to the three messages that carry a belief to be fused."""
    sent = (Belief("r2", 0.05, 0, "r1", 0.5, 1.5, -2.0, 0.3, COV, rule="ci"),
            Seen("robot1", 12.5, "robot2", 2.5, -3.1, 1.5, -2.0, 0.3, COV, False, (0.1,) * 9, "pairwise"),
            Answer("robot2", 12.5, "robot1", "observer", "none", 1.0, 0.5, -0.2, COV, shared=(0.1,) * 6,
                   rule="split-ci"))
    for msg in sent:
        assert decode(msg.encode()) == msg and msg.to_map()["rule"] == msg.rule
        old = {k: v for k, v in _map(msg).items() if k != "rule"} | {"v": [1, 6]}
        assert decode(_bad(old)).rule == ""
        for bad, why in (("kalman", "rule must be one of"), (3, "rule must be one of")):
            with pytest.raises(ProtocolError, match=why):
                decode(_bad({**_map(msg), "rule": bad}))
    with pytest.raises(ProtocolError, match="a factor goes with the pairwise rule, not 'ekf'"):
        decode(_bad({**_map(sent[1]), "rule": "ekf"}))
    # The protocol's rule names are the agents' rules.
    assert set(FUSION_RULES) == set(ALL_FUSION_RULES)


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


@pytest.mark.parametrize("controls, why", [
    ([], "a list of 1 to 1000"),
    ([[0.1, 0.2, 0.0, 0.05]] * (MAX_MISSED_STEPS + 1), "a list of 1 to 1000"),
    ([[0.1, 0.2, 0.0]], r"controls\[0\] must be \[stamp_s, v_mps, omega_radps, dt_s\]"),
    ([[0.1, 0.2, math.nan, 0.05]], r"controls\[0\].omega_radps must be finite"),
    ([[0.1, 0.2, 0.0, -0.05]], r"controls\[0\].dt_s must be >= 0"),
])
def test_missed_rejects_bad_controls(controls, why):
    data = _map(next(m for m in EXAMPLES if isinstance(m, Missed)))
    with pytest.raises(ProtocolError, match=why):
        decode(_bad({**data, "controls": controls}))


def test_integers_are_accepted_for_floats_and_kept_as_floats():
    data = _map(EXAMPLES[5])
    back = decode(_bad({**data, "x_m": 2, "cov": [1, 0, 0, 0, 1, 0, 0, 0, 1]}))
    assert back.x_m == 2.0 and type(back.x_m) is float
    assert back.cov == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0) and all(type(c) is float for c in back.cov)


def test_every_field_declares_its_rule():
    """Validation is declared next to each field's type: a field without a rule cannot exist."""
    from protocol.messages import field_rules

    for cls in MESSAGE_TYPES.values():
        rules = field_rules(cls)
        assert [name for name, _ in rules] == [f.name for f in __import__("dataclasses").fields(cls)]
        assert all(callable(rule) for _, rule in rules)


# --- docs/protocol.md describes these same messages, for implementers elsewhere

DOC = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()


def _documented_fields(heading: str) -> list[str]:
    section = DOC.split(f"### {heading}\n", 1)[1].split("\n### ", 1)[0].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    return [row.split("`")[1] for row in rows]


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=lambda c: c.KIND)
def test_the_protocol_document_lists_every_field_of_every_message(cls):
    import dataclasses

    payload = [f.name for f in dataclasses.fields(cls) if f.name not in ("sender", "stamp_s")]
    assert _documented_fields(f"{cls.__name__} (`{cls.KIND}`)") == payload
    assert _documented_fields("Header (every message)") == ["sender", "stamp_s"]


def test_the_protocol_documents_worked_example_decodes_to_what_it_says():
    hex_block = DOC.split("and on the wire these 89 bytes", 1)[1].split("`87` opens", 1)[0]
    raw = bytes.fromhex(" ".join(line.strip() for line in hex_block.splitlines()[1:] if line.startswith("    ")))
    assert len(raw) == 89
    assert decode(raw) == BeliefRequest("r1", 2.5, 49, "r2", 1.25)
    assert BeliefRequest("r1", 2.5, 49, "r2", 1.25).encode() == raw


def test_the_protocol_documents_schedule_is_the_one_processes_compute():
    import hashlib

    from protocol.schedule import stationary_robot

    team, seed, k_steps = ("a", "b", "c", "d"), 7, 10

    def draw(q: int, m: int) -> int:
        digest = hashlib.blake2b(f"swarmloc-anchor:{seed}:{q}".encode(), digest_size=8).digest()
        return int.from_bytes(digest, "little") % m

    picks = [draw(0, len(team))]
    for q in range(1, 40):
        picks.append((picks[-1] + 1 + draw(q, len(team) - 1)) % len(team))
    assert [team[picks[k // k_steps]] for k in range(400)] == [stationary_robot(seed, k, team, k_steps) for k in range(400)]
    assert "swarmloc-anchor:<seed>:<q>" in DOC and "digest_size = 8" in DOC


def test_the_protocol_document_lists_every_key():
    from protocol.keys import Keys, Leaf

    k = Keys("team")
    for leaf in Leaf.ALL:
        tail = "/<from>" if leaf in Leaf.FROM_SENDER else ""
        assert f"`swarmloc/<team>/robot/<id>/{leaf}{tail}`" in DOC
    for key in (k.clock, k.alive_simhub):
        assert f"`{key.replace('/team/', '/<team>/')}`" in DOC


def test_a_message_over_the_size_limit_is_refused_unread():
    from protocol.messages import MAX_MESSAGE_BYTES

    big = msgpack.packb({"kind": "odom", "v": [1, 0], "pad": "x" * MAX_MESSAGE_BYTES})
    with pytest.raises(ProtocolError, match="over the 65536-byte limit"):
        decode(big)
    largest = Sensors("r1", 0.05, 0, 0.2, -0.4, 0.05, tuple(("L2", 7.0, 0.5) for _ in range(1000)), 1.7e9)
    assert len(largest.encode()) < MAX_MESSAGE_BYTES and decode(largest.encode()) == largest
