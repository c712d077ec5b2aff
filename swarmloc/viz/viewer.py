"""``swarmloc viewer``: subscribes over Zenoh and logs to Rerun.

The only process that imports rerun. Zenoh callbacks decode and queue; one
thread logs. Every estimate is logged at its own step: the position as a
point, the heading as an arrow, the 95 % covariance ellipse at its true size
and the 3-sigma one magnified ten times, and the trace of the covariance;
truth, when it comes, gives the errors. Each robot has one colour, from its
id (``entities.robot_color``), in the world view and in every plot. The
lines between robots are the exchanges of the last two seconds of this
anchor period, one per pair, by outcome; the events (anchor changes, refusals, gating, agents lost and
back) go to a text log.

The Rerun CLI processes we start (the web viewer, ``rrd optimize``) read a
config of their own with usage analytics off (``web.rerun_env``); the SDK in
this process sends none. Servers bind 127.0.0.1 only.
"""

from __future__ import annotations

import json
import math
import os
from collections import deque
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from agent.histogram import MAX_S, LatencyHistogram
from agent.models import cov3_of, wrap_angle_rad
from agent.process import REJOIN_S
from protocol.keys import Keys, Leaf
from protocol.rejections import Rejections
from protocol.messages import (Anchor, Answer, Belief, BeliefRequest, Estimate, ProtocolError, Refusal, Seen, Tick,
                               Truth, decode)
from protocol.session import QueuedSubscriber, direct, wait_for_port
from swarmloc.eval.metrics import pose_nees
from swarmloc.viz import entities as ent
from swarmloc.viz.merge import Order, StampMerge

# chi-square(2) 95 %: the squared radius, in sigmas, of a 95 % position ellipse.
_CHI2_2DOF_95 = 5.991464547107979
_ELLIPSE_POINTS = 33
_LINGER_S = 1.0
# A simhub gone before the run's last step may be started again (swarm --restart):
# the viewer waits for it as long as an agent does (REJOIN_S).
# Each data queue holds this many samples before Zenoh waits for the viewer: minutes
# of a large team's traffic. The loop takes at most _DRAIN_BATCH of them at a time.
_DATA_QUEUE_CAPACITY = 1 << 18
_DRAIN_BATCH = 1024
_IDLE_S = 0.01
# More than this many steps behind the newest tick, the viewer draws ellipses only every few steps.
_BEHIND_STEPS = 20
_DRAW_EVERY_BEHIND = 10
# Markers are sized on the screen, not in metres, so that zoomed in they never hide an ellipse.
_ESTIMATE_RADIUS_UI = 4.0
_TRUTH_RADIUS_UI = 2.5
_LINE_UI = 1.0
_MAGNIFIED_ALPHA = 110
TEAM_MEAN_COLOR = (0, 0, 0)
WORLD_VIEW_NAME = (f"world: 95 % ellipses at true size, faint ones {ent.MAGNIFIED_SIGMA:g} sigma "
                   f"x{ent.MAGNIFICATION:g}; links of the step: green fused, light grey asked, "
                   "dark grey refused, lime gated")


def blueprint(team: list[str]) -> Any:
    """The default layout: the world view large, the plots beside it, the events below.

    The plots have no legend, which would cover their data at any size of
    team: each series is named after its robot (hover shows it) and drawn in
    the robot's colour, which the world view labels.
    """
    import rerun.blueprint as rrb

    def series(name: str, paths: list[str]) -> Any:
        return rrb.TimeSeriesView(origin="/", contents=["/" + p for p in paths], name=name,
                                  plot_legend=rrb.PlotLegend(visible=False))

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=ent.WORLD, name=WORLD_VIEW_NAME),
                rrb.TextLogView(origin=ent.EVENTS, name="events"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                series("position error [m] (black: team mean)", [ent.position_error(r) for r in team]
                       + [ent.TEAM_MEAN_ERROR]),
                series("yaw error [rad]", [ent.yaw_error(r) for r in team]),
                series("NEES (3 = consistent)", [ent.nees(r) for r in team]),
                series("trace of the covariance", [ent.trace_cov(r) for r in team]),
                series("inter-agent messages (count)", [ent.INTER_AGENT_MESSAGES]),
                series("belief replies [bytes]", [ent.INTER_AGENT_BYTES]),
            ),
            column_shares=[3, 2],
        ),
        # Time in seconds: a step's end in the simulator, the log's own stamps in a replay.
        rrb.TimePanel(timeline=ent.SIM_TIME, state="collapsed"),
        collapse_panels=True,
    )


