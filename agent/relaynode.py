"""The time-stamped agent under the relay rule (``--fusion relay``): it moves inputs, not beliefs.

Each agent keeps the team's joint filter (``agent.relay.TimedRelay``) on the
inputs it holds: all of its own, and of each teammate those up to where it
last heard of it, directly or along a chain of meetings. Its estimate is its
own block of that filter.

A frame that sees teammate j sends j a Seen with what this agent holds of
every robot (``held``) and the inputs it holds past what it last learned j
holds (``relayed``); j takes them, answers with what the Seen says this
agent lacks (corrects ``inputs``), and runs its filter on. Once every
teammate of the frame has answered, this agent runs its own. Two messages
per detection; one that would pass the protocol's limit goes in parts
(``more``). Nothing else is sent, and no robot hears every update.

In lockstep (``clocked_by_through``) a Seen is answered once every input of
this agent before the detection is taken, as under the other rules: the
agent's bound of its own inputs moves to the detection's place, and the
exchange is the in-process replay's (``swarmloc.eval.replay``, de-relay),
estimate for estimate. Otherwise a Seen is answered at once with what is
held: the relay rule has no belief to wait for, and what the agent's inputs
bring later goes with its next exchange.
"""

from __future__ import annotations


from agent.models import Pose, cov3_of, rowmajor_of
from agent.node import REPLY, REQUEST, Send
from agent.relay import FRAME, MOTION, RelayError, RobotStart, TimedInput, TimedRelay
from agent.relaywire import held_of_wire, held_to_wire, messages_in_parts, sections_of_wire
from agent.timed import TimedAgentNode, TimedSettings
from agent.ekf import Outcome
from agent.fusion import RELAY, names_another_rule
from protocol import rejections as rj
from protocol.messages import Answer, Frame, Motion, Prior, RelayedSection, Seen

# The most relayed inputs held in parts of messages not yet complete: beyond it, the oldest are dropped.
MAX_PARTS_INPUTS = 1_000_000


