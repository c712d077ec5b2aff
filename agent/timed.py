"""The agent of one robot on its own clock: time-stamped inputs, no shared step.

Like ``agent.node``, a state machine with no transport and no clock of its
own: ``handle(msg, now_s)`` returns what to send. Its inputs, on the robot's
``sensors`` key, are Motion (the control at a stamp, held until the next)
and Frame (every detection of one camera frame), in stamp order; its
initial belief is a Prior, stamped where the robot starts.

One input at a time, in order:

- Motion: predict to its stamp with the held control, then hold the new one
  (``agent.timeline``).
- Frame at stamp t: predict to t, then take the detections in their order.
  A landmark of known position corrects this robot (``--anchors
  landmarks``). A teammate j is sent a Seen: this robot's belief at t and
  the measurement. j works out its own belief at t, decides which of the
  two is corrected (``agent.anchors.corrected_side``), corrects itself or
  not, and answers. If the observer is to be corrected, it fuses j's belief.
  Only then does the next detection, or input, go. After the frame, an
  Estimate. Under the pairwise rule (``fusion``), both are corrected by one
  update of the pair (``agent.pairwise.PairwiseFactors.update``): the Seen carries the
  observer's factor for j; j computes the update, applies its half and
  answers ``both`` with its side as it was; the observer computes the same
  update from the same numbers and applies its own half.

A Seen at stamp t is answered once every input of this robot that comes
before that detection is taken: in lockstep (``clocked_by_through``), once
the replay's Through says so (detections at one stamp come in team order),
and the answer is then exactly the in-process one; otherwise once its own
inputs have reached t (a live robot, a replay in real time). An answer for
a stamp behind the filter comes from its history (``history_s``); one older
than that says ``none``. A correction for a past stamp is applied to the
current belief and counted as late.

``Estimate.step`` counts the inputs processed, so a replay can wait for the
estimate that follows a given input. Estimates go out after each frame and
after each correction by a teammate's detection, at their stamps; on a
Through, if inputs were taken since the last one; and on a grid of stamps,
every multiple of ``sample_period_s``: the belief at that stamp, published
once every input up to it is taken (before the first input after it, or on
a Through past it). The grid is the evaluation's
(``swarmloc.eval.replay``) and the truth's (``simhub.logplay``), so in
lockstep the two runtimes give the same trajectory, sample for sample.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Mapping, NamedTuple, cast

from agent.anchors import ANCHOR_POLICIES, DUTY_S, Corrected, DutyRoster, DutyWatch, StillnessDetector, corrected_side
from agent.ekf import CHI2_2DOF_999, Outcome
from agent.filter import ControlNoise, MeasurementNoise, RobotFilter
from agent.fusion import (ALL_FUSION_RULES, PAIRWISE, FusionRule, IndependentEkf, anchors_refused, make_rule,
                          names_another_rule)
from agent.models import Cov3, Pose, cov3_of, landmark_cov, rowmajor_of
from agent.node import ESTIMATE, READY, REPLY, REQUEST, Send
from agent.timeline import DEFAULT_HISTORY_S, TimedFilter
from protocol import rejections as rj
from protocol.keys import Leaf
from protocol.messages import (MAX_INPUT_GAP_S, Answer, Duty, Estimate, Frame, Message, Motion, Prior, Ready, Seen,
                               Through)

# The pairwise rule (agent.pairwise, on numpy) is imported only for a robot that runs it: an
# agent on another rule starts without numpy, about 0.1 s sooner and 11 MB smaller.
if TYPE_CHECKING:
    from agent.pairwise import PairSide, PairwiseFactors

DUTY = Leaf.DUTY  # the channel of this robot's standing duties, for its controller
# An input stamped more than MAX_INPUT_GAP_S after the filter is refused: a clock that jumped
# (or a forged stamp) would otherwise predict across hours and fill the grid.
# The most grid beliefs published at once; the older ones of a longer gap are skipped.
MAX_SAMPLES_AT_ONCE = 100
# The fusion rules of time-stamped agents: all of them. The paper's corrects the less
# certain robot of the two (agent.anchors), ci and split-ci the observer (which fuses
# nothing while it stands), the pairwise rule both.
TIMED_FUSION_RULES = tuple(ALL_FUSION_RULES)


class LandmarkPosition(NamedTuple):
    x_m: float
    y_m: float
    x_std_m: float
    y_std_m: float


@dataclass(frozen=True)
class TimedSettings:
    robot_id: str
    team: tuple[str, ...]
    anchors: str = "landmarks"
    control_noise: ControlNoise = field(default_factory=ControlNoise)
    measurement_noise: MeasurementNoise = field(default_factory=MeasurementNoise)
    gate_nis: float = CHI2_2DOF_999
    landmarks: Mapping[str, LandmarkPosition] = field(default_factory=dict)
    history_s: float = DEFAULT_HISTORY_S
    # None: wait for every answer (lockstep). Else give a Seen up after this.
    reply_timeout_s: float | None = None
    sample_period_s: float = 0.1
    # True: only Through messages say our inputs are complete (a lockstep replay sends
    # them). False: our own inputs do (a live robot, or a replay in real time).
    clocked_by_through: bool = False
    # --anchors schedule: the seed of the duty roster and a duty's length.
    duty_seed: int = 0
    duty_s: float = DUTY_S
    max_buffered_inputs: int = 100_000
    observers: tuple[str, ...] = ()
    # agent.fusion.ALL_FUSION_RULES: "ekf", the paper's update of one robot of the two;
    # "ci", "split-ci", the observer's; "pairwise", both robots by one joint update.
    fusion: str = "ekf"

    def __post_init__(self) -> None:
        if self.robot_id not in self.team:
            raise ValueError(f"robot {self.robot_id!r} is not in the team {list(self.team)}")
        if len(set(self.team)) != len(self.team):
            raise ValueError(f"the team lists a robot twice: {list(self.team)}")
        if self.anchors not in ANCHOR_POLICIES:
            raise ValueError(f"anchors must be one of {', '.join(ANCHOR_POLICIES)}, got {self.anchors!r}")
        if self.fusion not in TIMED_FUSION_RULES:
            raise ValueError(f"time-stamped agents fuse by {' or '.join(TIMED_FUSION_RULES)}, got {self.fusion!r}")
        refused = anchors_refused(self.fusion, self.anchors)
        if refused:
            raise ValueError(refused)


@dataclass
class TimedCounters:
    inputs: int = 0
    frames: int = 0
    fused: int = 0
    gated: int = 0
    degenerate: int = 0
    corrected_target: int = 0  # our detections of a teammate that corrected it, not us
    corrected_by_teammates: int = 0  # teammates' detections of us that corrected us
    corrected_late: int = 0  # of those, applied after we had moved past their stamp
    skipped_not_started: int = 0  # a teammate that had not started, or no longer held its belief of then
    skipped_timeout: int = 0
    skipped_lost: int = 0
    skipped_rule: int = 0  # the teammate runs another fusion rule: neither robot corrected (also logged)
    skipped_standing: int = 0  # ci, split-ci: our detections while we stood, which we fuse not
    # Pairwise, real time: a Seen of a teammate before us answered none while ours was out, or held
    # from before ours and still ahead of our inputs when ours went out.
    refused_exchanging: int = 0
    factors_disagreed: int = 0  # pairwise, as the target: the pair's factors disagreed (a half was lost), reset
    unknown_targets: int = 0  # detections of neither a landmark we know nor a teammate
    landmarks_unused: int = 0  # landmark detections under a policy other than landmarks
    too_old: int = 0  # inputs stamped before the filter: dropped
    too_far: int = 0  # inputs stamped more than MAX_INPUT_GAP_S after the filter: dropped
    duties_broken: int = 0  # --anchors schedule: duties during which our odometry showed motion
    rejected: int = 0
    failed: int = 0  # inputs whose handling raised (a defect): dropped, the agent went on
    stale: int = 0  # answers to a Seen we no longer wait for
    dropped_inputs: int = 0
    relay_parts_out: int = 0  # the relay rule: messages sent as further parts of a Seen or an Answer too large for one

    @property
    def skipped(self) -> int:
        return (self.skipped_not_started + self.skipped_timeout + self.skipped_lost + self.skipped_rule
                + self.skipped_standing)


@dataclass
class _FrameWork:
    frame: Frame
    step: int
    next_index: int = 0
    waiting_for: str | None = None
    deadline_s: float | None = None
    # The pairwise rule: our side as the Seen gave it (pose, covariance, factor), from
    # which the target computed the update whose other half its Answer brings.
    sent: PairSide | None = None
    asked: set[str] = field(default_factory=set)  # the relay rule: the teammates of the frame exchanged with


class TimedAgentNode:
    def __init__(self, settings: TimedSettings) -> None:
        self.settings = settings
        self.me = settings.robot_id
        self.team_set = frozenset(settings.team)
        self.counters = TimedCounters()
        self.filter: TimedFilter | None = None
        self.still = StillnessDetector()
        self.log: list[tuple[str, str]] = []  # (kind, text) per refused input; the transport says and clears it
        self.warnings: list[str] = []
        self.duties = (DutyWatch(DutyRoster(settings.team, settings.duty_seed, settings.duty_s), self.me)
                       if settings.anchors == "schedule" else None)
        self._announced: Duty | None = None
        self._inputs: deque[Motion | Frame] = deque()
        self._work: _FrameWork | None = None
        self._requests: list[Seen] = []  # Seen waiting for our inputs to reach their stamp
        self._last_frame_s: float | None = None  # the stamp of the last frame we took
        # Per teammate, the stamp of its latest Seen of us, and the (range, bearing) of each Seen at it:
        # a repeat is refused, for answering it would correct us twice with one detection.
        self._seen_at: dict[str, tuple[float, set[tuple[float, float]]]] = {}
        # How far a lockstep replay says our inputs are complete: the position
        # (stamp, team index of the observer) of the detection it holds back.
        self._through: tuple[float, int] = (float("-inf"), 0)
        self._index = {r: i for i, r in enumerate(settings.team)}
        self._next_sample = 0  # the index k of the next grid stamp k * sample_period_s
        self._published_step = -1  # the step of our last estimate
        self._through_arrived_s: float | None = None  # a Through not yet acted on
        self._seen: set[str] = set()
        self._observers_seen: set[str] = set()
        self._lost: set[str] = set()
        self._pairwise = settings.fusion == PAIRWISE
        # ci and split-ci correct the observer only, with the target's belief and shared part.
        self._observer_rule = settings.fusion not in (IndependentEkf.name, PAIRWISE)

    # --- what the transport asks -------------------------------------------------------

    @property
    def done_step(self) -> int:
        return self.counters.inputs

    def rejoin(self) -> list[Send]:
        """Back from a cut: stamped inputs need nothing (the filter predicts across any gap)."""
        return []

    def queue_lengths(self) -> dict[str, int]:
        """What waits in the agent's buffers: inputs, and teammates' detections not yet answerable."""
        return {"inputs": len(self._inputs), "requests": len(self._requests)}

    @property
    def busy(self) -> bool:
        return self._work is not None

    @property
    def ready(self) -> bool:
        return (self.filter is not None and self._seen >= self.team_set - {self.me}
                and self._observers_seen >= set(self.settings.observers))

    def next_deadline_s(self) -> float | None:
        return None if self._work is None else self._work.deadline_s

    def estimate_sent(self, step: int, now_s: float, wall_s: float | None = None) -> None:
        """Estimates are not timed here (their stamps are the log's, not the wall clock's)."""

    def _reject(self, kind: str, why: str) -> list[Send]:
        self.counters.rejected += 1
        self.log.append((kind, why))
        return []

    def _too_far(self, msg: Message) -> bool:
        """An input stamped too far after the filter: counted, said, and to be dropped,
        so that no forged stamp can hold a place in the buffer."""
        tf = self.filter
        if tf is None or msg.stamp_s <= tf.stamp_s + MAX_INPUT_GAP_S:
            return False
        self.counters.too_far += 1
        self.log.append((rj.TOO_FAR, f"{msg.KIND} stamped {msg.stamp_s:.3f} s is more than {MAX_INPUT_GAP_S:g} s "
                                     f"after the filter's {tf.stamp_s:.3f} s"))
        return True

    def _ready_message(self) -> list[Send]:
        return [Send(READY, None, Ready(self.me, 0.0))]

    def observer_alive(self, name: str, now_s: float) -> list[Send]:
        was = self.ready
        self._observers_seen.add(name)
        return self._ready_message() if self.ready and not was else []

    def peer_alive(self, robot_id: str, now_s: float) -> list[Send]:
        if robot_id not in self.team_set or robot_id == self.me:
            return []
        self._lost.discard(robot_id)
        was = self.ready
        self._seen.add(robot_id)
        return self._ready_message() if self.ready and not was else []

    def peer_lost(self, robot_id: str, now_s: float) -> list[Send]:
        if robot_id not in self.team_set or robot_id == self.me:
            return []
        self._lost.add(robot_id)
        self._requests = [r for r in self._requests if r.sender != robot_id]
        w = self._work
        if w is not None and w.waiting_for == robot_id:
            self.counters.skipped_lost += 1
            w.waiting_for = None
            return self._continue(now_s)
        return []

    def tick(self, now_s: float) -> list[Send]:
        w = self._work
        if w is not None and w.deadline_s is not None and now_s >= w.deadline_s:
            self.counters.skipped_timeout += 1
            w.waiting_for = None
            return self._continue(now_s)
        return []

    # --- inputs ----------------------------------------------------------------------------

    def handle(self, msg: Message, now_s: float) -> list[Send]:
        if isinstance(msg, Motion | Frame):
            if msg.sender != self.me:
                return self._reject(rj.MISADDRESSED, f"{msg.KIND} of {msg.sender!r} sent to {self.me!r}")
            if self._too_far(msg):
                return []
            if len(self._inputs) >= self.settings.max_buffered_inputs:
                self.counters.dropped_inputs += 1
                self.log.append((rj.BUFFER_FULL, f"{msg.KIND}: {self.settings.max_buffered_inputs} inputs are "
                                                 "waiting already"))
                return []
            self._inputs.append(msg)
            return self._continue(now_s)
        if isinstance(msg, Seen):
            return self._on_seen(msg, now_s)
        if isinstance(msg, Answer):
            return self._on_answer(msg, now_s)
        if isinstance(msg, Through):
            if msg.before not in self._index:
                return self._reject(rj.UNKNOWN_SENDER, f"through before unknown robot {msg.before!r}")
            # No gap check, as Motion and Frame have: a replay's last Through lies just past the log's end,
            # however long before it this robot's inputs ended.
            self._through = max(self._through, (msg.stamp_s, self._index[msg.before]))
            # Every input before this Through has come (one key, in order): once none is in
            # hand, our beliefs before its stamp are final.
            pending = self._through_arrived_s
            self._through_arrived_s = msg.stamp_s if pending is None else max(pending, msg.stamp_s)
            return self._when_idle() + self._answer_waiting(now_s)
        if isinstance(msg, Prior):
            return self._on_prior(msg, now_s)
        return self._reject(rj.UNEXPECTED, f"unexpected {msg.KIND} message from {msg.sender!r}")

    def _on_prior(self, msg: Prior, now_s: float) -> list[Send]:
        if msg.sender != self.me:
            return self._reject(rj.MISADDRESSED, f"prior of {msg.sender!r} sent to {self.me!r}")
        if self.duties is not None and not abs(msg.stamp_s) < self.duties.roster.end_s:
            return self._reject(rj.TOO_FAR, f"prior stamped {msg.stamp_s:g} s: --anchors schedule counts stamps "
                                            f"from the team's start, and its duties end at {self.duties.roster.end_s:g} s "
                                            "(a Unix-time clock?)")
        if self.filter is None:
            self._start(msg)
            self._next_sample = math.floor(msg.stamp_s / self.settings.sample_period_s)
        out = self._ready_message() if self.ready else []
        return out + self._announce_duty(self.filter.stamp_s) + self._continue(now_s)

    def _start(self, msg: Prior) -> None:
        """Our filter, from our prior."""
        s = self.settings
        if self._pairwise:
            from agent.pairwise import PairwiseFactors

            rule: FusionRule = PairwiseFactors(self.me, s.team)
        else:
            rule = make_rule(s.fusion, cov3_of(msg.cov))
        self.filter = TimedFilter(RobotFilter(self.me, Pose(msg.x_m, msg.y_m, msg.yaw_rad), cov3_of(msg.cov),
                                              s.control_noise, s.measurement_noise, s.gate_nis, rule),
                                  msg.stamp_s, s.history_s)

    def _estimate(self, stamp_s: float) -> Send:
        f = self.filter
        assert f is not None
        self._published_step = self.counters.inputs
        return Send(ESTIMATE, None, Estimate(self.me, stamp_s, self.counters.inputs, f.pose.x_m, f.pose.y_m,
                                             f.pose.yaw_rad, rowmajor_of(f.cov)))

    def _when_idle(self) -> list[Send]:
        """Once no input is in hand after a Through came: the grid's beliefs before its
        stamp, and an estimate if inputs were taken since the last one (so a replay sees
        every input taken)."""
        if self._through_arrived_s is None or self._work is not None or self._inputs or self.filter is None:
            return []
        out = self._samples_before(self._through_arrived_s)
        self._through_arrived_s = None
        if self._published_step != self.counters.inputs:
            out.append(self._estimate(self.filter.stamp_s))
        return out

    def _samples_before(self, stamp_s: float) -> list[Send]:
        """Our belief at each grid stamp before ``stamp_s`` not yet published (at most
        MAX_SAMPLES_AT_ONCE: of a longer gap, the latest)."""
        tf = self.filter
        if tf is None:
            return []
        period = self.settings.sample_period_s
        last = math.ceil(stamp_s / period) - 1  # the last k with k * period < stamp_s, give or take rounding
        self._next_sample = max(self._next_sample, last - MAX_SAMPLES_AT_ONCE)
        out = []
        while (t := self._next_sample * period) < stamp_s:
            self._next_sample += 1
            belief = tf.belief_at(t) if t >= tf.start_s else None
            if belief is not None:
                pose, cov = belief
                self._published_step = self.counters.inputs
                out.append(Send(ESTIMATE, None, Estimate(self.me, t, self.counters.inputs, pose.x_m, pose.y_m,
                                                         pose.yaw_rad, rowmajor_of(cov))))
        return out

    def _may_answer(self, req: Seen) -> bool:
        """Whether every input of ours that comes before the detection ``req`` is taken.

        In lockstep, a replay's Through says so: its position is the detection it
        holds back, and detections at one stamp come in team order. Live, our own
        inputs do: we have reached the stamp."""
        if self.filter is None:
            return False
        if self.settings.clocked_by_through:
            idle = self._work is None and not self._inputs
            return idle and (req.stamp_s, self._index[req.sender]) <= self._through
        return req.stamp_s <= self.filter.stamp_s and not self._exchanging()

    def _exchanging(self) -> bool:
        """Under the pairwise rule, whether a Seen of ours is out: our belief must not
        change until its Answer comes, for the target computed the pair's update from it."""
        return self._pairwise and self._work is not None and self._work.waiting_for is not None

    # --- our own inputs, one at a time -----------------------------------------------------

    def _continue(self, now_s: float) -> list[Send]:
        """Finish the frame in hand if it can be, then take inputs until one must wait."""
        out: list[Send] = []
        if self.filter is None:
            return out
        if self._work is not None:
            out += self._work_on_frame(now_s)
        while self._work is None and self._inputs:
            msg = self._inputs.popleft()
            tf = self.filter
            if self._too_old(msg):
                self.counters.too_old += 1
                self.log.append((rj.TOO_OLD, f"{msg.KIND} stamped {msg.stamp_s:.3f} s is older than the filter's "
                                             f"{tf.stamp_s:.3f} s"))
                continue
            if self._too_far(msg):  # came before the Prior, or after a gap in the log
                continue
            out += self._samples_before(msg.stamp_s)
            self.counters.inputs += 1
            out += self._announce_duty(msg.stamp_s)
            if isinstance(msg, Motion):
                self._take_motion(msg)
                self.still.odometry(msg.stamp_s, msg.v_mps, msg.omega_radps)
                broken = self.duties.odometry(msg.stamp_s, msg.v_mps, msg.omega_radps) if self.duties else None
                if broken is not None:
                    self.counters.duties_broken += 1
                    self.warnings.append(f"robot {self.me} moved during its standing duty [{broken.start_s:g} s, "
                                         f"{broken.end_s:g} s): it is no anchor for the rest of that duty")
            else:
                if self._last_frame_s is not None and msg.stamp_s <= self._last_frame_s:
                    self._reject(rj.DUPLICATE, f"a second frame at {msg.stamp_s:.3f} s: one camera frame holds "
                                               "every detection of its stamp")
                    continue
                self._last_frame_s = msg.stamp_s
                self._take_frame(msg)
                self.counters.frames += 1
                self._work = _FrameWork(msg, self.counters.inputs)
                out += self._work_on_frame(now_s)
            out += self._answer_waiting(now_s)
        if self._work is None:
            out += self._answer_waiting(now_s)  # what our exchange held back
        return out + self._when_idle()  # a Through that came while we were busy

    def _too_old(self, msg: Motion | Frame) -> bool:
        """An input of ours stamped before the filter: the past cannot be rewritten."""
        return msg.stamp_s < self.filter.stamp_s  # type: ignore[union-attr]

    def _take_motion(self, msg: Motion) -> None:
        """Our filter, on our own Motion."""
        self.filter.odometry(msg.stamp_s, msg.v_mps, msg.omega_radps)  # type: ignore[union-attr]

    def _take_frame(self, msg: Frame) -> None:
        """Our filter, on our own Frame, before its detections are worked on."""
        self.filter.predict_to(msg.stamp_s)  # type: ignore[union-attr]

    def _standing(self, stamp_s: float) -> bool:
        if self.duties is not None:
            return self.duties.standing(stamp_s)
        return self.settings.anchors == "stationary" and self.still.still_at(stamp_s)

    def _announce_duty(self, stamp_s: float) -> list[Send]:
        """Tell the controller its next duty once the one it was told of has begun."""
        if self.duties is None or (self._announced is not None and stamp_s < self._announced.stamp_s):
            return []
        after = stamp_s if self._announced is None else self._announced.end_s
        duty = self.duties.roster.next_of(self.me, after)
        if duty is None:
            return []
        self._announced = Duty(self.me, duty.start_s, duty.end_s)
        return [Send(DUTY, None, self._announced)]

    def _count(self, outcome: Outcome) -> None:
        c = self.counters
        if outcome is Outcome.FUSED:
            c.fused += 1
        elif outcome is Outcome.GATED:
            c.gated += 1
        else:
            c.degenerate += 1

    def _work_on_frame(self, now_s: float) -> list[Send]:
        w = self._work
        tf = self.filter
        assert w is not None and tf is not None
        if w.waiting_for is not None:
            return []
        detections = w.frame.detections
        t = w.frame.stamp_s
        while w.next_index < len(detections):
            target, range_m, bearing_rad = detections[w.next_index]
            w.next_index += 1
            lm = self.settings.landmarks.get(target)
            if lm is not None:
                if self.settings.anchors == "landmarks":
                    self._count(tf.filter.fuse_landmark(lm.x_m, lm.y_m, landmark_cov(lm), range_m, bearing_rad))
                else:
                    self.counters.landmarks_unused += 1
                continue
            if target not in self.team_set:
                self.counters.unknown_targets += 1
                continue
            if target in self._lost:
                self.counters.skipped_lost += 1
                continue
            if self._observer_rule and self._standing(t):
                self.counters.skipped_standing += 1  # an anchor fuses nothing, as in the simulated swarm
                continue
            released = self._release_earlier_teammates()
            w.waiting_for = target
            timeout = self.settings.reply_timeout_s
            w.deadline_s = None if timeout is None else now_s + timeout
            p = tf.pose
            factor: tuple[float, ...] = ()
            if self._pairwise:
                w.sent = self._pair_rule().side(tf.filter, target)
                factor = w.sent.factor
            seen = Seen(self.me, t, target, range_m, bearing_rad, p.x_m, p.y_m, p.yaw_rad, rowmajor_of(tf.cov),
                        self._standing(t), factor, self.settings.fusion)
            return [*released, Send(REQUEST, target, seen)]
        self._work = None
        tf.corrected()
        return [self._estimate(t)]

    def _on_answer(self, msg: Answer, now_s: float) -> list[Send]:
        if msg.target != self.me:
            return self._reject(rj.MISADDRESSED, f"answer for {msg.target!r} sent to {self.me!r}")
        w = self._work
        if w is None or w.waiting_for != msg.sender or msg.stamp_s != w.frame.stamp_s:
            self.counters.stale += 1
            self.log.append((rj.UNSOLICITED, f"answer from {msg.sender!r} for {msg.stamp_s:.3f} s answers no "
                                             "detection we wait for"))
            return []
        tf = self.filter
        assert tf is not None
        if not self._of_our_rule(msg):
            self._other_rule(msg.sender, msg.rule)
        elif msg.corrects == "both":
            self._count(self._take_pair_half(w, msg, *self._measurement_of(w)))
        elif msg.corrects == "observer":
            self._count(tf.filter.fuse_robot(Pose(msg.x_m, msg.y_m, msg.yaw_rad), cov3_of(msg.cov),
                                             *self._measurement_of(w), msg.shared))
        elif msg.corrects == "target":
            self.counters.corrected_target += 1
            self._count(Outcome(msg.outcome))
        else:
            self.counters.skipped_not_started += 1
        w.waiting_for = None
        w.deadline_s = None
        return self._continue(now_s)

    def _of_our_rule(self, msg: Answer) -> bool:
        """Whether an Answer is one our rule can take: sent under our rule, if it
        names one (since 1.7) (a ``none`` from a teammate on another rule is
        counted as such); then any ``none``, and ``both`` for the pairwise
        rule; ``observer`` with a shared part of our rule's length for ci and
        split-ci; ``observer`` or ``target`` for the paper's rule."""
        if names_another_rule(msg.rule, self.settings.fusion):
            return False
        if msg.corrects == "none":
            return True
        if self._pairwise or msg.corrects == "both":
            return self._pairwise and msg.corrects == "both"
        if self._observer_rule:
            rule = self.filter.filter.fusion  # type: ignore[union-attr]
            return msg.corrects == "observer" and len(msg.shared) == rule.shared_size
        return True

    def _other_rule(self, teammate: str, theirs: str, observer: bool = True) -> None:
        """A teammate on another fusion rule (``theirs``, if its message named it):
        as the observer, the detection is skipped; as the target, its Seen is
        rejected (and answered ``none``)."""
        if observer:
            self.counters.skipped_rule += 1
        else:
            self.counters.rejected += 1
        self.log.append((rj.INCONSISTENT, f"{teammate!r} runs another fusion rule ({theirs or 'not named'}) than "
                                          f"ours ({self.settings.fusion}): "
                                          + ("its answer is not fused" if observer else "its Seen is answered none")))

    def _take_pair_half(self, w: _FrameWork, msg: Answer, range_m: float, bearing_rad: float) -> Outcome:
        """The observer's half of the pair update the target computed and applied:
        the same update, from the same numbers (ours as we sent them, the target's
        as it gave them)."""
        f = self.filter.filter  # type: ignore[union-attr]
        assert w.sent is not None  # our belief has not changed since: _exchanging held it
        theirs = (Pose(msg.x_m, msg.y_m, msg.yaw_rad), cov3_of(msg.cov), msg.factor)
        u = self._pair_rule().update(f, w.sent, msg.sender, theirs, range_m, bearing_rad, observer=True)
        if u.outcome.value != msg.outcome:
            self.counters.rejected += 1
            self.log.append((rj.INCONSISTENT, f"the pair's update with {msg.sender!r} came out {u.outcome.value} "
                                              f"here and {msg.outcome} there: the two agents' noise settings or "
                                              "gates differ"))
        return u.outcome

    def _pair_rule(self) -> PairwiseFactors:
        """Our rule, under the pairwise rule (``_pairwise``)."""
        assert self._pairwise and self.filter is not None
        return cast("PairwiseFactors", self.filter.filter.fusion)

    @staticmethod
    def _measurement_of(w: _FrameWork) -> tuple[float, float]:
        _, range_m, bearing_rad = w.frame.detections[w.next_index - 1]
        return range_m, bearing_rad

    # --- teammates' detections of us -----------------------------------------------------------

    def _not_ours(self, msg: Seen) -> bool:
        """A Seen not for us, from no teammate, or stamped too far ahead: refused (said and counted)."""
        if msg.target != self.me:
            self._reject(rj.MISADDRESSED, f"seen of {msg.target!r} sent to {self.me!r}")
        elif msg.sender not in self.team_set:
            self._reject(rj.UNKNOWN_SENDER, f"seen from unknown robot {msg.sender!r}")
        else:
            return self._too_far(msg)
        return True

    def _on_seen(self, msg: Seen, now_s: float) -> list[Send]:
        if self._not_ours(msg):
            return []
        if names_another_rule(msg.rule, self.settings.fusion):  # said at once: nothing to wait for
            self._other_rule(msg.sender, msg.rule, observer=False)
            return [self._answer_none(msg)]
        if self._a_repeat(msg):  # answered none: its sender may wait for an answer (lockstep: for ever)
            self._reject(rj.DUPLICATE, f"the same Seen from {msg.sender!r} at {msg.stamp_s:.3f} s twice")
            return [self._answer_none(msg)]
        if (self._exchanging() and not self.settings.clocked_by_through
                and self._index[msg.sender] < self._index[self.me]):
            # From a teammate before us in the team's order: held, it could wait on us
            # while we wait on it. One from a teammate after us waits for our exchange
            # (_may_answer): a robot only ever waits on one before it that holds its
            # Seen, so no cycle of waits forms. (In lockstep no Seen is answered while
            # we are busy, and the replay's order forms no cycle.)
            self.counters.refused_exchanging += 1
            return [self._answer_none(msg)]
        return self._hold_or_answer(msg)

    def _hold_or_answer(self, msg: Seen) -> list[Send]:
        """A Seen answered now, or held until we may answer it (answered none if too many wait)."""
        if self._may_answer(msg):
            return self._answer(msg)
        if len(self._requests) >= len(self.settings.team) * 64:
            self.counters.dropped_inputs += 1
            return [self._answer_none(msg)]
        self._requests.append(msg)
        return []

    def _a_repeat(self, msg: Seen) -> bool:
        """Whether this Seen came before: the same teammate, stamp, range and bearing
        (a teammate's Seens of us come in stamp order, on one key)."""
        stamp_s, taken = self._seen_at.get(msg.sender, (float("-inf"), set()))
        if msg.stamp_s > stamp_s:
            stamp_s, taken = msg.stamp_s, set()
            self._seen_at[msg.sender] = (stamp_s, taken)
        elif msg.stamp_s < stamp_s:
            return False  # out of order: not one we can tell
        key = (msg.range_m, msg.bearing_rad)
        if key in taken:
            return True
        taken.add(key)
        return False

    def _release_earlier_teammates(self) -> list[Send]:
        """Pairwise, real time, as a Seen of ours is about to go out: a Seen we hold
        (our inputs had not reached its stamp) from a teammate before us in the
        team's order must not wait for our exchange, for its sender may be waiting
        on us. It is answered now if our inputs have reached its stamp (before our
        Seen, which then carries the result), and none otherwise."""
        if not self._pairwise or self.settings.clocked_by_through or not self._requests:
            return []
        mine = self._index[self.me]
        earlier = [r for r in self._requests if self._index[r.sender] < mine]
        self._requests = [r for r in self._requests if self._index[r.sender] >= mine]
        out: list[Send] = []
        for req in earlier:
            if req.stamp_s <= self.filter.stamp_s:  # type: ignore[union-attr]
                out += self._answer(req)
            else:
                self.counters.refused_exchanging += 1
                out.append(self._answer_none(req))
        return out

    def _answer_waiting(self, now_s: float) -> list[Send]:
        if not self._requests or self.filter is None:
            return []
        due = [r for r in self._requests if self._may_answer(r)]
        if not due:
            return []
        self._requests = [r for r in self._requests if r not in due]
        out: list[Send] = []
        for req in due:
            out += self._answer(req)
        return out

    def _answer_pair(self, req: Seen, observer_pose: Pose, observer_cov: Cov3, late: bool) -> list[Send]:
        """The pairwise rule's joint update, computed here from the Seen and our
        belief (the current one if the Seen is late, as ``fuse_seen_by`` takes it),
        applied to us; the Answer gives our side as it was, for the observer's half."""
        tf = self.filter
        assert tf is not None
        if not (self._pairwise and req.factor):
            self._other_rule(req.sender, req.rule, observer=False)
            return [self._answer_none(req)]
        f = tf.filter
        ours = self._pair_rule().side(f, req.sender)
        u = self._pair_rule().update(f, ours, req.sender, (observer_pose, observer_cov, req.factor), req.range_m,
                                     req.bearing_rad, observer=False)
        if u.factors_disagreed:
            self.counters.factors_disagreed += 1
            self.log.append((rj.INCONSISTENT, f"our factor for {req.sender!r} and its factor for us disagree "
                                              "(a half of an earlier update was lost): their cross-covariance "
                                              "is taken as zero"))
        if u.outcome is Outcome.FUSED:
            tf.corrected()
            self.counters.corrected_by_teammates += 1
            self.counters.corrected_late += late
        out = [self._reply(req, "both", u.outcome.value, ours.pose, ours.cov, factor=ours.factor)]
        if self._work is None and u.outcome is Outcome.FUSED:
            out.append(self._estimate(tf.stamp_s))
        return out

    def _reply(self, req: Seen, corrects: str, outcome: str, pose: Pose, cov: Cov3, factor: tuple[float, ...] = (),
               shared: tuple[float, ...] = ()) -> Send:
        """Our Answer to ``req``, which names our rule."""
        return Send(REPLY, req.sender, Answer(self.me, req.stamp_s, req.sender, corrects, outcome, pose.x_m, pose.y_m,
                                              pose.yaw_rad, rowmajor_of(cov), factor, shared, self.settings.fusion))

    def _answer_none(self, req: Seen) -> Send:
        f = self.filter
        pose, cov = (f.pose, f.cov) if f is not None else (Pose(0.0, 0.0, 0.0), (0.0,) * 6)
        return self._reply(req, "none", "none", pose, cov)

    def _answer(self, req: Seen) -> list[Send]:
        tf = self.filter
        assert tf is not None
        t = req.stamp_s
        out: list[Send] = []
        if t >= tf.stamp_s:
            if self._work is None:
                out += self._samples_before(t)  # our beliefs before t are final: nothing before t can come
            tf.predict_to(t)  # as a measurement at t would: the in-process replay does the same
            at_t, late = (tf.pose, tf.cov), False
        else:
            at_t, late = tf.belief_at(t), True
            if at_t is None:  # before we started, or older than our history: the observer counts it
                return out + [self._answer_none(req)]
        observer_pose = Pose(req.x_m, req.y_m, req.yaw_rad)
        observer_cov = cov3_of(req.cov)
        if self._pairwise or req.factor:
            return out + self._answer_pair(req, observer_pose, observer_cov, late)
        if self._observer_rule:
            # The observer fuses our belief by its rule. On our clock there are no steps:
            # what was given is given from our next input on, as in the in-process replay.
            pose, cov = at_t
            rule = tf.filter.fusion
            shared = rule.shared()
            rule.given()
            rule.step_started()
            return out + [self._reply(req, "observer", "none", pose, cov, shared=shared)]
        side = corrected_side(observer_cov, at_t[1], req.standing, self._standing(t))
        if side is Corrected.OBSERVER:
            pose, cov = at_t
            return out + [self._reply(req, "observer", "none", pose, cov)]
        outcome = tf.filter.fuse_seen_by(observer_pose, observer_cov, req.range_m, req.bearing_rad)
        tf.corrected()
        self.counters.corrected_by_teammates += outcome is Outcome.FUSED
        self.counters.corrected_late += late and outcome is Outcome.FUSED
        out.append(self._reply(req, "target", outcome.value, tf.pose, tf.cov))
        if self._work is None:
            out.append(self._estimate(tf.stamp_s))
        return out