def log_landmarks(rec: Any, landmarks: dict[str, tuple[float, float]]) -> None:
    import rerun as rr

    if landmarks:
        rec.log(ent.LANDMARKS, rr.Points2D(list(landmarks.values()), labels=list(landmarks), radii=[0.12],
                                           colors=[[120, 120, 120]]), static=True)


_UNIT_CIRCLE = None  # (cos t, sin t) at _ELLIPSE_POINTS angles, closed; made on first use


def ellipse_points(x_m: float, y_m: float, cxx: float, cxy: float, cyy: float,
                   radius_sigma: float = math.sqrt(_CHI2_2DOF_95)) -> Any:
    """The contour ``radius_sigma`` standard deviations out of a 2-D Gaussian (by
    default the 95 % one), as a closed polyline: an array of (x, y) rows."""
    import numpy as np

    global _UNIT_CIRCLE
    if _UNIT_CIRCLE is None:
        t = np.linspace(0.0, 2 * math.pi, _ELLIPSE_POINTS)
        _UNIT_CIRCLE = np.stack([np.cos(t), np.sin(t)], axis=1)
    tr = cxx + cyy
    det = cxx * cyy - cxy * cxy
    disc = math.sqrt(max(0.0, tr * tr / 4 - det))
    l1, l2 = max(0.0, tr / 2 + disc), max(0.0, tr / 2 - disc)
    angle = 0.5 * math.atan2(2 * cxy, cxx - cyy)
    a, b = radius_sigma * math.sqrt(l1), radius_sigma * math.sqrt(l2)
    ca, sa = math.cos(angle), math.sin(angle)
    # Rotate the axis-aligned ellipse (a cos t, b sin t) by the angle, about the centre.
    transform = np.array([[a * ca, a * sa], [-b * sa, b * ca]])
    return _UNIT_CIRCLE @ transform + (x_m, y_m)


class ColumnBatcher:
    """Rows of scalars and of single points, per entity, sent with send_columns.

    One `rr.log` per value costs tens of microseconds; a column of ten rows
    costs about as much as one. The viewer flushes every BATCH_STEPS steps,
    or once the oldest row has waited HOLD_S (a live view at the robots'
    pace would otherwise lag by ten steps), and at the end. ``hold`` times
    how long the oldest row of each flush waited.
    """

    BATCH_STEPS = 50
    HOLD_S = 0.1

    def __init__(self, rec: Any) -> None:
        self.rec = rec
        self.scalars: dict[str, list[tuple[int, float, float]]] = {}
        self.points: dict[str, list[tuple[int, float, float, float]]] = {}
        self.arrows: dict[str, list[tuple[int, float, float, float, float, float]]] = {}
        self.strips: dict[str, list[tuple[int, float, Any]]] = {}
        self.oldest_s: float | None = None  # when the oldest row not yet sent was added
        self.hold = LatencyHistogram()

    def _added(self) -> None:
        if self.oldest_s is None:
            self.oldest_s = time.monotonic()

    def scalar(self, path: str, step: int, stamp_s: float, value: float) -> None:
        self._added()
        self.scalars.setdefault(path, []).append((step, stamp_s, value))

    def point(self, path: str, step: int, stamp_s: float, x_m: float, y_m: float) -> None:
        self._added()
        self.points.setdefault(path, []).append((step, stamp_s, x_m, y_m))

    def arrow(self, path: str, step: int, stamp_s: float, x_m: float, y_m: float, yaw_rad: float,
              length_m: float = 0.3) -> None:
        self._added()
        self.arrows.setdefault(path, []).append(
            (step, stamp_s, x_m, y_m, length_m * math.cos(yaw_rad), length_m * math.sin(yaw_rad)))

    def strip(self, path: str, step: int, stamp_s: float, points: Any) -> None:
        """One line strip (an array of (x, y) rows) as the entity's value at this step."""
        self._added()
        self.strips.setdefault(path, []).append((step, stamp_s, points))

    def due(self, now_s: float) -> bool:
        """Whether the oldest row has waited HOLD_S."""
        return self.oldest_s is not None and now_s - self.oldest_s >= self.HOLD_S

    def flush(self, force: bool = False) -> None:
        import numpy as np
        import rerun as rr

        if self.oldest_s is None:
            return
        force = force or self.due(time.monotonic())
        waiting = sent = False

        for store, make in ((self.scalars, lambda r: rr.Scalars.columns(scalars=np.array([v for *_, v in r]))),
                            (self.points, lambda r: rr.Points2D.columns(positions=np.array([(x, y) for _, _, x, y in r]))),
                            (self.arrows, lambda r: rr.Arrows2D.columns(origins=np.array([a[2:4] for a in r]),
                                                                        vectors=np.array([a[4:6] for a in r]))),
                            (self.strips, lambda r: rr.LineStrips2D.columns(strips=[pts for _, _, pts in r]))):
            for path, rows in store.items():
                if rows and (force or len(rows) >= self.BATCH_STEPS):
                    indexes = [rr.TimeColumn(ent.STEP, sequence=[r[0] for r in rows]),
                               rr.TimeColumn(ent.SIM_TIME, duration=[r[1] for r in rows])]
                    self.rec.send_columns(path, indexes=indexes, columns=make(rows))
                    rows.clear()
                    sent = True
                waiting = waiting or bool(rows)
        now = time.monotonic()
        if sent:
            self.hold.add(now - self.oldest_s)
            self.oldest_s = now if waiting else None  # what is left waits from now on: a bound, not exact


