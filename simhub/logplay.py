"""The simhub for a real log: each robot's own inputs, at their own stamps, over Zenoh.

It publishes what ``simhub.replay`` orders, as Motion and Frame messages on
each robot's ``sensors`` key, its Prior at the robot's start, and truth (at
the evaluation grid's stamps) on keys agents never read.

- Start-up: the simulator's (``simhub.hub``): wait for every agent's token,
  hand out the priors until every agent says Ready.
- ``lockstep``: round by round (``simhub.replay.lockstep_rounds``): every
  robot's inputs up to a frame that sees a teammate, a Through to the robots
  it sees, then wait for the observer's estimate after that frame. As fast
  as the agents go, and exactly the in-process replay.
- ``realtime``: every input goes out at its stamp on the wall clock, times
  ``speed``; agents answer from what they have, with deadlines.

A dead agent (its token gone) is dropped from the barrier with one logged line.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from agent.models import rowmajor_of
from protocol.keys import Keys, Leaf
from protocol.ids import SIMHUB
from protocol.messages import End, Estimate, Frame, Motion, Prior, ProtocolError, Ready, Through, Truth, decode
from protocol.session import declare_publisher, direct
from simhub.config import LOCKSTEP
from simhub.hub import Hub, SimhubError, SimhubOptions
from simhub.mrclam import MrclamLog
from simhub.replay import FRAME, Input, ReplayConfig, ReplayInputs, lockstep_rounds

def input_message(robot: str, item: Input) -> Motion | Frame:
    if item.kind == FRAME:
        return Frame(robot, item.stamp_s, item.sightings)
    return Motion(robot, item.stamp_s, item.v_mps, item.omega_radps)


def truth_messages(log: MrclamLog, team: tuple[str, ...], period_s: float, end_s: float) -> list[Truth]:
    """Truth at every multiple of ``period_s`` where it is known, in stamp order."""
    out = []
    k = 0
    while k * period_s <= end_s + 1e-9:
        t = k * period_s
        for rid in team:
            pose = log.truth[rid].at(t)
            if pose is not None:
                out.append(Truth(rid, t, k, *pose))
        k += 1
    return out


class LogPlayer(Hub):
    def __init__(self, session: Any, keys: Keys, log: MrclamLog, inputs: ReplayInputs, config: ReplayConfig,
                 options: SimhubOptions, stderr: TextIO = sys.stderr) -> None:
        super().__init__(keys, tuple(inputs.starts), options, stderr)  # a robot that never starts has no agent
        self.inputs = inputs
        self.config = config
        pub = lambda key: declare_publisher(session, key)  # noqa: E731
        self.pubs = {(leaf, r): pub(keys.robot(r, leaf)) for r in self.team
                     for leaf in (Leaf.PRIOR, Leaf.SENSORS, Leaf.TRUTH)}
        self.truth = truth_messages(log, self.team, config.sample_period_s, inputs.end_s)
        self._truth_next = 0
        self.latest_step: dict[str, int] = dict.fromkeys(self.team, -1)
        self.latest_stamp_s: dict[str, float] = dict.fromkeys(self.team, -math.inf)
        self.sent: dict[str, int] = dict.fromkeys(self.team, 0)
        self.finished = False
        self.stats: dict[str, Any] = {"mode": options.mode, "speed": options.speed, "inputs": 0, "rounds": 0,
                                      "rejected": 0, "dropped_agents": [], "truth": len(self.truth)}
        self._subs = [
            session.declare_subscriber(keys.all_robots(Leaf.ESTIMATE), direct(self._on_sample)),
            session.declare_subscriber(keys.all_robots(Leaf.READY), direct(self._on_sample)),
            session.liveliness().declare_subscriber(keys.all_alive_agents, direct(self._on_alive), history=True),
            session.liveliness().declare_subscriber(keys.all_alive_observers, direct(self._on_observer), history=True),
        ]
        self._token = session.liveliness().declare_token(keys.alive_simhub)

    # --- callbacks (Zenoh's thread) -------------------------------------------------------

    def _on_sample(self, sample: Any) -> None:
        try:
            msg = self.keys.check_sender(str(sample.key_expr), decode(sample.payload.to_bytes()))
        except ProtocolError as exc:
            with self._lock:
                self.stats["rejected"] += 1
                self.refuse(exc, str(sample.key_expr))
            return
        with self._lock:
            if isinstance(msg, Ready) and msg.sender in self.latest_step:
                self.ready.add(msg.sender)
            elif isinstance(msg, Estimate) and msg.sender in self.latest_step:
                self.latest_step[msg.sender] = max(self.latest_step[msg.sender], msg.step)
                self.latest_stamp_s[msg.sender] = max(self.latest_stamp_s[msg.sender], msg.stamp_s)
            else:
                return
        self._changed.set()

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        try:
            robot = self.keys.robot_of(str(sample.key_expr))
        except ValueError:
            return
        with self._lock:
            if robot not in self.latest_step:
                return
            if sample.kind == zenoh.SampleKind.DELETE:
                if robot in self.alive and not self.finished:
                    self.gone.add(robot)
                    self.stats["dropped_agents"].append(robot)
                    self._say(f"agent {robot} is gone; the replay goes on without it")
                self.alive.discard(robot)
            else:
                self.alive.add(robot)
        self._changed.set()

    # --- the loop --------------------------------------------------------------------------

    def wait_for_agents(self) -> None:
        cov = rowmajor_of(self.config.initial_cov())
        priors = {r: Prior(r, s.stamp_s, 0, *s.pose, cov).encode() for r, s in self.inputs.starts.items()}
        self.start_up(priors, lambda robot, raw: self.pubs[(Leaf.PRIOR, robot)].put(raw))
        self._say(f"all {len(self.team)} agents ready; replaying {self.inputs.end_s:.1f} s of the log "
                  f"({len(self.inputs.inputs)} inputs, {self.opt.mode})")

    def _put(self, robot: str, item: Input) -> None:
        self.pubs[(Leaf.SENSORS, robot)].put(input_message(robot, item).encode())
        self.sent[robot] += 1
        self.stats["inputs"] += 1

    def _truth_until(self, stamp_s: float) -> None:
        truth = self.truth
        while self._truth_next < len(truth) and truth[self._truth_next].stamp_s <= stamp_s:
            t = truth[self._truth_next]
            self.pubs[(Leaf.TRUTH, t.sender)].put(t.encode())
            self._truth_next += 1

    def _last_sample_s(self) -> float:
        """The grid's last stamp, computed as the grid does (``swarmloc.eval.replay.sample_stamps_s``)."""
        return math.floor(self.inputs.end_s / self.config.sample_period_s + 1e-9) * self.config.sample_period_s

    def _after_the_end_s(self) -> float:
        """The first grid stamp after the last input: every input before it has been sent, so
        a Through there lets each agent publish its beliefs at the grid's last stamps."""
        period = self.config.sample_period_s
        return (math.floor(self.inputs.end_s / period + 1e-9) + 1) * period

    def _barrier(self, robots: list[str], until_s: float = -math.inf) -> None:
        """Wait until each live robot of ``robots`` has estimated after all its inputs sent,
        and at ``until_s`` or later."""
        deadline = time.monotonic() + self.opt.barrier_timeout_s
        while True:
            with self._lock:
                waiting = [r for r in robots if r not in self.gone and (
                    self.latest_step[r] < self.sent[r] or self.latest_stamp_s[r] < until_s)]
            if not waiting:
                return
            if time.monotonic() > deadline:
                raise SimhubError(f"agents {waiting} have not estimated after their inputs for "
                                   f"{self.opt.barrier_timeout_s:g} s")
            self._drain(0.05)

    def run(self) -> dict[str, Any]:
        self.wait_for_agents()
        t0 = time.monotonic()
        members = set(self.team)
        if self.opt.mode == LOCKSTEP:
            for rnd in lockstep_rounds(self.inputs):
                for rid, items in rnd.inputs.items():
                    if rid in members:
                        for item in items:
                            self._put(rid, item)
                stamp = rnd.meeting[1] if rnd.meeting else self._after_the_end_s()
                self._truth_until(stamp)
                through = Through(SIMHUB, stamp, rnd.meeting[0] if rnd.meeting else self.team[0]).encode()
                for rid in rnd.seen:
                    if rid in members:
                        self.pubs[(Leaf.SENSORS, rid)].put(through)
                self.stats["rounds"] += 1
                if rnd.meeting:
                    self._barrier([rnd.meeting[0]])
                else:  # the end: every robot's beliefs up to the grid's last stamp
                    self._barrier(list(self.team), self._last_sample_s())
        else:
            team = self.inputs.team
            for item in self.inputs.inputs:
                rid = team[item.robot_index]
                if rid not in members:
                    continue
                when = t0 + item.stamp_s / self.opt.speed
                while (remaining := when - time.monotonic()) > 0:
                    self._drain(remaining)
                self._truth_until(item.stamp_s)
                self._put(rid, item)
            self._truth_until(self.inputs.end_s)
            through = Through(SIMHUB, self._after_the_end_s(), self.team[0]).encode()
            for rid in self.team:  # each agent estimates the rest of the grid, after its last input
                self.pubs[(Leaf.SENSORS, rid)].put(through)
            try:
                self._barrier(list(self.team), self._last_sample_s())
            except SimhubError as exc:
                self._say(f"at the end: {exc}")
        for rid in self.team:  # the run is over: an agent that loses us now may leave
            self.pubs[(Leaf.SENSORS, rid)].put(End(SIMHUB, self.inputs.end_s, self.sent[rid]).encode())
        self.finished = True
        self.stats["wall_s"] = time.monotonic() - t0
        self.stats["sent"] = dict(self.sent)
        self._say(f"done: {self.stats['inputs']} inputs in {self.stats['wall_s']:.2f} s"
                  + (f", {self.stats['rounds']} rounds" if self.opt.mode == LOCKSTEP else ""))
        return self.stats

    def close(self) -> None:
        self._token.undeclare()


def run_log_player(session_opener: Any, keys: Keys, log: MrclamLog, inputs: ReplayInputs, config: ReplayConfig,
                   options: SimhubOptions, report_path: Path | None = None,
                   stderr: TextIO = sys.stderr) -> dict[str, Any]:
    with session_opener() as session:
        player = LogPlayer(session, keys, log, inputs, config, options, stderr)
        try:
            stats = player.run()
        finally:
            player.close()
    stats["refused_by_kind"] = dict(player.rejections.counts)
    if report_path is not None:
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(stats, indent=2) + "\n")
    return stats
