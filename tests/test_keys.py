"""Key expressions: one prefix per team, validated ids, wildcards."""

from __future__ import annotations

import pytest

from protocol.ids import IdError
from protocol.keys import Keys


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


def test_an_agents_warm_up_poke_matches_no_other_key_of_the_team():
    import inspect

    import zenoh

    k = Keys("lab")
    poke = k.warm_up("r1")
    # Every key Keys builds: its properties, its per-robot keys (of another robot),
    # and the wildcard over all robots of each of their leaves.
    keys = [getattr(k, name) for name, v in inspect.getmembers(Keys) if isinstance(v, property)]
    per_robot = [getattr(k, name) for name, v in inspect.getmembers(Keys, inspect.isfunction)
                 if not name.startswith("_") and name not in ("robot", "robot_of", "all_robots", "warm_up")]
    keys += [f("r2") for f in per_robot]
    leaves = {key.split("/robot/r2/", 1)[1] for key in keys if "/robot/r2/" in key}
    assert {"sensors", "estimate", "belief/request", "belief/reply"} <= leaves
    keys += [k.all_robots(leaf) for leaf in leaves]
    assert not [key for key in keys if zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(poke))]
    assert zenoh.KeyExpr(k.all_robots("warm-up")).intersects(zenoh.KeyExpr(poke))  # the check can see a match
    assert zenoh.KeyExpr(k.prefix + "/**").intersects(zenoh.KeyExpr(poke))  # a tool that takes everything sees pokes