class Viewer:
    def __init__(self, rec: Any, keys: Keys, log: TextIO, n_robots: int = 0) -> None:
        self.rec = rec
        self.keys = keys
        self.log = log
        self.n_robots = n_robots  # 0: unknown, no team mean
        self.last_xy: dict[str, tuple[float, float]] = {}
        self.errors_of: dict[float, list[float]] = {}  # stamp -> the team's position errors so far
        self.inter_agent_messages = 0
        self.inter_agent_bytes = 0
        self.trails: dict[tuple[str, str], deque] = {}  # (kind, robot) -> recent positions
        self.batch = ColumnBatcher(rec)
        self.styled: set[str] = set()  # robots whose static point styles are logged
        # The open step's exchanges: (observer, target) -> what came of the detection
        # (entities.LINK_KINDS); the step and its stamp.
        self.links: dict[tuple[str, str], str] = {}
        self.step_open: tuple[int, float] | None = None
        self.drawn_kinds: set[str] = set()
        self.stationary: str | None = None
        self.refusals: list[str] = []  # this step's, said in one line of the events log
        self.agents_lost: set[str] = set()
        # Lag: from the arrival of a step's tick to the logging of each of its estimates.
        self.arrivals_lock = threading.Lock()
        self.tick_arrived_s: dict[int, float] = {}
        self.newest_tick = -1
        self.steps_behind = 0  # newest tick arrived, less the step of the estimate last logged
        self.lag = LatencyHistogram()
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.truth: dict[tuple[int, str], Truth] = {}
        self.est: dict[tuple[int, str], Estimate] = {}
        self.logged_estimates = 0
        self.rejected = 0
        self.rejections = Rejections(lambda text: print(f"viewer: {text}", file=self.log, flush=True))
        self.simhub_seen = False
        self.simhub_gone_at: float | None = None

    def decoded(self, sample: Any) -> tuple[Order, tuple[Any, int]] | None:
        """A queued sample's message and size, with its place in the merge of the
        queues (a tick before the data of its stamp); None if refused (counted)."""
        raw = sample.payload.to_bytes()
        msg = self._checked(raw, str(sample.key_expr))
        if msg is None:
            return None
        return (msg.stamp_s, 0 if isinstance(msg, Tick) else 1), (msg, len(raw))

    def _checked(self, raw: bytes, key: str) -> Any | None:
        try:
            return self.keys.check_sender(key, decode(raw))
        except ProtocolError as exc:
            self.rejected += 1
            self.rejections.note(exc.kind, f"a message on {key}: {exc}", time.monotonic())
            return None

    def on_tick_arrival(self, sample: Any) -> None:
        """When each step's tick arrived (Zenoh's thread): where lags are measured from."""
        try:
            tick = decode(sample.payload.to_bytes())
        except ProtocolError:
            return  # refused, and counted, when the loop logs it
        if isinstance(tick, Tick):
            with self.arrivals_lock:
                self.tick_arrived_s[tick.step] = time.monotonic()
                self.newest_tick = max(self.newest_tick, tick.step)
                if len(self.tick_arrived_s) > 4096:
                    for k in sorted(self.tick_arrived_s)[:2048]:
                        del self.tick_arrived_s[k]

    def on_simhub(self, sample: Any) -> None:
        import zenoh

        self.q.put(("gone" if sample.kind == zenoh.SampleKind.DELETE else "up", b"", time.monotonic(), ""))

    def on_agent(self, sample: Any) -> None:
        import zenoh

        kind = "agent-lost" if sample.kind == zenoh.SampleKind.DELETE else "agent-up"
        self.q.put((kind, b"", time.monotonic(), str(sample.key_expr)))

    def event(self, text: str, level: str = "INFO") -> None:
        import rerun as rr

        self.rec.log(ent.EVENTS, rr.TextLog(text, level=level))

    def _on_agent_token(self, kind: str, key: str) -> None:
        try:
            robot = self.keys.robot_of(key)
        except ValueError:
            return
        if kind == "agent-lost":
            if self.simhub_gone_at is not None:
                return  # the run is over: agents leave
            self.agents_lost.add(robot)
            self.event(f"agent {robot} is gone", "WARN")
        elif robot in self.agents_lost:
            self.agents_lost.discard(robot)
            self.event(f"agent {robot} is back")

    def handle(self, kind: str, raw: bytes, key: str) -> None:
        if kind == "up":
            if self.simhub_gone_at is not None:
                self.event("the simhub is back", "WARN")
            self.simhub_seen = True
            self.simhub_gone_at = None
            return
        if kind == "gone":
            if self.simhub_seen:
                self.simhub_gone_at = time.monotonic()
            return
        if kind in ("agent-up", "agent-lost"):
            self._on_agent_token(kind, key)
            return
        msg = self._checked(raw, key)
        if msg is not None:
            self.handle_message((msg, len(raw)))

    def handle_message(self, item: tuple[Any, int]) -> None:
        """A message checked and decoded, with its size in bytes."""
        msg, n_bytes = item
        if isinstance(msg, Tick):
            self._on_tick(msg)
            return
        if isinstance(msg, Anchor | BeliefRequest | Belief | Refusal | Seen | Answer):
            self._log_traffic(msg, n_bytes)
            return
        # An estimate and the truth of one robot pair up by their stamp: the same
        # step in the simulator, the same grid stamp in a replayed log.
        if isinstance(msg, Estimate):
            self._advance(msg.step, msg.stamp_s)
            self._log_estimate(msg)
            with self.arrivals_lock:
                arrived = self.tick_arrived_s.get(msg.step)
                self.steps_behind = max(0, self.newest_tick - msg.step)
            if arrived is not None:
                self.lag.add(time.monotonic() - arrived)
            t = self.truth.pop((msg.stamp_s, msg.sender), None)
            if t is not None:
                self._log_errors(msg, t)
            else:
                self.est[(msg.stamp_s, msg.sender)] = msg
        elif isinstance(msg, Truth) and msg.stamp_s > 0:
            self._log_truth(msg)
            e = self.est.pop((msg.stamp_s, msg.sender), None)
            if e is not None:
                self._log_errors(e, msg)
            else:
                self.truth[(msg.stamp_s, msg.sender)] = msg
        # Keep only recent pairs: O(1) memory in the run's length.
        for store in (self.truth, self.est):
            if len(store) > 10_000:
                for key in sorted(store)[: len(store) - 5_000]:
                    del store[key]

    def _on_tick(self, msg: Tick) -> None:
        import rerun as rr

        self._advance(msg.step, msg.stamp_s)
        if msg.stationary != self.stationary:
            if self.stationary is not None:
                self.event(f"step {msg.step}: {msg.stationary} stands still (the anchor), {self.stationary} moves on")
            self.stationary = msg.stationary
        if msg.step % ColumnBatcher.BATCH_STEPS == 0:
            self.batch.flush()
        xy = self.last_xy.get(msg.stationary)
        if xy is not None:
            # A red disk under the robot, with no label of its own: the robot's
            # label names it, and a second one would be drawn over it.
            self.rec.log(ent.ANCHOR, rr.Points2D([xy], radii=[0.15], colors=[ent.ANCHOR_COLOR]))

    def _advance(self, step: int, stamp_s: float) -> None:
        """A tick or an estimate of ``step``: once the stamps move past a step (the
        queues are read in stamp order), that step is over, and it is drawn."""
        if self.step_open is not None and stamp_s <= self.step_open[1]:
            return
        if self.step_open is not None:
            self.end_step()
        self.step_open = (step, stamp_s)
        self._time(step, stamp_s)

    def end_step(self) -> None:
        """Draw what the open step's exchanges were, at its own time: the links, the
        refusals in one line of the events log, and the traffic counters."""
        if self.step_open is None:
            return
        step, stamp_s = self.step_open
        self._time(step, stamp_s)
        self._draw_links()
        if self.refusals:
            self.event(f"{len(self.refusals)} refused: {', '.join(self.refusals[:8])}"
                       + (" ..." if len(self.refusals) > 8 else ""), "DEBUG")
            self.refusals = []
        self.batch.scalar(ent.INTER_AGENT_MESSAGES, step, stamp_s, self.inter_agent_messages)
        self.batch.scalar(ent.INTER_AGENT_BYTES, step, stamp_s, self.inter_agent_bytes)

    def _note_link(self, pair: tuple[str, str], kind: str) -> None:
        """What came of the pair's detection in this step: an outcome wins over the asking
        (the queues may hand over a reply before its request)."""
        if kind != "detected" or pair not in self.links:
            self.links[pair] = kind

    def _draw_links(self) -> None:
        """The step's links, between the robots' newest estimates, one entity per kind."""
        import rerun as rr

        by_kind: dict[str, list[list[tuple[float, float]]]] = {}
        for (observer, target), kind in self.links.items():
            a, b = self.last_xy.get(observer), self.last_xy.get(target)
            if a is not None and b is not None:
                by_kind.setdefault(kind, []).append([a, b])
        self.links.clear()
        for kind, color in ent.LINK_KINDS.items():
            strips = by_kind.get(kind)
            if strips:
                self.rec.log(ent.links(kind), rr.LineStrips2D(strips, colors=[color],
                                                              radii=[rr.Radius.ui_points(1.5)]))
                self.drawn_kinds.add(kind)
            elif kind in self.drawn_kinds:
                self.rec.log(ent.links(kind), rr.Clear(recursive=False))
                self.drawn_kinds.discard(kind)

    def _time(self, step: int, stamp_s: float) -> None:
        self.rec.set_time(ent.STEP, sequence=step)
        self.rec.set_time(ent.SIM_TIME, duration=stamp_s)

    def _log_estimate(self, m: Estimate) -> None:
        c = m.cov
        self._style(m.sender)
        self.batch.point(ent.estimate(m.sender), m.step, m.stamp_s, m.x_m, m.y_m)
        self.batch.arrow(ent.estimate_heading(m.sender), m.step, m.stamp_s, m.x_m, m.y_m, m.yaw_rad)
        self.batch.scalar(ent.trace_cov(m.sender), m.step, m.stamp_s, c[0] + c[4] + c[8])
        self.last_xy[m.sender] = (m.x_m, m.y_m)
        # Behind the team, what is only drawn (ellipses, trails) is drawn every few steps; the data never skips.
        if self.steps_behind <= _BEHIND_STEPS or m.step % _DRAW_EVERY_BEHIND == 0:
            self.batch.strip(ent.estimate_ellipse(m.sender), m.step, m.stamp_s,
                             ellipse_points(m.x_m, m.y_m, c[0], c[1], c[4]))
            self.batch.strip(ent.estimate_ellipse_magnified(m.sender), m.step, m.stamp_s,
                             ellipse_points(m.x_m, m.y_m, c[0], c[1], c[4], ent.MAGNIFIED_SIGMA * ent.MAGNIFICATION))
        self._trail("estimate", m.sender, m.step, m.stamp_s, m.x_m, m.y_m)
        self.logged_estimates += 1

    def _log_traffic(self, m: Any, n_bytes: int) -> None:
        """Count the message, and note the exchange it belongs to: a request (or a
        Seen) is a detection asked about; its reply says what came of it."""
        if isinstance(m, BeliefRequest | Seen):
            self._note_link((m.sender, m.target), "detected")
            return
        # Each reply answers one request: count both (the request's size is about a fifth).
        self.inter_agent_messages += 1 if isinstance(m, Anchor) else 2
        if isinstance(m, Belief | Refusal):
            self.inter_agent_bytes += n_bytes
        pair = (m.target, m.sender) if not isinstance(m, Anchor) else None
        if isinstance(m, Belief):
            self._note_link(pair, "fused")
        elif isinstance(m, Refusal):
            self._note_link(pair, "refused")
            self.refusals.append(f"{m.sender} to {m.target} ({m.reason})")
        elif isinstance(m, Answer):
            self.inter_agent_bytes += n_bytes
            self._note_link(pair,
                            "gated" if m.outcome == "gated" else "fused" if m.corrects != "none" else "refused")
            if m.outcome == "gated":
                self.event(f"{m.sender} gated {m.target}'s measurement of it", "WARN")

    def _style(self, robot_id: str) -> None:
        """Labels, sizes and colours of a robot's points: static, logged once."""
        import rerun as rr

        if robot_id in self.styled:
            return
        self.styled.add(robot_id)
        rgb = ent.robot_color(robot_id)
        color = [rgb]
        line = [rr.Radius.ui_points(_LINE_UI)]
        self.rec.log(ent.estimate(robot_id), rr.Points2D.from_fields(
            labels=[robot_id], radii=[rr.Radius.ui_points(_ESTIMATE_RADIUS_UI)], colors=color), static=True)
        self.rec.log(ent.estimate_heading(robot_id), rr.Arrows2D.from_fields(colors=color, radii=line), static=True)
        self.rec.log(ent.estimate_ellipse(robot_id), rr.LineStrips2D.from_fields(colors=color, radii=line), static=True)
        self.rec.log(ent.estimate_ellipse_magnified(robot_id), rr.LineStrips2D.from_fields(
            colors=[(*rgb, _MAGNIFIED_ALPHA)], radii=line), static=True)
        self.rec.log(ent.truth(robot_id), rr.Points2D.from_fields(
            radii=[rr.Radius.ui_points(_TRUTH_RADIUS_UI)], colors=[[0, 0, 0]]), static=True)
        self.rec.log(ent.truth_heading(robot_id), rr.Arrows2D.from_fields(colors=[[0, 0, 0]], radii=line), static=True)
        for path in (ent.position_error(robot_id), ent.yaw_error(robot_id), ent.nees(robot_id), ent.trace_cov(robot_id)):
            self.rec.log(path, rr.SeriesLines(colors=color, names=[robot_id]), static=True)

    def _log_truth(self, t: Truth) -> None:
        self._style(t.sender)
        self.batch.point(ent.truth(t.sender), t.step, t.stamp_s, t.x_m, t.y_m)
        self.batch.arrow(ent.truth_heading(t.sender), t.step, t.stamp_s, t.x_m, t.y_m, t.yaw_rad, 0.2)
        self._trail("truth", t.sender, t.step, t.stamp_s, t.x_m, t.y_m)

    def _trail(self, kind: str, robot_id: str, step: int, stamp_s: float, x_m: float, y_m: float) -> None:
        """The last TRAIL_S seconds of a path, re-logged every few steps."""
        import rerun as rr

        import numpy as np

        trail = self.trails.setdefault((kind, robot_id), deque(maxlen=int(ent.TRAIL_S / 0.05)))
        trail.append((x_m, y_m))
        if step % ent.TRAIL_EVERY_STEPS == 0 and len(trail) > 1:
            path = ent.estimate_trail(robot_id) if kind == "estimate" else ent.truth_trail(robot_id)
            color = [[0, 0, 0]] if kind == "truth" else [ent.robot_color(robot_id)]
            self._time(step, stamp_s)
            self.rec.log(path, rr.LineStrips2D([np.array(trail)], colors=color, radii=[rr.Radius.ui_points(_LINE_UI)]))

    def _log_errors(self, e: Estimate, t: Truth) -> None:
        self.batch.scalar(ent.position_error(e.sender), e.step, e.stamp_s, math.hypot(t.x_m - e.x_m, t.y_m - e.y_m))
        yaw = wrap_angle_rad(t.yaw_rad - e.yaw_rad)
        self.batch.scalar(ent.yaw_error(e.sender), e.step, e.stamp_s, yaw)
        n = pose_nees(t.x_m - e.x_m, t.y_m - e.y_m, yaw, cov3_of(e.cov))
        if not math.isnan(n):
            self.batch.scalar(ent.nees(e.sender), e.step, e.stamp_s, n)
        errs = self.errors_of.setdefault(e.stamp_s, [])
        errs.append(math.hypot(t.x_m - e.x_m, t.y_m - e.y_m))
        if self.n_robots and len(errs) == self.n_robots:
            self.batch.scalar(ent.TEAM_MEAN_ERROR, e.step, e.stamp_s, sum(errs) / len(errs))
            del self.errors_of[e.stamp_s]
        if len(self.errors_of) > 1000:
            for k in sorted(self.errors_of)[:500]:
                del self.errors_of[k]