class RelayAgentNode(TimedAgentNode):
    def __init__(self, settings: TimedSettings) -> None:
        if settings.fusion != RELAY:
            raise ValueError(f"a relay agent runs the relay rule, not {settings.fusion!r}")
        super().__init__(settings)
        self._observer_rule = False
        self.holder: TimedRelay | None = None
        # Parts of a Seen or an Answer not yet complete, by (sender, kind, stamp); and Seens complete,
        # waiting to be answered, with their sections.
        self._parts: dict[tuple[str, str, float], list[RelayedSection]] = {}
        self._complete: dict[tuple[str, float], tuple[RelayedSection, ...]] = {}

    # --- our inputs ----------------------------------------------------------------------

    def _start(self, msg: Prior) -> None:
        """The team's filter, from our prior: teammates join it as their inputs come."""
        s = self.settings
        landmarks = s.landmarks if s.anchors == "landmarks" else {}
        self.holder = TimedRelay(self.me, s.team, landmarks, s.control_noise, s.measurement_noise, s.gate_nis)
        self.holder.start(self.me, RobotStart(msg.stamp_s, Pose(msg.x_m, msg.y_m, msg.yaw_rad), cov3_of(msg.cov)))
        self._refresh()

    def _refresh(self) -> None:
        """Our filter is our block of the joint filter, which a rerun replaces."""
        assert self.holder is not None
        self.filter = self.holder.filter.blocks[self.me]

    def _settle(self) -> None:
        h = self.holder
        assert h is not None
        h.settle()
        self._refresh()
        c = self.counters
        c.fused, c.gated, c.degenerate = (h.outcome_count(o) for o in (Outcome.FUSED, Outcome.GATED,
                                                                      Outcome.DEGENERATE))

    def queue_lengths(self) -> dict[str, int]:
        return super().queue_lengths() | {"parts": sum(len(parts) for parts in self._parts.values())}

    def _too_old(self, msg: Motion | Frame) -> bool:
        """Before our last input in the team's order (a Motion at a frame's stamp comes before it)."""
        assert self.holder is not None
        return not self.holder.accepts(msg.stamp_s, MOTION if isinstance(msg, Motion) else FRAME)

    def _take_motion(self, msg: Motion) -> None:
        assert self.holder is not None
        self.holder.own(TimedInput(msg.stamp_s, MOTION, msg.v_mps, msg.omega_radps, ()))
        self._settle()

    def _take_frame(self, msg: Frame) -> None:
        assert self.holder is not None
        self.holder.own(TimedInput(msg.stamp_s, FRAME, 0.0, 0.0, msg.detections))

    def _work_on_frame(self, now_s: float) -> list[Send]:
        w = self._work
        assert w is not None and self.holder is not None
        if w.waiting_for is not None:
            return []
        t = w.frame.stamp_s
        while w.next_index < len(w.frame.detections):
            target, range_m, bearing_rad = w.frame.detections[w.next_index]
            w.next_index += 1
            if target in self.settings.landmarks:
                if self.settings.anchors != "landmarks":
                    self.counters.landmarks_unused += 1
                continue  # the joint filter takes it, under --anchors landmarks
            if target not in self.team_set:
                self.counters.unknown_targets += 1
                continue
            if target in w.asked:
                continue  # one exchange with a teammate per frame brings all there is
            if target in self._lost:
                self.counters.skipped_lost += 1
                continue
            w.asked.add(target)
            w.waiting_for = target
            timeout = self.settings.reply_timeout_s
            w.deadline_s = None if timeout is None else now_s + timeout
            return self._send_seen(target, t, range_m, bearing_rad)
        self._work = None
        self._settle()
        return [self._estimate(t)]

    def _send_seen(self, target: str, stamp_s: float, range_m: float, bearing_rad: float) -> list[Send]:
        """Our Seen of ``target``, in parts if need be: what we hold, and what it may lack."""
        h = self.holder
        assert h is not None and self.filter is not None
        pose, cov = self.filter.belief_at(stamp_s) or (self.filter.pose, self.filter.cov)
        held = held_to_wire(h.holdings())

        def seen(part: tuple[RelayedSection, ...], more: bool) -> Seen:
            return Seen(self.me, stamp_s, target, range_m, bearing_rad, pose.x_m, pose.y_m, pose.yaw_rad,
                        rowmajor_of(cov), False, rule=RELAY, held=held, relayed=part, more=more)

        messages = messages_in_parts(seen, h.missing_for(h.known[target], target))
        self.counters.relay_parts_out += len(messages) - 1
        return [Send(REQUEST, target, m) for m in messages]

    def _on_answer(self, msg: Answer, now_s: float) -> list[Send]:
        if msg.target != self.me:
            return self._reject(rj.MISADDRESSED, f"answer for {msg.target!r} sent to {self.me!r}")
        if msg.sender not in self.team_set:
            return self._reject(rj.UNKNOWN_SENDER, f"answer from unknown robot {msg.sender!r}")
        sections = self._gather(msg.sender, msg.KIND, msg.stamp_s, msg.relayed, msg.more)
        if sections is None:
            return []
        w = self._work
        awaited = w is not None and w.waiting_for == msg.sender and msg.stamp_s == w.frame.stamp_s
        ours = not names_another_rule(msg.rule, RELAY) and msg.corrects in ("inputs", "none")
        brings_inputs = ours and msg.corrects == "inputs"
        if brings_inputs:
            self._take_answer(msg, sections)
        if not awaited:
            # After our deadline (or never asked for): inputs are inputs, and they are taken all the same.
            self.counters.stale += 1
            if brings_inputs:
                if w is None:
                    self._settle()
                    return [self._estimate(self.filter.stamp_s)]  # type: ignore[union-attr]
            else:
                self.log.append((rj.UNSOLICITED, f"answer from {msg.sender!r} for {msg.stamp_s:.3f} s answers no "
                                                 "detection we wait for"))
            return []
        assert w is not None
        if not ours:
            self._other_rule(msg.sender, msg.rule)
        elif msg.corrects == "none":
            self.counters.skipped_not_started += 1
        w.waiting_for = None
        w.deadline_s = None
        return self._continue(now_s)

    def _take_answer(self, msg: Answer, sections: tuple[RelayedSection, ...]) -> None:
        h = self.holder
        assert h is not None
        n = len(self.settings.team)
        try:
            h.answered(msg.sender, sections_of_wire(sections, n), held_of_wire(msg.held, n))
        except RelayError as exc:
            self._reject(rj.INCONSISTENT, f"the inputs {msg.sender!r} relayed: {exc}")

    def _gather(self, sender: str, kind: str, stamp_s: float, relayed: tuple[RelayedSection, ...],
                more: bool) -> tuple[RelayedSection, ...] | None:
        """A message's sections once its last part has come; None while more are to come. A
        sender's messages on one key come in order, so a part of another message from it drops
        what is left of an earlier one, whose last part was lost."""
        key = (sender, kind, stamp_s)
        for lost in [k for k in self._parts if k[:2] == key[:2] and k != key]:
            self._drop_parts(lost, "its last part never came")
        if not more:
            return (*self._parts.pop(key, ()), *relayed)
        self._parts.setdefault(key, []).extend(relayed)
        while sum(len(sec[5]) + 1 for parts in self._parts.values() for sec in parts) > MAX_PARTS_INPUTS:
            self._drop_parts(next(iter(self._parts)), f"over {MAX_PARTS_INPUTS} inputs wait in parts")
        return None

    def _drop_parts(self, key: tuple[str, str, float], why: str) -> None:
        parts = self._parts.pop(key)
        self.counters.dropped_inputs += sum(len(sec[5]) for sec in parts)
        self.log.append((rj.BUFFER_FULL, f"the parts of a {key[1]} from {key[0]!r} at {key[2]:.3f} s dropped: {why}"))

    # --- teammates' detections of us -----------------------------------------------------

    def _on_seen(self, msg: Seen, now_s: float) -> list[Send]:
        if self._not_ours(msg):
            return []
        sections = self._gather(msg.sender, msg.KIND, msg.stamp_s, msg.relayed, msg.more)
        if sections is None:
            return []
        if msg.rule != RELAY:  # another rule, or a sender before 1.7, which names none: it sends no inputs
            self._other_rule(msg.sender, msg.rule, observer=False)
            return [self._answer_none(msg)]
        if self._a_repeat(msg):
            self._reject(rj.DUPLICATE, f"the same Seen from {msg.sender!r} at {msg.stamp_s:.3f} s twice")
            return [self._answer_none(msg)]
        key = (msg.sender, msg.stamp_s)
        self._complete[key] = sections
        out = self._hold_or_answer(msg)
        if all(held is not msg for held in self._requests):  # answered (which took them), or refused
            self._complete.pop(key, None)
        return out

    def peer_lost(self, robot_id: str, now_s: float) -> list[Send]:
        self._complete = {k: v for k, v in self._complete.items() if k[0] != robot_id}
        self._parts = {k: v for k, v in self._parts.items() if k[0] != robot_id}
        return super().peer_lost(robot_id, now_s)

    def _may_answer(self, req: Seen) -> bool:
        """In lockstep, once every input of ours before the detection is taken; otherwise at once."""
        if self.holder is None:
            return False
        return super()._may_answer(req) if self.settings.clocked_by_through else True

    def _answer(self, req: Seen) -> list[Send]:
        h = self.holder
        assert h is not None and self.filter is not None
        sections = self._complete.pop((req.sender, req.stamp_s), ())
        if req.stamp_s < h.starts[self.me].stamp_s:
            return [self._answer_none(req)]  # before we started: the observer counts it
        out: list[Send] = []
        if self._work is None and req.stamp_s >= self.filter.stamp_s:
            out += self._samples_before(req.stamp_s)  # our beliefs before the stamp are final
        if self.settings.clocked_by_through:
            h.reach(h.place(req.sender, req.stamp_s, FRAME))
        n = len(self.settings.team)
        try:
            back, holdings = h.answer(req.sender, held_of_wire(req.held, n), sections_of_wire(sections, n))
        except RelayError as exc:
            self._reject(rj.INCONSISTENT, f"the inputs {req.sender!r} relayed: {exc}")
            return out + [self._answer_none(req)]
        held = held_to_wire(holdings)
        self._settle()
        pose, cov = self.filter.pose, self.filter.cov

        def answer(part: tuple[RelayedSection, ...], more: bool) -> Answer:
            return Answer(self.me, req.stamp_s, req.sender, "inputs", "none", pose.x_m, pose.y_m, pose.yaw_rad,
                          rowmajor_of(cov), rule=RELAY, relayed=part, more=more, held=held)

        messages = messages_in_parts(answer, back)
        self.counters.relay_parts_out += len(messages) - 1
        out += [Send(REPLY, req.sender, m) for m in messages]
        if self._work is None:
            out.append(self._estimate(self.filter.stamp_s))
        return out
