"""The agent of one robot as a state machine over protocol messages.

No transport, no clock of its own: ``handle(msg, now_s)`` takes one input and
returns what to send (``Send``: a channel, a destination robot, a message).
The transport (``agent.process``) maps channels to Zenoh keys; the unit
tests drive several nodes through an in-memory bus instead.

One step k of robot i (``docs/protocol.md``, "One step, across processes"):

1. Inputs: Sensors(k), or Odometry(k) and the Detection(k) messages it
   announces (a sensor bridge may send either form).
2. If i stands still at k (``protocol.schedule.Schedule``): no prediction, no fusion.
   At the first step of its period it announces its position (Anchor).
   It is final at once.
3. Otherwise i predicts, ranks itself by d_i = |p_i - p_anchor| (ties by id)
   and sends one BeliefRequest(k, d_i) to each robot it detected, except:
   - the anchor's belief does not change during its period, so i asks it
     once a period and keeps the answer for its later detections of it;
   - a robot that i's own detection places clearly farther from the anchor
     than i is expected to refuse (4.), so i does not ask it
     (``agent.ordering.unasked_by_sight``; counted as ``skipped_by_sight``).
4. A robot j asked by i answers with its final belief at k if j is the
   anchor or (d_j, j) < (d_i, i), once j is final; otherwise at once with
   Refusal("order"). Waits point only toward smaller keys and end at the
   anchor, so nothing deadlocks.
5. When every detection is answered, i fuses the beliefs in order of the
   partners' keys, publishes Estimate(k), and answers the requests that
   were waiting for it.

In real time a step that waits longer than ``reply_timeout_s`` for replies
(or for the anchor) skips what is missing and counts it. Memory is O(1) in
the run's length: one pose and covariance, inputs only as far as the agent
lags behind, and the anchor (position and belief) of the current period.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

from agent.ekf import CHI2_2DOF_99, Outcome
from agent.filter import ControlNoise, MeasurementNoise, RobotFilter
from agent.fusion import FUSION_RULES, given_away, make_rule, names_another_rule
from agent.histogram import LatencyHistogram
from agent.models import Cov3, Pose, cov3_of, rowmajor_of
from agent.ordering import DEFAULT_SIGHT_MARGIN_SIGMA, RankKey, may_fuse, rank_key, sight_gaps_sigma, unasked_by_sight
from protocol import rejections as rj
from protocol.keys import Leaf
from protocol.messages import (
    Anchor,
    Belief,
    BeliefRequest,
    Detection,
    Estimate,
    Message,
    Missed,
    Odometry,
    Prior,
    Ready,
    Refusal,
    Sensors,
)
from protocol.schedule import Schedule

# Channels of outgoing messages. The team's anchor key, or the leaf of a
# robot's key: the destination's (``Send.to``), or this robot's own.
ANCHOR = Leaf.ANCHOR
ESTIMATE, REQUEST, REPLY, READY = Leaf.ESTIMATE, Leaf.BELIEF_REQUEST, Leaf.BELIEF_REPLY, Leaf.READY
INTER_AGENT_CHANNELS = (ANCHOR, REQUEST, REPLY)


class Send(NamedTuple):
    channel: str
    to: str | None
    msg: Message


@dataclass(frozen=True)
class AgentSettings:
    robot_id: str
    schedule: Schedule  # the team, in order, and who stands still when
    control_noise: ControlNoise = field(default_factory=ControlNoise)
    measurement_noise: MeasurementNoise = field(default_factory=MeasurementNoise)
    gate_nis: float = CHI2_2DOF_99
    # Ask no belief of a teammate our detection places farther from the anchor
    # than us by more than this many standard deviations; 0 always asks.
    sight_margin_sigma: float = DEFAULT_SIGHT_MARGIN_SIGMA
    # None: wait for every reply (lockstep, deterministic). Else skip after this.
    reply_timeout_s: float | None = None
    # Inputs held for future steps at most; more means the agent is hopelessly behind.
    max_buffered_steps: int = 1000
    # Back from a cut, inputs are taken this many steps ahead at most (some 80 minutes at 20 Hz): the agent
    # predicts through every step it missed, so a forged step far ahead would hold it for hours.
    max_jump_steps: int = 100_000
    # Observers (launcher, viewer) whose tokens must be seen before Ready: then our
    # estimates reach them from the first step.
    observers: tuple[str, ...] = ()
    # How an observer folds a teammate's belief into its own (agent.fusion.FUSION_RULES).
    # The whole team must run the same rule.
    fusion: str = "ekf"

    @property
    def team(self) -> tuple[str, ...]:
        return self.schedule.team

    def __post_init__(self) -> None:
        if self.robot_id not in self.team:
            raise ValueError(f"robot {self.robot_id!r} is not in the team {list(self.team)}")
        if len(set(self.team)) != len(self.team):
            raise ValueError(f"the team lists a robot twice: {list(self.team)}")
        if self.fusion not in FUSION_RULES:
            raise ValueError(f"unknown fusion rule {self.fusion!r}; choose from {', '.join(FUSION_RULES)}")

    def make_filter(self, pose: Pose, cov: Cov3, shared: tuple[float, ...] | None = None) -> RobotFilter:
        """This robot's filter, from a prior (or a snapshot, with its rule's ``shared`` state)."""
        rule = make_rule(self.fusion, cov)
        if shared is not None:
            rule.restore(shared, cov)
        return RobotFilter(self.robot_id, pose, cov, self.control_noise, self.measurement_noise, self.gate_nis, rule)


@dataclass
class AgentCounters:
    steps: int = 0
    fused: int = 0
    gated: int = 0
    degenerate: int = 0  # no update existed: the two estimates coincide, or S is not positive definite
    skipped_order: int = 0  # the target ranked after us (or we stood still)
    skipped_by_sight: int = 0  # our detection placed the target clearly after us: not asked (agent.ordering)
    skipped_timeout: int = 0  # no reply before the deadline
    skipped_lost: int = 0  # the target's agent is gone
    skipped_no_anchor: int = 0  # the anchor's position never came
    skipped_rule: int = 0  # the target's belief was of another fusion rule than ours (counted rejected too)
    anchor_reused: int = 0  # detections of the anchor answered by its belief kept for the period (then fused or gated)
    late_steps: int = 0  # the next step's inputs were already waiting
    robot_detections: int = 0  # detections of teammates received
    rejected: int = 0  # invalid or misaddressed input
    failed: int = 0  # inputs whose handling raised (a defect): dropped, the agent went on
    stale: int = 0  # replies or requests for a step no longer current
    dropped_inputs: int = 0  # inputs beyond max_buffered_steps
    too_far: int = 0  # inputs for a step beyond max_buffered_steps ahead: refused
    lost_steps: int = 0  # steps whose inputs never came (paused, cut off): dead-reckoned, no estimate
    lost_detections: int = 0  # real time: announced by a step's odometry, not come within the reply timeout
    missed_steps: int = 0  # missed while cut off, dead-reckoned from their odometry sent afterwards: no estimate

    @property
    def skipped(self) -> int:
        return (self.skipped_order + self.skipped_by_sight + self.skipped_timeout + self.skipped_lost
                + self.skipped_no_anchor + self.skipped_rule)


# One detection as the agent keeps it: (target, range_m, bearing_rad), the
# form Sensors carries on the wire, so its inputs are validated once, on decode.
Sighting = tuple[str, float, float]


@dataclass
class _StepInputs:
    odom: Odometry | Sensors | None = None  # the control of the step: v_mps, omega_radps, dt_s, stamp_s
    detections: list[Sighting] = field(default_factory=list)
    given_up: bool = False  # real time: the detections still missing were waited for long enough

    @property
    def expected(self) -> int:
        """Detections the odometry announced (all of them come with a Sensors)."""
        o = self.odom
        return 0 if o is None else len(o.detections) if isinstance(o, Sensors) else o.n_detections

    @property
    def sent_s(self) -> float:
        """The sender's wall clock at publication (Sensors only), 0.0 if unknown."""
        return self.odom.sent_s if isinstance(self.odom, Sensors) else 0.0

    def complete(self) -> bool:
        return self.odom is not None and (self.given_up or len(self.detections) >= self.expected)