STATUS_EVERY_S = 1.0


def _write_status(path: Path, phase: str, logged_estimates: int, steps_behind: int, phase_limit_s: float = 0.0) -> None:
    """Where the viewer is, for the launcher: it waits while this changes (``phase_limit_s``:
    how long the phase may go without news)."""
    from agent.process import replace_file

    replace_file(path, json.dumps({"phase": phase, "logged_estimates": logged_estimates, "steps_behind": steps_behind,
                                   "phase_limit_s": phase_limit_s}) + "\n")


def _source(q: QueuedSubscriber, decoded: Any) -> Any:
    """``q``'s next sample that decodes, as an item of the merge; None when it is empty."""
    def take() -> Any:
        while (sample := q.take()) is not None:
            item = decoded(sample)
            if item is not None:
                return item
        return None
    return take


class NothingToLog(RuntimeError):
    """The viewer was given no sink that works: no file, and no live viewer answers."""


def no_viewer_at(url: str) -> str:
    """What to say when no Rerun viewer answers at ``url``."""
    return f"no Rerun viewer answers at {url} (start one with `rerun`)"


def rerun_viewer_answers(url: str) -> bool:
    """Whether something accepts TCP connections at a rerun+http://host:port/... URL."""
    import re

    m = re.match(r"rerun\+https?://([^:/]+):(\d+)", url)
    return bool(m) and wait_for_port(f"tcp/{m.group(1)}:{m.group(2)}", 1.0)


