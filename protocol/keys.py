"""Every Zenoh key expression of swarmloc, built from one prefix per team.

    swarmloc/<team>/clock                         Tick          simhub -> viewer, launcher
    swarmloc/<team>/robot/<id>/prior              Prior         simhub -> agent <id>
    swarmloc/<team>/robot/<id>/sensors            Sensors       simhub -> agent <id>: its odometry and detections of one step
    swarmloc/<team>/robot/<id>/odom               Odometry      a sensor bridge -> agent <id> (the same, one message each)
    swarmloc/<team>/robot/<id>/detection          Detection     a sensor bridge -> agent <id>
    swarmloc/<team>/robot/<id>/truth              Truth         simhub -> viewer, evaluator (never agents)
    swarmloc/<team>/robot/<id>/estimate           Estimate      agent <id> -> simhub barrier, viewer, launcher
    swarmloc/<team>/robot/<id>/belief/request/<from>  BeliefRequest, Seen   agent <from> -> agent <id>
    swarmloc/<team>/robot/<id>/belief/reply/<from>    Belief, Refusal, Answer  agent <from> -> agent <id>
    swarmloc/<team>/robot/<id>/anchor             Anchor        agent <id>, while it stands -> agents (once per period)
    swarmloc/<team>/robot/<id>/ready              Ready         agent <id> -> simhub, before step 0
    swarmloc/<team>/robot/<id>/duty               Duty          agent <id> -> robot <id>'s controller (--anchors schedule)
    swarmloc/<team>/alive/agent/<id>              liveliness token of agent <id>
    swarmloc/<team>/alive/simhub                  liveliness token of the simhub
    swarmloc/<team>/alive/observer/<name>         liveliness token of an observer (launcher, viewer)

Every key a message travels on names its sender: a robot's agent publishes
only on keys that hold its own id (``robot/<id>/...`` or ``.../<from>``),
which is what the access control of a secure run enforces
(``protocol.security``). Agents subscribe only to their own robot's keys,
the anchors, and liveliness.
``docs/protocol.md`` lists the same keys with their messages for implementers.
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import Any

from protocol.ids import SIMHUB, validate_robot_id
from protocol.messages import WrongSender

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
    ANCHOR = "anchor"
    ALL = (PRIOR, SENSORS, ODOM, DETECTION, TRUTH, ESTIMATE, BELIEF_REQUEST, BELIEF_REPLY, READY, DUTY, ANCHOR)
    # Leaves of keys that end in their sender's id: ``robot/<to>/<leaf>/<from>``.
    FROM_SENDER = (BELIEF_REQUEST, BELIEF_REPLY)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one team."""

    team: str = DEFAULT_TEAM

    def __post_init__(self) -> None:
        validate_robot_id(self.team, "team name")  # the same safe alphabet

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.team}"

    def robot(self, robot_id: str, leaf: str) -> str:
        return f"{self.prefix}/robot/{validate_robot_id(robot_id)}/{leaf}"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def anchor(self, robot_id: str) -> str:
        return self.robot(robot_id, Leaf.ANCHOR)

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

    def belief_request(self, robot_id: str, sender: str) -> str:
        """Where ``sender`` asks agent ``robot_id`` (a BeliefRequest, a Seen)."""
        return f"{self.robot(robot_id, Leaf.BELIEF_REQUEST)}/{validate_robot_id(sender)}"

    def belief_reply(self, robot_id: str, sender: str) -> str:
        """Where ``sender`` answers agent ``robot_id`` (a Belief, a Refusal, an Answer)."""
        return f"{self.robot(robot_id, Leaf.BELIEF_REPLY)}/{validate_robot_id(sender)}"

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
        """Every robot's ``leaf`` keys (from every sender, for ``Leaf.FROM_SENDER``)."""
        return f"{self.prefix}/robot/*/{leaf}" + ("/*" if leaf in Leaf.FROM_SENDER else "")

    @property
    def all_alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    def to_robot(self, robot_id: str, leaf: str) -> str:
        """What every sender publishes to ``robot_id`` on ``leaf`` (one of ``Leaf.FROM_SENDER``)."""
        return f"{self.robot(robot_id, leaf)}/*"

    @property
    def all_anchors(self) -> str:
        return self.all_robots(Leaf.ANCHOR)

    @property
    def all_belief_traffic(self) -> str:
        return f"{self.prefix}/robot/*/belief/**"

    def sender_of(self, key: str) -> str:
        """The sender a message on ``key`` must name: the simhub on the clock,
        ``<from>`` on a ``Leaf.FROM_SENDER`` key, else the key's robot (a
        robot's inputs name the robot they are for)."""
        if key == self.clock:
            return SIMHUB
        head = self.prefix + "/robot/"
        rest = key[len(head):].split("/") if key.startswith(head) else []
        # Not validated: a message's own sender is, and must equal this.
        if len(rest) == 4 and f"{rest[1]}/{rest[2]}" in Leaf.FROM_SENDER:
            return rest[3]
        if len(rest) >= 2:
            return rest[0]
        raise ValueError(f"no sender of team {self.team!r} in key {key!r}")

    def check_sender(self, key: str, msg: Any) -> Any:
        """``msg`` if it names the sender its key allows; else ProtocolError.
        With access control on, only that sender can publish on the key."""
        try:
            owner = self.sender_of(key)
        except ValueError as exc:
            raise WrongSender(str(exc)) from None
        if msg.sender != owner:
            raise WrongSender(f"a {msg.KIND} from {msg.sender!r} on a key of {owner!r}")
        return msg

    def robot_of(self, key: str) -> str:
        """The robot id inside a ``<prefix>/robot/<id>/...`` or ``<prefix>/alive/agent/<id>`` key."""
        head = self.prefix + "/"
        rest = key[len(head):].split("/") if key.startswith(head) else []
        if len(rest) >= 2 and rest[0] == "robot":
            return validate_robot_id(rest[1])
        if len(rest) >= 3 and rest[:2] == ["alive", "agent"]:
            return validate_robot_id(rest[2])
        raise ValueError(f"no robot id of team {self.team!r} in key {key!r}")
