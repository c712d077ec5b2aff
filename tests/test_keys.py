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
    assert k.belief_request("r3") == "swarmloc/lab/robot/r3/belief/request"
    assert k.belief_reply("r3") == "swarmloc/lab/robot/r3/belief/reply"
    assert k.alive_agent("r4") == "swarmloc/lab/alive/agent/r4"
    assert k.all_robots("estimate") == "swarmloc/lab/robot/*/estimate"
    assert k.clock == "swarmloc/lab/clock" and k.anchor == "swarmloc/lab/anchor"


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
             k.belief_request("r1"), k.belief_reply("r1"), k.ready("r1"), k.duty("r1")}
    assert built == {k.robot("r1", leaf) for leaf in Leaf.ALL}