def run_viewer(session_opener: Any, keys: Keys, save: Path | None, recording_id: str,
               stop: threading.Event | None = None, log: TextIO = sys.stderr,
               exit_with_parent: bool = False, team: tuple[str, ...] = (),
               landmarks: dict[str, tuple[float, float]] | None = None,
               connect_url: str | None = None, report_path: Path | None = None,
               optimize: bool = True, status_path: Path | None = None,
               last_step: int | None = None) -> dict[str, Any]:
    """Log the team to Rerun until the simhub has gone (``last_step``: the run's
    last step, if known, before which a gone simhub may come back)."""
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
    import rerun as rr

    stop = stop or threading.Event()
    started = time.monotonic()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
    rec = rr.RecordingStream(ent.APPLICATION_ID, recording_id=recording_id)
    sinks = []
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    streaming = connect_url if connect_url is not None and rerun_viewer_answers(connect_url) else None
    if streaming is not None:
        sinks.append(rr.GrpcSink(streaming))  # a live viewer: native, or `rerun --serve-web`
    elif connect_url is not None:
        if save is None:
            raise NothingToLog(f"{no_viewer_at(connect_url)}, and there is no --save: nothing to log to")
        print(f"viewer: {no_viewer_at(connect_url)}; not streaming", file=log, flush=True)
    if not sinks:
        raise NothingToLog("the viewer needs --save or a live viewer that answers")
    rec.set_sinks(*sinks, default_blueprint=blueprint(list(team)))
    log_landmarks(rec, landmarks or {})
    rec.log(ent.TEAM_MEAN_ERROR, rr.SeriesLines(colors=[TEAM_MEAN_COLOR], names=["team mean"]), static=True)
    rec.log(ent.INTER_AGENT_MESSAGES, rr.SeriesLines(colors=[(90, 90, 90)], names=["messages"]), static=True)
    rec.log(ent.INTER_AGENT_BYTES, rr.SeriesLines(colors=[(90, 90, 90)], names=["bytes"]), static=True)
    viewer = Viewer(rec, keys, log, len(team))
    parent = os.getppid()
    with session_opener() as session:
        # The data waits in queues Zenoh keeps in Rust: a sample costs no Python on
        # arrival, so a viewer busy logging never holds back the links to the agents
        # (whose unsent messages would be lost as they exit). The clock also comes to
        # a callback, which notes when each step's tick arrived: the lag of an
        # estimate is from then until it is logged.
        queues = [QueuedSubscriber(session, key, capacity=_DATA_QUEUE_CAPACITY) for key in (
            keys.all_robots(Leaf.ESTIMATE), keys.all_robots(Leaf.TRUTH),
            # Requests are the detections asked about; replies what came of them.
            keys.all_robots(Leaf.BELIEF_REQUEST), keys.all_robots(Leaf.BELIEF_REPLY), keys.all_anchors,
            keys.clock)]
        # Read side by side, in the order of their stamps: a busy queue is not left behind.
        merged = StampMerge([_source(q, viewer.decoded) for q in queues])
        subs = [
            session.declare_subscriber(keys.clock, direct(viewer.on_tick_arrival)),
            session.liveliness().declare_subscriber(keys.alive_simhub, direct(viewer.on_simhub), history=True),
            session.liveliness().declare_subscriber(keys.all_alive_agents, direct(viewer.on_agent), history=True),
        ]
        token = session.liveliness().declare_token(keys.alive_observer("viewer"))
        print(f"viewer: up{f', recording to {save}' if save else ''}{f', streaming to {streaming}' if streaming else ''}",
              file=log, flush=True)
        behind_windows: list[int] = []  # the most steps behind in each 10 s of wall time, to see a trend
        window_end = time.monotonic() + 10.0
        next_status_s = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if status_path is not None and now >= next_status_s:
                next_status_s = now + STATUS_EVERY_S
                _write_status(status_path, "recording", viewer.logged_estimates, viewer.steps_behind)
            while True:  # presence news, few
                try:
                    kind, raw, _, key = viewer.q.get_nowait()
                except queue.Empty:
                    break
                viewer.handle(kind, raw, key)
            taken = merged.drain(viewer.handle_message, _DRAIN_BATCH)
            now = time.monotonic()
            if viewer.batch.due(now):
                viewer.batch.flush()
            if now > window_end or not behind_windows:
                behind_windows = (behind_windows + [0])[-64:]
                window_end = now + 10.0
            behind_windows[-1] = max(behind_windows[-1], viewer.steps_behind)
            if taken:
                continue
            if viewer.simhub_gone_at is not None:
                # Gone after the last step: the run is over. Before it: it may come back (a restart).
                over = last_step is None or viewer.newest_tick >= last_step
                if now - viewer.simhub_gone_at > (_LINGER_S if over else REJOIN_S):
                    break
            if exit_with_parent and os.getppid() != parent:
                break
            time.sleep(_IDLE_S)
        token.undeclare()
        for s in subs:
            s.undeclare()
        if not stop.is_set():  # what is left is logged first, unless we are told to stop
            merged.drain(viewer.handle_message)
        for q in queues:
            q.undeclare(drain=False)
        rejected_in_queues = merged.errors
        if rejected_in_queues:  # the viewer's own faults: said, not only counted
            print(f"viewer: warning: {rejected_in_queues} samples could not be logged: {merged.last_error}",
                  file=log, flush=True)
    viewer.end_step()  # the last step's links and counters
    viewer.batch.flush(force=True)
    rec.flush()
    rec.disconnect()
    optimized = None
    if save is not None and optimize:
        # Thousands of small chunks load slowly in a viewer: compacted, a few hundred.
        from swarmloc.viz.web import OPTIMIZE_TIMEOUT_S, ViewError, optimize_recording

        if status_path is not None:
            _write_status(status_path, "compacting", viewer.logged_estimates, 0, OPTIMIZE_TIMEOUT_S)
        try:
            optimized = optimize_recording(save)
        except ViewError as exc:
            print(f"viewer: warning: {exc}", file=log, flush=True)
    times = os.times()
    report = {"logged_estimates": viewer.logged_estimates, "rejected": viewer.rejected + rejected_in_queues,
              "lag_ms": viewer.lag.summary_ms(), "hold_ms": viewer.batch.hold.summary_ms(),
              "max_steps_behind": max(behind_windows, default=0), "max_steps_behind_per_10s": behind_windows,
              "cpu_s": times.user + times.system, "wall_s": time.monotonic() - started,
              "recording_bytes": {"written": optimized[0], "optimized": optimized[1]} if optimized else None}
    lag = (f"lag p99 {_ms(report['lag_ms']['p99'])} (arrival to logged) + {_ms(report['hold_ms']['p99'])} (logged "
           f"to sent), at most {report['max_steps_behind']} steps behind" if report["lag_ms"]["n"] else
           "no lag measured (it is measured from the simulated world's clock ticks, which this run has not)")
    print(f"viewer: done, {viewer.logged_estimates} estimates logged, {viewer.rejected} rejected, {lag}", file=log,
          flush=True)
    if report_path is not None:
        report_path.write_text(json.dumps(report, indent=2) + "\n")
    return report


