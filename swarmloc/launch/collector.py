"""The launcher's view of a run: what a user or an evaluator sees on the wire.

Its own Zenoh session records estimates and truth, and with the tap also
every detection and inter-agent message, as an independent count.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent.models import cov3_of
from protocol.keys import Keys, Leaf
from protocol.messages import Anchor, Belief, BeliefRequest, Estimate, ProtocolError, Refusal, Sensors, Tick, Truth, decode
from protocol.schedule import Schedule
from protocol.session import QueuedSubscriber, direct


class Collector:
    """The launcher's view of the run, filled from Zenoh callbacks and, without
    the tap, from queued samples the launcher's loop drains (``drain``): then
    ``est_arrival_s`` holds when an estimate was drained, not when it came."""

    def __init__(self, keys: Keys, team: tuple[str, ...], steps: int) -> None:
        self.keys = keys
        self.team = team
        self.index = {r: i for i, r in enumerate(team)}
        self.lock = threading.Lock()
        n = len(team)
        self.states = np.full((steps, n, 9), np.nan)
        self.truth = np.full((steps, n, 3), np.nan)
        self.est_arrival_s = np.full((steps, n), np.nan)
        self.det_arrival_s = np.full((steps, n), np.nan)
        self.stationary: list[str | None] = [None] * steps
        self.robot_detections = np.zeros(steps, dtype=int)  # by moving observers
        self.robot_detections_total = 0
        self.inter_agent_per_step = np.zeros((steps, 3), dtype=int)  # anchor, request, reply
        self.inter_agent_bytes = 0
        self.kinds: dict[str, int] = {}
        self.rejected = 0
        self.done_step = -1
        self._last_per_robot = np.full(n, -1)
        self._detections_seen: list[tuple[int, str, int]] = []  # (step, observer, detections of teammates)
        self._queued: list[QueuedSubscriber] = []

    def truncate(self) -> int:
        """Keep only the steps some estimate reached (an interrupted run): their count."""
        with self.lock:
            n = int(self._last_per_robot.max()) + 1
            for name in ("states", "truth", "est_arrival_s", "det_arrival_s", "robot_detections",
                         "inter_agent_per_step", "stationary"):
                setattr(self, name, getattr(self, name)[:n])
            self._detections_seen = [d for d in self._detections_seen if d[0] < n]
        return n

    def subscribe(self, session: Any, tap: bool) -> list[Any]:
        """Estimates and truth; with ``tap``, also the clock, every detection and
        inter-agent message (an independent count, and latency as an observer sees it).

        Without the tap, estimates and truth wait in Zenoh's queue until
        ``drain`` (the launcher's loop, every 50 ms): the launcher then does no
        Python work during the agents' bursts. The tap times arrivals, so it
        takes each message as it comes.
        """
        k = self.keys
        if not tap:
            self._queued = [QueuedSubscriber(session, k.all_robots(Leaf.ESTIMATE), self._on_estimate),
                            QueuedSubscriber(session, k.all_robots(Leaf.TRUTH), self._on_truth)]
            return list(self._queued)
        return [session.declare_subscriber(k.all_robots(Leaf.ESTIMATE), direct(self._on_estimate)),
                session.declare_subscriber(k.all_robots(Leaf.TRUTH), direct(self._on_truth)),
                session.declare_subscriber(k.clock, direct(self._on_clock)),
                session.declare_subscriber(k.all_robots(Leaf.SENSORS), direct(self._on_sensors)),
                session.declare_subscriber(k.all_belief_traffic, direct(self._on_inter_agent)),
                session.declare_subscriber(k.all_anchors, direct(self._on_inter_agent))]

    def drain(self) -> None:
        """Handle what the queued subscribers hold (none with the tap)."""
        for sub in self._queued:
            sub.drain()

    def _decode(self, sample: Any) -> Any:
        try:
            return self.keys.check_sender(str(sample.key_expr), decode(sample.payload.to_bytes()))
        except ProtocolError:
            with self.lock:
                self.rejected += 1
            return None

    def _in_range(self, step: int) -> bool:
        return 0 <= step < len(self.stationary)

    def _on_estimate(self, sample: Any) -> None:
        now = time.monotonic()
        m = self._decode(sample)
        if not isinstance(m, Estimate) or m.sender not in self.index or not self._in_range(m.step):
            return
        i = self.index[m.sender]
        with self.lock:
            self.states[m.step, i] = (m.x_m, m.y_m, m.yaw_rad, *cov3_of(m.cov))
            self.est_arrival_s[m.step, i] = now
            self._last_per_robot[i] = max(self._last_per_robot[i], m.step)

    def _on_truth(self, sample: Any) -> None:
        m = self._decode(sample)
        if isinstance(m, Truth) and m.sender in self.index and m.stamp_s > 0 and self._in_range(m.step):
            self.truth[m.step, self.index[m.sender]] = (m.x_m, m.y_m, m.yaw_rad)

    def _on_clock(self, sample: Any) -> None:
        m = self._decode(sample)
        if isinstance(m, Tick) and self._in_range(m.step):
            self.stationary[m.step] = m.stationary

    def _on_sensors(self, sample: Any) -> None:
        now = time.monotonic()
        m = self._decode(sample)
        if not isinstance(m, Sensors) or m.sender not in self.index or not self._in_range(m.step):
            return
        teammates = sum(1 for target, _, _ in m.detections if target in self.index)
        if not teammates:
            return
        i = self.index[m.sender]
        with self.lock:
            self.robot_detections_total += teammates
            self._detections_seen.append((m.step, m.sender, teammates))
            if np.isnan(self.det_arrival_s[m.step, i]):
                self.det_arrival_s[m.step, i] = now

    def _on_inter_agent(self, sample: Any) -> None:
        raw = sample.payload.to_bytes()
        m = self._decode(sample)
        if not isinstance(m, Anchor | BeliefRequest | Belief | Refusal) or not self._in_range(m.step):
            return
        col = 0 if isinstance(m, Anchor) else 1 if isinstance(m, BeliefRequest) else 2
        with self.lock:
            self.inter_agent_per_step[m.step, col] += 1
            self.inter_agent_bytes += len(raw)
            self.kinds[m.KIND] = self.kinds.get(m.KIND, 0) + 1

    def any_estimate(self) -> bool:
        self.drain()
        with self.lock:
            return bool((self._last_per_robot >= 0).any())

    def newest_step(self) -> int:
        """The newest step any agent has estimated (-1 before the first)."""
        self.drain()
        with self.lock:
            return int(self._last_per_robot.max()) if len(self._last_per_robot) else -1

    def progress_step(self, alive: set[str]) -> int:
        self.drain()
        with self.lock:
            idx = [self.index[r] for r in alive if r in self.index]
            return int(self._last_per_robot[idx].min()) if idx else -1

    def finalize(self, schedule: Schedule) -> None:
        """Counts that need the schedule (which robot stood still at each step).

        Without the tap no clock was seen: the stationary robots then come from
        the public schedule, which the agents follow too.
        """
        self.rejected += sum(q.errors for q in self._queued)
        self.stationary = [s if s is not None else schedule.stationary_at(k) for k, s in enumerate(self.stationary)]
        for step, observer, n in self._detections_seen:
            if self.stationary[step] != observer:
                self.robot_detections[step] += n

    def missing_of_survivors(self, dead: set[str]) -> dict[str, int]:
        """Estimates missing from agents that did not die: a run that lost them failed."""
        out = {}
        for r, i in self.index.items():
            n = int(np.isnan(self.states[:, i, 0]).sum())
            if n and r not in dead:
                out[r] = n
        return out


class EstimateLog:
    """Every estimate the launcher sees, per robot, in arrival order."""

    def __init__(self, keys: Keys, team: tuple[str, ...]) -> None:
        self.keys = keys
        self.team = set(team)
        self.lock = threading.Lock()
        self.rows: dict[str, list[tuple[int, float, float, float, float, tuple[float, ...]]]] = {r: [] for r in team}
        self.latest_stamp_s = -math.inf
        self.rejected = 0

    def subscribe(self, session: Any) -> Any:
        return session.declare_subscriber(self.keys.all_robots(Leaf.ESTIMATE), direct(self._on_sample))

    def _on_sample(self, sample: Any) -> None:
        try:
            msg = self.keys.check_sender(str(sample.key_expr), decode(sample.payload.to_bytes()))
        except ProtocolError:
            with self.lock:
                self.rejected += 1
            return
        if not isinstance(msg, Estimate) or msg.sender not in self.team:
            return
        with self.lock:
            self.rows[msg.sender].append((msg.step, msg.stamp_s, msg.x_m, msg.y_m, msg.yaw_rad, msg.cov))
            self.latest_stamp_s = max(self.latest_stamp_s, msg.stamp_s)


def write_estimates_csv(path: Path, rows: list[tuple]) -> None:
    """Every estimate of one robot as it came, with its step (the inputs it had taken), full precision."""
    with path.open("w") as f:
        f.write("step,stamp_s,x_m,y_m,yaw_rad,cxx,cxy,cxt,cyy,cyt,ctt\n")
        for step, stamp, x, y, yaw, c in rows:
            f.write(",".join([str(step)] + [repr(v) for v in (stamp, x, y, yaw, c[0], c[1], c[2], c[4], c[5], c[8])])
                    + "\n")
