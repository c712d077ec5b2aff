"""Every Zenoh key expression of swarmloc, built from one prefix per team.

    swarmloc/<team>/clock                         Tick          simhub -> viewer, launcher
    swarmloc/<team>/anchor                        Anchor        stationary agent -> agents (once per period)
    swarmloc/<team>/robot/<id>/prior              Prior         simhub -> agent <id>
    swarmloc/<team>/robot/<id>/sensors            Sensors       simhub -> agent <id>: its odometry and detections of one step
    swarmloc/<team>/robot/<id>/odom               Odometry      a sensor bridge -> agent <id> (the same, one message each)
    swarmloc/<team>/robot/<id>/detection          Detection     a sensor bridge -> agent <id>
    swarmloc/<team>/robot/<id>/truth              Truth         simhub -> viewer, evaluator (never agents)
    swarmloc/<team>/robot/<id>/estimate           Estimate      agent <id> -> simhub barrier, viewer, launcher
    swarmloc/<team>/robot/<id>/belief/request     BeliefRequest agent -> agent <id>
    swarmloc/<team>/robot/<id>/belief/reply       Belief, Refusal  agent -> agent <id>
    swarmloc/<team>/robot/<id>/ready              Ready         agent <id> -> simhub, before step 0
    swarmloc/<team>/robot/<id>/duty               Duty          agent <id> -> robot <id>'s controller (--anchors schedule)
    swarmloc/<team>/alive/agent/<id>              liveliness token of agent <id>
    swarmloc/<team>/alive/simhub                  liveliness token of the simhub
    swarmloc/<team>/alive/observer/<name>         liveliness token of an observer (launcher, viewer)

Agents subscribe only to their own robot's keys, the anchor, and liveliness.
``docs/protocol.md`` lists the same keys with their messages for implementers.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.ids import validate_robot_id

ROOT = "swarmloc"
DEFAULT_TEAM = "team"


class Leaf:
    """The last part of a robot's key, ``<prefix>/robot/<id>/<leaf>``."""

    PRIOR = "prior"
    SENSORS = "sensors"
    ODOM = "odom"
    DETECTION = "detection"
    TRUTH = "truth"
    ESTIMATE = "estimate"
    BELIEF_REQUEST = "belief/request"
    BELIEF_REPLY = "belief/reply"
    READY = "ready"
    DUTY = "duty"
    ALL = (PRIOR, SENSORS, ODOM, DETECTION, TRUTH, ESTIMATE, BELIEF_REQUEST, BELIEF_REPLY, READY, DUTY)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one team."""

    team: str = DEFAULT_TEAM

    def __post_init__(self) -> None:
        validate_robot_id(self.team)  # the same safe alphabet

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.team}"

    def robot(self, robot_id: str, leaf: str) -> str:
        return f"{self.prefix}/robot/{validate_robot_id(robot_id)}/{leaf}"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    @property
    def anchor(self) -> str:
        return f"{self.prefix}/anchor"

    def prior(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.PRIOR)

    def sensors(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.SENSORS)

    def odom(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.ODOM)

    def detection(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.DETECTION)

    def truth(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.TRUTH)

    def estimate(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.ESTIMATE)

    def belief_request(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.BELIEF_REQUEST)

    def belief_reply(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.BELIEF_REPLY)

    def ready(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.READY)

    def duty(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.DUTY)

    def alive_agent(self, robot_id: str) -> str:
        return f"{self.prefix}/alive/agent/{validate_robot_id(robot_id)}"

    @property
    def alive_simhub(self) -> str:
        return f"{self.prefix}/alive/simhub"

    def alive_observer(self, name: str) -> str:
        """Token of an observer (the launcher, a viewer): declared after its subscribers."""
        return f"{self.prefix}/alive/observer/{validate_robot_id(name)}"

    @property
    def all_alive_observers(self) -> str:
        return f"{self.prefix}/alive/observer/*"

    # Wildcards for subscribers.
    def all_robots(self, leaf: str) -> str:
        return f"{self.prefix}/robot/*/{leaf}"

    @property
    def all_alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    @property
    def all_belief_traffic(self) -> str:
        return self.all_robots("belief/*")

    def robot_of(self, key: str) -> str:
        """The robot id inside a ``<prefix>/robot/<id>/...`` or ``<prefix>/alive/agent/<id>`` key."""
        head = self.prefix + "/"
        rest = key[len(head):].split("/") if key.startswith(head) else []
        if len(rest) >= 2 and rest[0] == "robot":
            return validate_robot_id(rest[1])
        if len(rest) >= 3 and rest[:2] == ["alive", "agent"]:
            return validate_robot_id(rest[2])
        raise ValueError(f"no robot id of team {self.team!r} in key {key!r}")