def _ms(value: float | None) -> str:
    """A percentile of ``agent.histogram.LatencyHistogram.summary_ms``, for a person: None is beyond its range."""
    return f"over {MAX_S * 1e3:g} ms" if value is None else f"{value} ms"


def run_viewer_process(session_opener: Any, keys: Keys, save: Path | None, recording_id: str, serve: bool,
                       connect_url: str | None, exit_with_parent: bool, team: tuple[str, ...],
                       landmarks: dict[str, tuple[float, float]], report_path: Path | None,
                       log: TextIO = sys.stderr, serve_info: Path | None = None,
                       optimize: bool = True, status_path: Path | None = None,
                       serve_ports: tuple[int, int] | None = None, allow_remote: bool = False,
                       last_step: int | None = None) -> dict[str, Any]:
    """``swarmloc viewer``: ``run_viewer`` until SIGTERM or SIGINT, with a web
    viewer of its own on 127.0.0.1 if ``serve`` (stopped on the way out)."""
    from swarmloc.viz.web import serve_live, stop

    # Handlers first: a signal during start-up must still stop the web viewer we start.
    stop_event = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop_event.set())
    server = None
    if serve:
        server, url, connect_url = serve_live(serve_ports, allow_remote)
        where = "every interface (--allow-remote)" if allow_remote else "127.0.0.1 only"
        print(f"viewer: live web viewer on {where}: open {url}", file=log, flush=True)
        if serve_info is not None:  # before our token: whoever sees it finds the file
            serve_info.write_text(json.dumps({"url": url, "pid": server.pid}) + "\n")
    try:
        return run_viewer(session_opener, keys, save, recording_id, stop=stop_event, log=log,
                          exit_with_parent=exit_with_parent, team=team, landmarks=landmarks,
                          connect_url=connect_url, report_path=report_path, optimize=optimize,
                          status_path=status_path, last_step=last_step)
    finally:
        if server is not None:
            stop(server)
