"""The simhub process: publishes the simulated world over Zenoh.

It publishes exactly the stream of ``simhub.scenario`` (the in-process
reference reads the same one), plus truth on keys that agents never
subscribe to. Each robot's odometry and detections of a step go out as one
``Sensors`` message, stamped with the wall clock for end-to-end latency,
followed by the step's clock tick and truth.

- Start-up (``simhub.hub``): it waits for every agent's liveliness token,
  then hands out the priors until every agent has said Ready.
- ``lockstep``: step k+1 starts only when every live agent has published its
  estimate of step k. Deterministic.
- ``realtime``: steps go out on the wall clock at speed / dt Hz; an estimate
  that arrives after the next step went out is late, and counted.
- A dead agent (its token disappears) is dropped from the barrier with one
  logged line; so is one that stays silent past ``barrier_timeout_s``.
- An agent whose token returns (it was paused, or cut off) gets, before any
  newer input, the odometry of the steps it missed (``simhub.history``): it
  dead-reckons through them, as the robot's own odometry would have carried
  it, and rejoins the barrier with its next estimate.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from protocol.ids import SIMHUB
from protocol.keys import Keys, Leaf
from protocol.messages import End, Estimate, ProtocolError, Ready, Sensors, decode, encode_map
from protocol.session import QueuedSubscriber, declare_publisher, direct
from simhub.config import LOCKSTEP, REALTIME, ScenarioConfig
from simhub.history import OdometryHistory
from simhub.hub import Hub, SimhubError, SimhubOptions
from simhub.scenario import StepEvents, open_stream

# A barrier nobody answers is given up after this many barrier timeouts.
_STALL_LIMIT_FACTOR = 6
# Real time: after the last step's period, how long the simhub still waits for
# agents that fell behind to publish their last estimates before it leaves
# (its leaving tells them to finish). Cut short once every one has.
_LAST_ESTIMATES_S = 10.0
# A resumed simhub does not know how far each agent got: it sends each the
# odometry of this many steps before the resumption, and each keeps what it has.
RESUME_MISSED_STEPS = 100


def sensors_in_publish_order(step: StepEvents, sent_s: float = 0.0) -> list[Sensors]:
    """The stationary robot's Sensors first, then the others' in team order,
    each stamped ``sent_s`` (the wall clock at publication).

    The stationary robot answers requests at once (each observer's first of
    the period; later ones use the belief it kept), so it goes first. It
    comes from the public schedule, which every agent also computes; a
    sensor bridge can do the same. In lockstep the order changes nothing; in
    real time only which replies beat their deadline.
    """
    still = step.tick.stationary
    return sorted(step.sensors(sent_s), key=lambda m: m.sender != still)  # stable: team order after it


class Simhub(Hub):
    def __init__(self, session: Any, keys: Keys, config: ScenarioConfig, seed: int,
                 options: SimhubOptions, log: TextIO = sys.stderr) -> None:
        self.header, self.steps = open_stream(config, seed)
        super().__init__(keys, self.header.team, options, log)
        self.config = config
        self.seed = seed
        pub = lambda key: declare_publisher(session, key)  # noqa: E731
        self.pub_clock = pub(keys.clock)
        self.pubs = {(leaf, r): pub(keys.robot(r, leaf)) for r in self.team
                     for leaf in (Leaf.PRIOR, Leaf.SENSORS, Leaf.TRUTH)}
        # The callbacks wake the loop only when what it waits for may have come.
        self._awaited_step = -1
        self.dropped: set[str] = set()
        self.estimates_of: dict[int, set[str]] = {}
        self.last_step_of: dict[str, int] = {}  # each agent's newest estimate, late ones too
        self.stats: dict[str, Any] = {"late_estimates": 0, "late_steps": 0, "rejected": 0, "steps": 0,
                                      "dropped_agents": [], "dropped_for_silence": [], "readmitted": 0, "rejoined": [],
                                      "missed_steps_sent": 0, "mode": options.mode, "speed": options.speed}
        self._published_step = -1
        # What a returning agent missed, and who came back since the last step went out.
        self._history = OdometryHistory(self.team)
        self._returned: set[str] = set()
        self._closed_step = -1  # estimates of this step and earlier were already judged
        self.finished = False  # after the last step, agents leaving is expected
        # Lockstep waits on each estimate. In real time they only feed the late
        # count, so they wait in Zenoh's queue until the simhub looks, between
        # the agents' bursts (``_take_estimates``).
        self._queued_estimates: QueuedSubscriber | None = None
        if options.mode == REALTIME:
            self._queued_estimates = QueuedSubscriber(session, keys.all_robots(Leaf.ESTIMATE), self._on_sample)
            estimates = self._queued_estimates
        else:
            estimates = session.declare_subscriber(keys.all_robots(Leaf.ESTIMATE), direct(self._on_sample))
        self._subs = [
            estimates,
            session.declare_subscriber(keys.all_robots(Leaf.READY), direct(self._on_sample)),
            session.liveliness().declare_subscriber(keys.all_alive_agents, direct(self._on_alive), history=True),
            session.liveliness().declare_subscriber(keys.all_alive_observers, direct(self._on_observer), history=True),
        ]
        self._token = session.liveliness().declare_token(keys.alive_simhub)

    def _take_estimates(self) -> None:
        """Real time: handle the estimates that came since we last looked."""
        if self._queued_estimates is not None:
            self._queued_estimates.drain()

    def _on_sample(self, sample: Any) -> None:
        with self._lock:
            self._handle("msg", str(sample.key_expr), sample.payload.to_bytes())

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        with self._lock:
            self._handle("lost" if sample.kind == zenoh.SampleKind.DELETE else "alive", str(sample.key_expr), b"")
        self._changed.set()

    def _handle(self, kind: str, key: str, raw: bytes) -> None:
        if kind in ("alive", "lost"):
            try:
                robot = self.keys.robot_of(key)
            except ValueError:
                return
            if robot not in self.team:
                return
            if kind == "alive":
                self.alive.add(robot)
                if robot in self.gone:  # back from a pause or a cut: what it missed goes out first
                    self.gone.discard(robot)
                    self._returned.add(robot)
                    self.stats["rejoined"].append(robot)
                    self._say(f"agent {robot} is back (its liveliness token returned)")
            elif robot in self.alive and not self.finished:
                self.alive.discard(robot)
                self.gone.add(robot)
                self._drop(robot, "its liveliness token is gone (the process died or left)")
            return
        try:
            msg = self.keys.check_sender(key, decode(raw))
        except ProtocolError as exc:
            self.stats["rejected"] += 1
            self.refuse(exc, key)
            return
        if isinstance(msg, Ready) and msg.sender in self.team:
            self.ready.add(msg.sender)
            self._changed.set()
        elif isinstance(msg, Estimate) and msg.sender in self.team:
            self.last_step_of[msg.sender] = max(self.last_step_of.get(msg.sender, -1), msg.step)
            if msg.sender in self.dropped and msg.sender not in self.gone:
                # It was only slow: take it back into the barrier.
                self.dropped.discard(msg.sender)
                self.stats["readmitted"] += 1
                self._say(f"agent {msg.sender} is back (estimate of step {msg.step}); it rejoins the barrier")
            if msg.step <= self._closed_step or (self.opt.mode == REALTIME and msg.step < self._published_step):
                self.stats["late_estimates"] += 1  # its step was already judged, or its successor is out
            else:
                got = self.estimates_of.setdefault(msg.step, set())
                got.add(msg.sender)
                if msg.step == self._awaited_step and got >= set(self.team) - self.dropped:
                    self._changed.set()

    def _drop(self, robot: str, why: str, silent: bool = False) -> None:
        if robot not in self.dropped:
            self.dropped.add(robot)
            self.stats["dropped_agents"].append(robot)
            if silent:
                self.stats["dropped_for_silence"].append(robot)
            self._say(f"dropping agent {robot} from the barrier: {why}")

    def wait_for_agents(self) -> None:
        if self.opt.resume_after_step is not None:
            self._resume(self.opt.resume_after_step)
            return
        priors = {p.sender: p.encode() for p in self.header.priors}
        self.start_up(priors, lambda robot, raw: self.pubs[(Leaf.PRIOR, robot)].put(raw))
        for t in self.header.initial_truth:
            self.pubs[(Leaf.TRUTH, t.sender)].put(t.encode())
        self._say(f"all {len(self.team)} agents ready; running {self.config.steps} steps ({self.opt.mode})")

    def _resume(self, last: int) -> None:
        """Take over a run whose simhub died after publishing step ``last``: the
        world is computed again up to it, unpublished; the agents, still running,
        get the odometry of its last RESUME_MISSED_STEPS steps (each keeps what it
        has) and then the steps after it."""
        for step in self.steps:
            self._history.record(step.tick.step, step.odometry)
            if step.tick.step == last:
                break
        else:
            raise SimhubError(f"cannot resume after step {last}: the run has {self.config.steps} steps")
        self._published_step = self._closed_step = last
        self.stats["steps"] = last + 1
        self.stats["resumed_after_step"] = last
        self.stats["rejoined"] = list(self.team)  # every agent was cut off from its source, and comes back
        # The agents only: an observer that left with the last simhub would keep us waiting for nothing.
        self.wait_for_tokens(observers=False)
        with self._lock:
            for robot in self.team:
                self.last_step_of.setdefault(robot, last - RESUME_MISSED_STEPS)
            self._returned = set(self.team)
        self._send_missed()
        self._say(f"resumed after step {last}, with all {len(self.team)} agents; "
                  f"running to step {self.config.steps - 1} ({self.opt.mode})")

    def _outbox(self, step: StepEvents) -> list[tuple[Any, dict[str, Any]]]:
        """Step k's inputs for the agents, built and checked before their time comes."""
        return [(self.pubs[(Leaf.SENSORS, m.sender)], m.to_map()) for m in sensors_in_publish_order(step)]

    def _send_missed(self) -> None:
        """To each agent back since the last step: what it missed, before anything newer."""
        with self._lock:
            returned, self._returned = sorted(self._returned), set()
        for robot in returned:
            # After the last step it estimated: inputs that reached it later it keeps.
            missed = self._history.missed(robot, self.last_step_of.get(robot, -1))
            for m in missed:
                self.pubs[(Leaf.SENSORS, robot)].put(m.encode())
            if missed:
                n = sum(len(m.controls) for m in missed)
                self.stats["missed_steps_sent"] += n
                self._say(f"sent agent {robot} the odometry of the {n} steps it missed "
                          f"({missed[0].first_step} to {missed[0].first_step + n - 1})")

    def _publish(self, step: StepEvents, outbox: list[tuple[Any, dict[str, Any]]]) -> None:
        self._send_missed()
        with self._lock:  # back since: withheld until what it missed has gone out
            away = self.gone | self._returned
        # The agents' inputs first: they are on the critical path of the step.
        # An agent that is away gets them with the step after it is back.
        for pub, body in outbox:
            if body["sender"] in away:
                continue
            body["sent_s"] = time.time()  # the wall clock as it goes out, for end-to-end latency
            pub.put(encode_map(body))
        self._history.record(step.tick.step, step.odometry)
        self.pub_clock.put(step.tick.encode())
        for t in step.truth:
            self.pubs[(Leaf.TRUTH, t.sender)].put(t.encode())
        self._published_step = step.tick.step

    def _sleep_until(self, when_s: float) -> None:
        while (remaining_s := when_s - time.monotonic()) > 0:
            self._drain(remaining_s)
            self._send_missed()

    def _barrier(self, k: int) -> None:
        start = time.monotonic()
        deadline = start + self.opt.barrier_timeout_s
        self._awaited_step = k
        said_stall = False
        while True:
            with self._lock:
                members = set(self.team) - self.dropped
                waiting = members - self.estimates_of.get(k, set())
            if not waiting:
                break
            now = time.monotonic()
            if now > deadline:
                if waiting == members:
                    # Nobody answers: dropping them all would only race ahead. Wait, up to a limit.
                    if now - start > _STALL_LIMIT_FACTOR * self.opt.barrier_timeout_s:
                        raise SimhubError(f"no agent has answered step {k} for {now - start:.0f} s: giving up")
                    if not said_stall:
                        self._say(f"every agent is silent at step {k}; waiting")
                        said_stall = True
                else:
                    with self._lock:
                        for robot in sorted(waiting):
                            self._drop(robot, f"no estimate of step {k} within {self.opt.barrier_timeout_s:g} s", silent=True)
                    break
            self._drain(0.05)
            # Teammates may wait for one that is back: what it missed goes out now.
            self._send_missed()
        with self._lock:
            self.estimates_of.pop(k, None)
            self._closed_step = k

    def _wait_for_stragglers(self, last: int) -> None:
        """Real time, at the end: wait (bounded) until every live agent has published
        its estimate of step ``last``, so that leaving loses none of them."""
        deadline = time.monotonic() + _LAST_ESTIMATES_S
        while time.monotonic() < deadline:
            self._take_estimates()
            with self._lock:
                behind = [r for r in self.team if r not in self.gone and self.last_step_of.get(r, -1) < last]
            if not behind:
                return
            self._drain(0.02)
            self._send_missed()  # one back in these last seconds still catches up
        self._say(f"leaving with {len(behind)} agents still behind step {last}: {', '.join(behind[:5])}")

    def run(self) -> dict[str, Any]:
        self.wait_for_agents()
        period_s = self.config.dt_s / self.opt.speed
        started_s = time.monotonic()
        first = self._published_step + 1  # 0, or the step a resumed run goes on from, at once
        t0 = started_s - first * period_s
        for step in self.steps:
            k = step.tick.step
            outbox = self._outbox(step)
            if self.opt.mode == REALTIME:
                self._sleep_until(t0 + k * period_s)
                self._take_estimates()  # the ones published before step k goes out are on time
                if k > first:
                    with self._lock:
                        got = self.estimates_of.pop(k - 1, set())
                        self._closed_step = k - 1
                    if (set(self.team) - self.dropped) - got:
                        self.stats["late_steps"] += 1
            self._publish(step, outbox)
            self.stats["steps"] += 1
            if self.opt.mode == LOCKSTEP:
                self._barrier(k)
        if self.opt.mode == REALTIME:
            # Give the last step one period, like every other.
            self._sleep_until(t0 + (self._published_step + 1) * period_s)
            self._take_estimates()
            with self._lock:
                got = self.estimates_of.pop(self._published_step, set())
            if (set(self.team) - self.dropped) - got:
                self.stats["late_steps"] += 1
            self._wait_for_stragglers(self._published_step)
        for rid in self.team:  # the run is over: an agent that loses us now may leave
            self.pubs[(Leaf.SENSORS, rid)].put(End(SIMHUB, (self._published_step + 1) * self.config.dt_s,
                                                   self.stats["steps"]).encode())
        self.finished = True
        if self._queued_estimates is not None:
            self.stats["rejected"] += self._queued_estimates.errors
        self.stats["wall_s"] = time.monotonic() - started_s
        self._say(f"done: {self.stats['steps']} steps in {self.stats['wall_s']:.2f} s"
                  + (f", {self.stats['late_steps']} late" if self.opt.mode == REALTIME else ""))
        return self.stats

    def close(self) -> None:
        self._token.undeclare()


def run_simhub(session_opener: Any, keys: Keys, config: ScenarioConfig, seed: int,
               options: SimhubOptions, report_path: Path | None = None, log: TextIO = sys.stderr) -> dict[str, Any]:
    with session_opener() as session:
        hub = Simhub(session, keys, config, seed, options, log)
        try:
            stats = hub.run()
        finally:
            hub.close()
    stats["refused_by_kind"] = dict(hub.rejections.counts)
    if report_path is not None:
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(stats, indent=2) + "\n")
    return stats
