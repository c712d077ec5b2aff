"""Key expressions: one prefix per team, validated ids, wildcards."""

from __future__ import annotations

import pytest

from protocol.ids import IdError
from protocol.keys import Keys, Leaf


def test_keys_are_built_from_one_prefix():
    k = Keys("lab")
    assert k.prefix == "swarmloc/lab"
    assert k.odom("r1") == "swarmloc/lab/robot/r1/odom"
    assert k.detection("r2") == "swarmloc/lab/robot/r2/detection"
    assert k.belief_request("r3", "r1") == "swarmloc/lab/robot/r3/belief/request/r1"
    assert k.belief_reply("r3", "r1") == "swarmloc/lab/robot/r3/belief/reply/r1"
    assert k.anchor("r2") == "swarmloc/lab/robot/r2/anchor"
    assert k.alive_agent("r4") == "swarmloc/lab/alive/agent/r4"
    assert k.all_robots("estimate") == "swarmloc/lab/robot/*/estimate"
    assert k.all_robots("belief/reply") == "swarmloc/lab/robot/*/belief/reply/*"
    assert k.clock == "swarmloc/lab/clock"


@pytest.mark.parametrize("bad", ["a/b", "*", "**", "$x", "", "r 1"])
def test_ids_that_could_break_a_key_are_refused(bad):
    with pytest.raises(IdError):
        Keys("lab").odom(bad)
    with pytest.raises(IdError):
        Keys(bad)


def test_robot_of_reads_ids_back_even_for_a_team_named_robot():
    k = Keys("robot")
    assert k.robot_of(k.estimate("r7")) == "r7"
    assert k.robot_of(k.alive_agent("agent")) == "agent"
    with pytest.raises(ValueError):
        k.robot_of("swarmloc/other/robot/r1/odom")
    with pytest.raises(ValueError):
        k.robot_of(k.clock)


def test_every_robot_key_is_built_from_a_named_leaf():
    k = Keys("lab")
    built = {k.prior("r1"), k.sensors("r1"), k.odom("r1"), k.detection("r1"), k.truth("r1"), k.estimate("r1"),
             k.belief_request("r1", "r2").rpartition("/")[0], k.belief_reply("r1", "r2").rpartition("/")[0],
             k.ready("r1"), k.duty("r1"), k.anchor("r1")}
    assert built == {k.robot("r1", leaf) for leaf in Leaf.ALL}


def test_every_key_names_the_sender_its_messages_must_name():
    from protocol.messages import Estimate, ProtocolError

    k = Keys("lab")
    assert k.sender_of(k.belief_reply("r1", "r3")) == "r3"
    assert k.sender_of(k.belief_request("r1", "r3")) == "r3"
    assert k.sender_of(k.anchor("r2")) == "r2"
    assert k.sender_of(k.estimate("r2")) == "r2"
    assert k.sender_of(k.sensors("r2")) == "r2"
    assert k.sender_of(k.clock) == "simhub"
    est = Estimate("r3", 0.1, 0, 0.0, 0.0, 0.0, (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0))
    assert k.check_sender(k.estimate("r3"), est) is est
    with pytest.raises(ProtocolError, match="from 'r3' on a key of 'r2'"):
        k.check_sender(k.estimate("r2"), est)
    with pytest.raises(ProtocolError, match="no sender"):
        k.check_sender("swarmloc/other/robot/r3/estimate", est)