@dataclass
class _StepWork:
    step: int
    stamp_s: float
    key: RankKey
    anchor: str  # the stationary robot of the step
    is_anchor: bool  # whether that is us
    deadline_s: float | None
    started_s: float = 0.0
    had_detections: bool = False
    sent_s: float = 0.0
    # Per target: my detections of it as (range_m, bearing_rad), and its answer
    # (Belief, Refusal or "lost").
    detections: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    answers: dict[str, Belief | Refusal | str] = field(default_factory=dict)
    waiting_for_me: list[BeliefRequest] = field(default_factory=list)

    def answered(self) -> bool:
        return len(self.answers) == len(self.detections)


class AgentNode:
    def __init__(self, settings: AgentSettings) -> None:
        self.settings = settings
        self.me = settings.robot_id
        self.team_set = frozenset(settings.team)
        self.filter: RobotFilter | None = None
        self.counters = AgentCounters()
        self.done_step = -1
        self._final_key: RankKey | None = None
        self._held_control: tuple[float, float, float] | None = None  # (v, ω, dt) of the last step we moved in
        # Cut off and back: the team may be far ahead, so the next inputs are taken
        # however far beyond the buffer's window they are (once, by the jump).
        self._rejoining = False
        self._final_is_anchor = False
        self._final_belief: tuple[Pose, Cov3, tuple[float, ...]] | None = None
        self._inputs: dict[int, _StepInputs] = {}
        self._missed: dict[int, tuple[float, float, float, float]] = {}  # step -> (stamp_s, v, omega, dt), from Missed
        self._anchors: dict[int, tuple[float, float]] = {}
        # The anchor's belief, as it answered our first request of its period.
        # It neither predicts nor fuses while it stands still, so this is its
        # belief at every step of the period: later detections of it need no message.
        self._anchor_belief: tuple[int, Belief] | None = None
        self._announced_period = -1
        self._anchor_sent: Anchor | None = None  # our last anchor announcement, said again to a teammate back
        self._anchor_wait_since_s: float | None = None
        # Real time: since when the next step's inputs are incomplete while it could go on (``_inputs_overdue``).
        # It is cleared whenever that step is taken or skipped, and never set beside the anchor's wait.
        self._inputs_wait_since_s: float | None = None
        self._work: _StepWork | None = None
        self._last_estimate: Estimate | None = None  # the newest one published
        self._early_requests: list[BeliefRequest] = []
        self._seen: set[str] = set()
        self._observers_seen: set[str] = set()
        self._lost: set[str] = set()
        self.log: list[tuple[str, str]] = []  # (kind, text) per refused input; the transport says and clears it
        self.warnings: list[str] = []  # one line per thing a user should know; printed and cleared likewise
        # For steps with detections of teammates: from the step's inputs being
        # complete to its estimate's publication (in-agent), and from the inputs'
        # publication to it (end to end, when the inputs carry ``sent_s``). The
        # transport reports each publication with ``estimate_sent``.
        self.latency = LatencyHistogram()
        self.e2e_latency = LatencyHistogram()
        # End to end again, detection -> corrected estimate: the steps in which a
        # teammate's belief came and was tested (fused, or gated), or was due and
        # missed the deadline (those count at their late publication). It leaves
        # out the steps where no correction was due: the anchor's (it never
        # fuses), and those whose detections were all refused by the order,
        # skipped by sight, or of lost teammates.
        self.e2e_corrected_latency = LatencyHistogram()
        self._timing: dict[int, tuple[float, float, bool]] = {}  # step -> (started_s, sent_s, correction due)

    # --- helpers -----------------------------------------------------------

    def stationary_at(self, step: int) -> str:
        return self.settings.schedule.stationary_at(step)

    def period_of(self, step: int) -> int:
        return self.settings.schedule.period_of(step)

    def _reject(self, kind: str, why: str) -> list[Send]:
        self.counters.rejected += 1
        self.log.append((kind, why))
        return []

    def _estimate(self, step: int, stamp_s: float) -> Estimate:
        f = self.filter
        assert f is not None
        return Estimate(self.me, stamp_s, step, f.pose.x_m, f.pose.y_m, f.pose.yaw_rad, rowmajor_of(f.cov))

    def _belief_for(self, req: BeliefRequest, key: RankKey) -> Belief:
        """Our final belief at ``req.step`` (the step just finalized)."""
        assert self._final_belief is not None and self.done_step == req.step
        pose, cov, shared = self._final_belief
        self.filter.fusion.given()  # type: ignore[union-attr]
        return Belief(self.me, req.stamp_s, req.step, req.sender, key.distance_m,
                      pose.x_m, pose.y_m, pose.yaw_rad, rowmajor_of(cov), shared, self.settings.fusion)

    def _refusal(self, req: BeliefRequest, reason: str) -> Send:
        return Send(REPLY, req.sender, Refusal(self.me, req.stamp_s, req.step, req.sender, reason))

    def queue_lengths(self) -> dict[str, int]:
        """What waits in the agent's buffers: steps of inputs, and teammates' early requests."""
        return {"inputs": len(self._inputs) + len(self._missed), "requests": len(self._early_requests)}

    @property
    def busy(self) -> bool:
        """Whether a step is in hand (waiting for replies, the anchor, or inputs overdue)."""
        return self._work is not None or self._waiting_since_s() is not None

    @property
    def ready(self) -> bool:
        return (self.filter is not None and self._seen >= self.team_set - {self.me}
                and self._observers_seen >= set(self.settings.observers))

    def observer_alive(self, name: str, now_s: float) -> list[Send]:
        was_ready = self.ready
        self._observers_seen.add(name)
        return self._ready_message() if self.ready and not was_ready else []

    def next_deadline_s(self) -> float | None:
        """When ``tick`` next has something to do, or None."""
        if self._work is not None:
            return self._work.deadline_s
        since, timeout = self._waiting_since_s(), self.settings.reply_timeout_s
        return since + timeout if since is not None and timeout is not None else None

    def _waiting_since_s(self) -> float | None:
        """Since when the next step waits for its anchor or, in real time, for inputs overdue; None if it does not."""
        return self._anchor_wait_since_s if self._anchor_wait_since_s is not None else self._inputs_wait_since_s

    # --- inputs ------------------------------------------------------------

    def handle(self, msg: Message, now_s: float) -> list[Send]:
        if isinstance(msg, Sensors):
            return self._on_sensors(msg, now_s)
        if isinstance(msg, Odometry | Detection):
            return self._on_sensor(msg, now_s)
        if isinstance(msg, BeliefRequest):
            return self._on_request(msg, now_s)
        if isinstance(msg, Belief | Refusal):
            return self._on_reply(msg, now_s)
        if isinstance(msg, Anchor):
            return self._on_anchor(msg, now_s)
        if isinstance(msg, Prior):
            return self._on_prior(msg, now_s)
        if isinstance(msg, Missed):
            return self._on_missed(msg, now_s)
        return self._reject(rj.UNEXPECTED, f"unexpected {msg.KIND} message from {msg.sender!r}")

    def rejoin(self) -> list[Send]:
        """We were cut off from the team (paused, or the network) and are back.
        Our newest estimate is said again: a simhub started anew meanwhile has
        not heard it, and would wait for it at its barrier."""
        self._rejoining = True
        return [Send(ESTIMATE, None, self._last_estimate)] if self._last_estimate is not None else []

    def snapshot(self) -> dict | None:
        """What a restarted agent resumes from: the belief after the last step
        taken. None while a step is in hand (its prediction is not final)."""
        f = self.filter
        if f is None or self._work is not None:
            return None
        return {"robot": self.me, "done_step": self.done_step, "pose": [f.pose.x_m, f.pose.y_m, f.pose.yaw_rad],
                "cov": list(f.cov), "held_control": list(self._held_control) if self._held_control else None,
                "fusion": f.fusion.name, "shared": list(f.fusion.shared())}

    def resume(self, snap: dict) -> None:
        """Start from a snapshot of this robot's belief (a restart), as if just
        back from a cut: the next inputs may be far ahead. ValueError if it is
        not a usable snapshot of ours."""
        try:
            pose = Pose(*(float(v) for v in snap["pose"]))
            cov = tuple(float(v) for v in snap["cov"])
            done_step = int(snap["done_step"])
            held = snap["held_control"]
            held_control = None if held is None else tuple(float(v) for v in held)
            fusion = snap.get("fusion", "ekf")
            shared = tuple(float(v) for v in snap.get("shared", ()))  # what the rule keeps; ekf and ci: nothing
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a belief snapshot: {exc}") from None
        if snap.get("robot") != self.me or len(cov) != 6 or (held_control is not None and len(held_control) != 3):
            raise ValueError(f"not a belief snapshot of {self.me!r}")
        if not all(math.isfinite(v) for v in (*pose, *cov, *shared)) or done_step < -1:
            raise ValueError("the snapshot holds a value that is not finite")
        if fusion != self.settings.fusion:
            raise ValueError(f"the snapshot was taken with fusion rule {fusion!r}, this agent runs {self.settings.fusion!r}")
        self.filter = self.settings.make_filter(pose, cov, shared)  # type: ignore[arg-type]
        self.done_step = done_step
        self._held_control = held_control  # type: ignore[assignment]
        self._rejoining = True

    def peer_alive(self, robot_id: str, now_s: float) -> list[Send]:
        if robot_id not in self.team_set or robot_id == self.me:
            return []
        came_back = robot_id in self._lost
        self._lost.discard(robot_id)
        was_ready = self.ready
        self._seen.add(robot_id)
        out = self._ready_message() if self.ready and not was_ready else []
        # A teammate back from a pause or a cut missed this period's anchor, and
        # in lockstep would wait for it: the anchor says it again.
        anchor = self._anchor_sent
        if came_back and anchor is not None and anchor.period == self.period_of(self.done_step + 1):
            out.append(Send(ANCHOR, None, anchor))
        return out

    def peer_lost(self, robot_id: str, now_s: float) -> list[Send]:
        """A teammate's agent is gone: skip what we wait for from it."""
        if robot_id not in self.team_set or robot_id == self.me:
            return []
        self._lost.add(robot_id)
        self._early_requests = [r for r in self._early_requests if r.sender != robot_id]
        w = self._work
        if w is None:
            return self._advance(now_s)  # we may be waiting for a dead anchor
        w.waiting_for_me = [r for r in w.waiting_for_me if r.sender != robot_id]
        if robot_id in w.detections and robot_id not in w.answers:
            w.answers[robot_id] = "lost"
            if w.answered():
                return self._finalize(now_s)
        return []

    def tick(self, now_s: float) -> list[Send]:
        """Real-time deadlines: finish a step whose replies or anchor are late."""
        w = self._work
        if w is not None and w.deadline_s is not None and now_s >= w.deadline_s:
            for target in w.detections:
                w.answers.setdefault(target, "timeout")
            return self._finalize(now_s)
        deadline = self.next_deadline_s()
        if deadline is not None and now_s >= deadline:
            return self._advance(now_s, anchor_timed_out=self._anchor_wait_since_s is not None)
        return []

    def _ready_message(self) -> list[Send]:
        return [Send(READY, None, Ready(self.me, 0.0))]  # before step 0

    def _on_prior(self, msg: Prior, now_s: float) -> list[Send]:
        if msg.sender != self.me:
            return self._reject(rj.MISADDRESSED, f"prior of {msg.sender!r} sent to {self.me!r}")
        if self.filter is None:
            self.filter = self.settings.make_filter(Pose(msg.x_m, msg.y_m, msg.yaw_rad), cov3_of(msg.cov))
        # A repeated prior means our Ready was lost: say it again.
        out = self._ready_message() if self.ready else []
        return out + self._advance(now_s)

    def _too_far(self, msg: Message, k: int, as_far_as_a_jump: bool = False) -> bool:
        """Whether step ``k`` of ``msg`` is too far ahead to be taken: then counted and said.

        Kept, an input far ahead would take the place of a real one; refused, the buffer's window always has room
        for every step it covers. Back from a cut the team may be far ahead, so the window is then
        ``max_jump_steps``; so it is always for what comes once a period or once a cut (``as_far_as_a_jump``)."""
        jump = as_far_as_a_jump or self._rejoining
        window = self.settings.max_jump_steps if jump else self.settings.max_buffered_steps
        if k <= self.done_step + window:
            return False
        self.counters.too_far += 1
        self.log.append((rj.TOO_FAR, f"{msg.KIND} for step {k} is more than {window} steps ahead of step "
                                     f"{self.done_step}"))
        return True

    def _inputs_of(self, msg: Sensors | Odometry | Detection) -> _StepInputs | None:
        """The buffer of the step ``msg`` belongs to, or None if it is stale or too far ahead."""
        k = msg.step
        if k <= self.done_step or (self._work is not None and k == self._work.step):
            self.counters.stale += 1
            return None
        if self._too_far(msg, k):
            return None
        inputs = self._inputs.get(k)
        if inputs is None:
            if len(self._inputs) >= self.settings.max_buffered_steps:
                self.counters.dropped_inputs += 1
                self.log.append((rj.BUFFER_FULL, f"{msg.KIND} for step {k}: {len(self._inputs)} steps wait already"))
                return None
            inputs = self._inputs[k] = _StepInputs()
        return inputs

    def _on_sensors(self, msg: Sensors, now_s: float) -> list[Send]:
        if msg.sender != self.me:
            return self._reject(rj.MISADDRESSED, f"{msg.KIND} of {msg.sender!r} sent to {self.me!r}")
        inputs = self._inputs_of(msg)
        if inputs is None:
            return []
        if inputs.odom is not None or inputs.detections:
            return self._reject(rj.DUPLICATE, f"second set of inputs for step {msg.step}")
        inputs.odom = msg
        inputs.detections = list(msg.detections)
        return self._advance(now_s)

    def _on_sensor(self, msg: Odometry | Detection, now_s: float) -> list[Send]:
        if msg.sender != self.me:
            return self._reject(rj.MISADDRESSED, f"{msg.KIND} of {msg.sender!r} sent to {self.me!r}")
        inputs = self._inputs_of(msg)
        if inputs is None:
            return []
        k = msg.step
        if isinstance(msg, Odometry):
            if inputs.odom is not None:
                return self._reject(rj.DUPLICATE, f"second odometry for step {k}")
            inputs.odom = msg
            surplus = len(inputs.detections) - msg.n_detections
            if surplus > 0:  # the step goes on with the ones announced; the last to come are refused
                del inputs.detections[msg.n_detections:]
                self._reject(rj.INCONSISTENT, f"odometry for step {k} announces {msg.n_detections} detections, "
                                              f"{msg.n_detections + surplus} came: the last {surplus} refused")
        else:
            sighting = (msg.target, msg.range_m, msg.bearing_rad)
            if sighting in inputs.detections:
                return self._reject(rj.DUPLICATE, f"the same detection of {msg.target!r} twice for step {k}")
            if inputs.odom is not None and len(inputs.detections) >= inputs.expected:
                return self._reject(rj.INCONSISTENT, f"more detections for step {k} than its odometry announced")
            inputs.detections.append(sighting)
        return self._advance(now_s)

    def _on_missed(self, msg: Missed, now_s: float) -> list[Send]:
        """The odometry of the steps we missed while cut off. Inputs that did reach
        us for those steps are kept; the others are dead-reckoned in turn."""
        if msg.sender != self.me:
            return self._reject(rj.MISADDRESSED, f"{msg.KIND} of {msg.sender!r} sent to {self.me!r}")
        if self._too_far(msg, msg.first_step + len(msg.controls) - 1, as_far_as_a_jump=True):
            return []
        self._rejoining = True  # the steps after these may be far ahead of ours
        busy = self._work.step if self._work is not None else -1
        for j, control in enumerate(msg.controls, start=msg.first_step):
            if j > self.done_step and j != busy and j not in self._inputs:
                self._missed[j] = control
        return self._advance(now_s)

    def _on_anchor(self, msg: Anchor, now_s: float) -> list[Send]:
        # Before the schedule is asked, which counts its periods from the first. An anchor is one a period and is
        # kept until its period has passed: it may be as far ahead as a team we come back to after a cut.
        if self._too_far(msg, msg.step, as_far_as_a_jump=True):
            return []
        if msg.sender != self.stationary_at(msg.step) or msg.period != self.period_of(msg.step):
            return self._reject(rj.OFF_SCHEDULE, f"anchor from {msg.sender!r} for step {msg.step} does not match the schedule")
        self._anchors[msg.period] = (msg.x_m, msg.y_m)
        current = self.period_of(self.done_step + 1)
        for period in [p for p in self._anchors if p < current]:
            del self._anchors[period]
        return self._advance(now_s)

    # --- one step ----------------------------------------------------------

    def _advance(self, now_s: float, anchor_timed_out: bool = False) -> list[Send]:
        """Start every step whose inputs are complete, one after the other."""
        out: list[Send] = []
        while self._work is None and self.filter is not None:
            k = self.done_step + 1
            inputs = self._inputs.get(k)
            if inputs is None and k in self._missed:
                self._inputs_wait_since_s = None
                out += self._dead_reckon_missed(k)
                continue
            if inputs is None and self._rejoining and (later := self._first_complete_after(k)) is not None:
                self._inputs_wait_since_s = None
                out += self._skip_lost_steps(k, later)
                continue
            if inputs is None or not inputs.complete():
                if not self._inputs_overdue(inputs, now_s):
                    break
                self._inputs_wait_since_s = None
                if inputs is None or inputs.odom is None:
                    later = self._first_moved_after(k)
                    assert later is not None
                    out += self._skip_lost_steps(k, later, overdue=True)
                    continue
                self._go_on_without_detections(k, inputs)
            self._inputs_wait_since_s = None
            still = self.stationary_at(k)
            period = self.period_of(k)
            # A dead anchor will never announce itself: go on without it.
            anchor_timed_out = anchor_timed_out or still in self._lost
            if still != self.me and period not in self._anchors and not anchor_timed_out:
                if self._anchor_wait_since_s is None:
                    self._anchor_wait_since_s = now_s
                break
            self._anchor_wait_since_s = None
            del self._inputs[k]
            out += self._start_step(k, inputs, still, period, now_s)
            anchor_timed_out = False
        return out

    def _inputs_overdue(self, inputs: _StepInputs | None, now_s: float) -> bool:
        """Whether the next step's incomplete ``inputs`` are given up on: only in real time, only when the step
        could go on without what is missing (its odometry came, or a later step's did), and only once they have
        been so for ``reply_timeout_s``. A sensor bridge that announces a detection it never sends, or loses a
        step's odometry, then costs that step's detection or step, not every step after it."""
        timeout = self.settings.reply_timeout_s
        if timeout is None:
            return False  # lockstep: every input comes, and waiting for it keeps the run deterministic
        if self._inputs_wait_since_s is None:  # once the step could go on, it can until it is taken: asked once
            k = self.done_step + 1
            if (inputs is None or inputs.odom is None) and self._first_moved_after(k) is None:
                return False
            self._inputs_wait_since_s = now_s
        return now_s >= self._inputs_wait_since_s + timeout

    def _go_on_without_detections(self, k: int, inputs: _StepInputs) -> None:
        """Step ``k`` goes on with the detections that came; the ones its odometry announced and that did not
        come are counted, and said (rate-limited, as incomplete)."""
        missing = inputs.expected - len(inputs.detections)
        self.counters.lost_detections += missing
        inputs.given_up = True
        self.log.append((rj.INCOMPLETE, f"odometry for step {k} announced {inputs.expected} detections, "
                                          f"{missing} of them did not come within {self.settings.reply_timeout_s:g} s: "
                                          "the step went on without them"))

    def _first_complete_after(self, k: int) -> int | None:
        """The first step after ``k`` whose inputs are all here (or came in a Missed).

        Asked after a cut (``rejoin``): a robot's inputs come in step
        order on one key, so when a later step's are here and none of ``k``'s,
        those of ``k`` went out while we were cut off, and will never come."""
        return self._first_after(k, _StepInputs.complete)

    def _first_moved_after(self, k: int) -> int | None:
        """The first step after ``k`` whose odometry is here (or came in a Missed)."""
        return self._first_after(k, lambda inputs: inputs.odom is not None)

    def _first_after(self, k: int, taken: Callable[[_StepInputs], bool]) -> int | None:
        later = [j for j, inputs in self._inputs.items() if j > k and taken(inputs)]
        later += [j for j in self._missed if j > k]
        return min(later) if later else None

    def _skip_lost_steps(self, k: int, later: int, overdue: bool = False) -> list[Send]:
        """Dead-reckon through steps ``k`` .. ``later - 1``, whose inputs were lost,
        with the last control we moved by (none while we stood still); no estimate
        is published for them, and no teammate's request for them is answered.
        ``overdue``: lost in real time, not in a cut (said rate-limited: a flaky bridge may lose many)."""
        f = self.filter
        assert f is not None
        # As a time-stamped agent does across a gap: the last control held, its
        # noise each step. Widening the belief further was tried: a wide prior
        # makes the first range-bearing fix collapse onto a wrong heading.
        f.fusion.step_started()
        for j in range(k, later):
            if self.stationary_at(j) != self.me and self._held_control is not None:
                f.predict(*self._held_control)
        self.counters.lost_steps += later - k
        self.done_step = later - 1
        self._final_key = None
        self._rejoining = False
        for j in [j for j in self._inputs if j < later]:
            del self._inputs[j]
        for j in [j for j in self._missed if j < later]:
            del self._missed[j]
        if overdue:
            self.log.append((rj.INCOMPLETE, f"no odometry of steps {k} to {later - 1} came within "
                                            f"{self.settings.reply_timeout_s:g} s: dead-reckoned through them with "
                                            "the last control"))
        else:
            self.warnings.append(f"the inputs of steps {k} to {later - 1} never came (a pause, or the network): "
                                 "dead-reckoned through them with the last control")
        return self._refuse_passed_requests()

    def _dead_reckon_missed(self, k: int) -> list[Send]:
        """Step ``k``, missed while cut off, from its odometry alone. The team has
        passed it, so nothing is asked or answered, and no estimate is published:
        a burst of late ones would only crowd the links as we rejoin."""
        f = self.filter
        assert f is not None
        stamp_s, v_mps, omega_radps, dt_s = self._missed.pop(k)
        f.fusion.step_started()
        out: list[Send] = []
        period = self.period_of(k)
        if self.stationary_at(k) != self.me:
            f.predict(v_mps, omega_radps, dt_s)
            self._held_control = (v_mps, omega_radps, dt_s)
        elif k + 1 not in self._missed and self._announced_period != period:
            # We stand still this period, and teammates may wait for where: said as we reach the present.
            self._announced_period = period
            self._anchor_sent = Anchor(self.me, stamp_s, k, period, f.pose.x_m, f.pose.y_m)
            out.append(Send(ANCHOR, None, self._anchor_sent))
        self.counters.steps += 1
        self.counters.missed_steps += 1
        self.done_step = k
        self._final_key = None  # a request for it is stale
        self._final_belief = (f.pose, f.cov, f.fusion.shared())
        self._rejoining = False  # what follows these steps comes in order, within the window
        return out + self._refuse_passed_requests()

    def _refuse_passed_requests(self) -> list[Send]:
        """Teammates' requests for steps we passed without taking them (missed or
        lost): refused as stale, so that nobody waits for them."""
        passed = [r for r in self._early_requests if r.step <= self.done_step]
        if passed:
            self._early_requests = [r for r in self._early_requests if r.step > self.done_step]
            self.counters.stale += len(passed)
        return [self._refusal(r, "stale") for r in passed]

    def _start_step(self, k: int, inputs: _StepInputs, still: str, period: int, now_s: float) -> list[Send]:
        f = self.filter
        assert f is not None and inputs.odom is not None
        f.fusion.step_started()
        out: list[Send] = []
        robot_detections = [d for d in inputs.detections if d[0] in self.team_set]
        self.counters.robot_detections += len(robot_detections)
        stamp = inputs.odom.stamp_s
        if still == self.me:
            if self._announced_period != period:
                self._announced_period = period
                self._anchor_sent = Anchor(self.me, stamp, k, period, f.pose.x_m, f.pose.y_m)
                out.append(Send(ANCHOR, None, self._anchor_sent))
            self.counters.skipped_order += len(robot_detections)
            self._work = _StepWork(k, stamp, RankKey(0.0, self.me), still, True, None, now_s,
                                   bool(robot_detections), inputs.sent_s)
        else:
            odo = inputs.odom
            f.predict(odo.v_mps, odo.omega_radps, odo.dt_s)
            self._held_control = (odo.v_mps, odo.omega_radps, odo.dt_s)
            anchor = self._anchors.get(period)
            timeout = self.settings.reply_timeout_s
            if anchor is None:
                # Real time only: the anchor never came, so we cannot rank ourselves.
                self.counters.skipped_no_anchor += len(robot_detections)
                robot_detections = []
                key = RankKey(float("inf"), self.me)
            else:
                key = rank_key(self.me, f.pose.x_m, f.pose.y_m, anchor[0], anchor[1])
            self._work = _StepWork(k, stamp, key, still, False, None if timeout is None else now_s + timeout,
                                   now_s, bool(robot_detections), inputs.sent_s)
            for target, range_m, bearing_rad in robot_detections:
                if target in self._lost:
                    self.counters.skipped_lost += 1
                    continue
                self._work.detections.setdefault(target, []).append((range_m, bearing_rad))
            if anchor is not None and self.settings.sight_margin_sigma > 0.0:
                gaps = sight_gaps_sigma(key.distance_m, f.pose, f.cov, f.measurement_noise, self._work.detections,
                                        still, anchor[0], anchor[1])
                for target in unasked_by_sight(gaps, self.settings.sight_margin_sigma):
                    self.counters.skipped_by_sight += len(self._work.detections.pop(target))
            kept = self._anchor_belief
            for target, dets in self._work.detections.items():
                if target == still and kept is not None and kept[0] == period:
                    self._work.answers[target] = kept[1]
                    self.counters.anchor_reused += len(dets)
                else:
                    out.append(Send(REQUEST, target, BeliefRequest(self.me, stamp, k, target, key.distance_m)))
        # Requests that came before we knew our key for this step.
        early = [r for r in self._early_requests if r.step == k]
        self._early_requests = [r for r in self._early_requests if r.step > k]
        for req in early:
            out += self._decide(req)
        if self._work.answered():
            out += self._finalize(now_s)
        return out

    def _finalize(self, now_s: float) -> list[Send]:
        w = self._work
        f = self.filter
        assert w is not None and f is not None
        c = self.counters
        # A correction was due: a belief came (then fused or gated), or one missed the deadline.
        due = False
        if not w.is_anchor:
            granted: list[tuple[RankKey, int, tuple[float, float], Belief]] = []
            order = 0
            for target, dets in w.detections.items():
                answer = w.answers.get(target)
                for det in dets:
                    if isinstance(answer, Belief):
                        granted.append((RankKey(answer.distance_m, target), order, det, answer))
                    elif isinstance(answer, Refusal) and answer.reason != "stale":
                        c.skipped_order += 1
                    elif answer == "lost":
                        c.skipped_lost += 1
                    elif answer == "mismatched":  # the reply was counted as rejected when it came
                        c.skipped_rule += 1
                    else:  # no reply by the deadline, or "stale": the partner had moved on
                        c.skipped_timeout += 1
                        due = True
                    order += 1
            due = due or bool(granted)
            for _, _, (range_m, bearing_rad), b in sorted(granted, key=lambda g: (g[0], g[1])):
                outcome = f.fuse_robot(Pose(b.x_m, b.y_m, b.yaw_rad), cov3_of(b.cov), range_m, bearing_rad, b.shared)
                if outcome is Outcome.FUSED:
                    c.fused += 1
                elif outcome is Outcome.GATED:
                    c.gated += 1
                else:
                    c.degenerate += 1
        c.steps += 1
        if w.had_detections:
            self._timing[w.step] = (w.started_s, w.sent_s, due)
            while len(self._timing) > 8:  # estimates the transport never reported: forget
                del self._timing[min(self._timing)]
        self.done_step = w.step
        self._final_key = w.key
        self._final_is_anchor = w.is_anchor
        # What we answer for this step later, even once the next step has predicted.
        self._final_belief = (f.pose, f.cov, f.fusion.shared())
        self._work = None
        if self.done_step + 1 in self._inputs and self._inputs[self.done_step + 1].complete():
            c.late_steps += 1
        # Replies first: farther robots wait on them; the estimate waits on no one.
        out = [Send(REPLY, req.sender, self._belief_for(req, w.key)) for req in w.waiting_for_me]
        self._last_estimate = self._estimate(w.step, w.stamp_s)
        out.append(Send(ESTIMATE, None, self._last_estimate))
        return out + self._advance(now_s)

    def estimate_sent(self, step: int, now_s: float, wall_s: float | None = None) -> None:
        """The transport published our estimate of ``step`` at ``now_s`` (the clock of
        ``handle``) and ``wall_s`` (the wall clock, or None if it has none): time it."""
        timing = self._timing.pop(step, None)
        if timing is None:
            return  # a step without detections of teammates is not timed
        started_s, sent_s, corrected = timing
        self.latency.add(now_s - started_s)
        if sent_s > 0.0 and wall_s is not None:
            self.e2e_latency.add(wall_s - sent_s)
            if corrected:
                self.e2e_corrected_latency.add(wall_s - sent_s)

    # --- partners ------------------------------------------------------------

    def _decide(self, req: BeliefRequest) -> list[Send]:
        """Answer now, or wait until final, for the step we are working on."""
        w = self._work
        assert w is not None and w.step == req.step
        if may_fuse(RankKey(req.distance_m, req.sender), w.key, w.is_anchor):
            w.waiting_for_me.append(req)
            return []
        return [self._refusal(req, "order")]

    def _on_request(self, req: BeliefRequest, now_s: float) -> list[Send]:
        if req.target != self.me:
            return self._reject(rj.MISADDRESSED, f"request for {req.target!r} sent to {self.me!r}")
        if req.sender not in self.team_set or req.sender == self.me:
            return self._reject(rj.UNKNOWN_SENDER, f"request from unknown robot {req.sender!r}")
        k = req.step
        if k < self.done_step or (k == self.done_step and self._final_key is None):
            self.counters.stale += 1
            return [self._refusal(req, "stale")]
        if k == self.done_step:
            assert self._final_key is not None
            if may_fuse(RankKey(req.distance_m, req.sender), self._final_key, self._final_is_anchor):
                return [Send(REPLY, req.sender, self._belief_for(req, self._final_key))]
            return [self._refusal(req, "order")]
        if self._work is not None and self._work.step == k:
            return self._decide(req)
        if len(self._early_requests) >= len(self.settings.team) * self.settings.max_buffered_steps:
            self.counters.dropped_inputs += 1
            return [self._refusal(req, "stale")]
        self._early_requests.append(req)
        return []

    def _rule_mismatch(self, msg: Belief) -> str | None:
        """What shows that a teammate's belief was sent under another rule than ours:
        the rule it names (since 1.7), or shared numbers our rule does not take."""
        if names_another_rule(msg.rule, self.settings.fusion):
            return f"was sent under {msg.rule}"
        size = self.filter.fusion.shared_size  # type: ignore[union-attr]
        if len(msg.shared) != size:
            return f"carries {len(msg.shared)} shared numbers where we take {size}"
        return None

    def _on_reply(self, msg: Belief | Refusal, now_s: float) -> list[Send]:
        if msg.target != self.me:
            return self._reject(rj.MISADDRESSED, f"reply for {msg.target!r} sent to {self.me!r}")
        w = self._work
        if w is None or msg.step != w.step or msg.sender not in w.detections or msg.sender in w.answers:
            # Late (real time), or never asked for: not fused, counted, and said.
            self.counters.stale += 1
            self.log.append((rj.UNSOLICITED, f"{msg.KIND} from {msg.sender!r} for step {msg.step} answers no "
                                             "request we wait for"))
            return []
        mismatch = self._rule_mismatch(msg) if isinstance(msg, Belief) else None
        if mismatch:
            # A teammate running another rule: answered, but not fused.
            self.counters.rejected += 1
            self.log.append((rj.INCONSISTENT, f"belief from {msg.sender!r} {mismatch}; we fuse by "
                                              f"{self.settings.fusion}: the team runs different rules"))
            w.answers[msg.sender] = "mismatched"
            return self._finalize(now_s) if w.answered() else []
        w.answers[msg.sender] = msg
        if isinstance(msg, Belief) and msg.sender == w.anchor:
            # Kept for the period, fused again: the anchor gave it, so no part of
            # it is independent any more (agent.fusion.given_away).
            kept = dataclasses.replace(msg, shared=given_away(msg.shared)) if msg.shared else msg
            self._anchor_belief = (self.period_of(w.step), kept)
        return self._finalize(now_s) if w.answered() else []
