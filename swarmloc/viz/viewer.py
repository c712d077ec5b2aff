"""``swarmloc viewer``: subscribes over Zenoh and logs to Rerun.

The only process that imports rerun. Zenoh callbacks decode and queue; one
thread logs. Every estimate is logged at its own step: the position as a
point, the heading as an arrow, the 95 % covariance ellipse, and the trace
of the covariance; truth, when it comes, gives the errors.

Rerun's usage analytics are switched off by the project's set-up (and by
CI=true); servers bind 127.0.0.1 only.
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

from agent.histogram import LatencyHistogram
from agent.models import cov3_of, wrap_angle_rad
from protocol.keys import Keys, Leaf
from protocol.rejections import Rejections
from protocol.messages import Anchor, Belief, BeliefRequest, Estimate, ProtocolError, Refusal, Tick, Truth, decode
from protocol.session import direct, wait_for_port
from swarmloc.eval.metrics import pose_nees
from swarmloc.viz import entities as ent

# Robots' colours: blues, purples and oranges, far from the anchor's red and the links' green.
ROBOT_COLORS = ([40, 90, 200], [140, 70, 190], [230, 140, 20], [20, 150, 190], [110, 110, 230], [190, 90, 150])

# chi-square(2) 95 %: the radius scale of a 95 % position ellipse.
_CHI2_2DOF_95 = 5.991464547107979
_ELLIPSE_POINTS = 33
_LINGER_S = 1.0


def blueprint(team: list[str]) -> Any:
    """The default layout: the world view large, the error plots beside it."""
    import rerun.blueprint as rrb

    def series(name: str, paths: list[str]) -> Any:
        return rrb.TimeSeriesView(origin="/", contents=["/" + p for p in paths], name=name)

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin=ent.WORLD, name="world"),
            rrb.Vertical(
                series("position error [m]", [ent.position_error(r) for r in team] + [ent.TEAM_MEAN_ERROR]),
                series("yaw error [rad]", [ent.yaw_error(r) for r in team]),
                series("NEES (3 = consistent)", [ent.nees(r) for r in team]),
                series("trace of the covariance", [ent.trace_cov(r) for r in team]),
                series("inter-agent traffic", [ent.INTER_AGENT_MESSAGES, ent.INTER_AGENT_BYTES]),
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


def ellipse_points(x_m: float, y_m: float, cxx: float, cxy: float, cyy: float) -> list[tuple[float, float]]:
    """The 95 % ellipse of a 2-D Gaussian, as a closed polyline."""
    tr = cxx + cyy
    det = cxx * cyy - cxy * cxy
    disc = math.sqrt(max(0.0, tr * tr / 4 - det))
    l1, l2 = max(0.0, tr / 2 + disc), max(0.0, tr / 2 - disc)
    angle = 0.5 * math.atan2(2 * cxy, cxx - cyy)
    a, b = math.sqrt(_CHI2_2DOF_95 * l1), math.sqrt(_CHI2_2DOF_95 * l2)
    ca, sa = math.cos(angle), math.sin(angle)
    pts = []
    for k in range(_ELLIPSE_POINTS):
        t = 2 * math.pi * k / (_ELLIPSE_POINTS - 1)
        u, v = a * math.cos(t), b * math.sin(t)
        pts.append((x_m + ca * u - sa * v, y_m + sa * u + ca * v))
    return pts


class ColumnBatcher:
    """Rows of scalars and of single points, per entity, sent with send_columns.

    One `rr.log` per value costs tens of microseconds; a column of ten rows
    costs about as much as one. The viewer flushes every BATCH_STEPS steps,
    and at the end.
    """

    BATCH_STEPS = 10

    def __init__(self, rec: Any) -> None:
        self.rec = rec
        self.scalars: dict[str, list[tuple[int, float, float]]] = {}
        self.points: dict[str, list[tuple[int, float, float, float]]] = {}
        self.arrows: dict[str, list[tuple[int, float, float, float, float, float]]] = {}

    def scalar(self, path: str, step: int, stamp_s: float, value: float) -> None:
        self.scalars.setdefault(path, []).append((step, stamp_s, value))

    def point(self, path: str, step: int, stamp_s: float, x_m: float, y_m: float) -> None:
        self.points.setdefault(path, []).append((step, stamp_s, x_m, y_m))

    def arrow(self, path: str, step: int, stamp_s: float, x_m: float, y_m: float, yaw_rad: float,
              length_m: float = 0.3) -> None:
        self.arrows.setdefault(path, []).append(
            (step, stamp_s, x_m, y_m, length_m * math.cos(yaw_rad), length_m * math.sin(yaw_rad)))

    def flush(self, force: bool = False) -> None:
        import numpy as np
        import rerun as rr

        for store, make in ((self.scalars, lambda r: rr.Scalars.columns(scalars=np.array([v for *_, v in r]))),
                            (self.points, lambda r: rr.Points2D.columns(positions=np.array([(x, y) for _, _, x, y in r]))),
                            (self.arrows, lambda r: rr.Arrows2D.columns(origins=np.array([a[2:4] for a in r]),
                                                                        vectors=np.array([a[4:6] for a in r])))):
            for path, rows in store.items():
                if rows and (force or len(rows) >= self.BATCH_STEPS):
                    indexes = [rr.TimeColumn(ent.STEP, sequence=[r[0] for r in rows]),
                               rr.TimeColumn(ent.SIM_TIME, duration=[r[1] for r in rows])]
                    self.rec.send_columns(path, indexes=indexes, columns=make(rows))
                    rows.clear()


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
        self.color_of: dict[str, list[int]] = {}
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.truth: dict[tuple[int, str], Truth] = {}
        self.est: dict[tuple[int, str], Estimate] = {}
        self.logged_estimates = 0
        self.rejected = 0
        self.rejections = Rejections(lambda text: print(f"viewer: {text}", file=self.log, flush=True))
        self.simhub_seen = False
        self.simhub_gone_at: float | None = None

    def on_sample(self, sample: Any) -> None:
        self.q.put(("msg", sample.payload.to_bytes(), time.monotonic(), str(sample.key_expr)))

    def on_simhub(self, sample: Any) -> None:
        import zenoh

        self.q.put(("gone" if sample.kind == zenoh.SampleKind.DELETE else "up", b"", time.monotonic(), ""))

    def handle(self, kind: str, raw: bytes, key: str) -> None:
        if kind == "up":
            self.simhub_seen = True
            return
        if kind == "gone":
            if self.simhub_seen:
                self.simhub_gone_at = time.monotonic()
            return
        try:
            msg = self.keys.check_sender(key, decode(raw))
        except ProtocolError as exc:
            self.rejected += 1
            self.rejections.note(exc.kind, f"a message on {key}: {exc}", time.monotonic())
            return
        if isinstance(msg, Tick):
            import rerun as rr

            # The traffic counters, once per step.
            self._time(msg.step, msg.stamp_s)
            self.batch.scalar(ent.INTER_AGENT_MESSAGES, msg.step, msg.stamp_s, self.inter_agent_messages)
            self.batch.scalar(ent.INTER_AGENT_BYTES, msg.step, msg.stamp_s, self.inter_agent_bytes)
            if msg.step % ColumnBatcher.BATCH_STEPS == 0:
                self.batch.flush()
            xy = self.last_xy.get(msg.stationary)
            if xy is not None:
                # A red disk under the robot, with no label of its own: the robot's
                # label names it, and a second one would be drawn over it.
                self.rec.log(ent.ANCHOR, rr.Points2D([xy], radii=[0.15], colors=[[230, 60, 60]]))
            return
        if isinstance(msg, Anchor | BeliefRequest | Belief | Refusal):
            self._log_traffic(msg, len(raw))
            return
        # An estimate and the truth of one robot pair up by their stamp: the same
        # step in the simulator, the same grid stamp in a replayed log.
        if isinstance(msg, Estimate):
            self._log_estimate(msg)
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

    def _time(self, step: int, stamp_s: float) -> None:
        self.rec.set_time(ent.STEP, sequence=step)
        self.rec.set_time(ent.SIM_TIME, duration=stamp_s)

    def _log_estimate(self, m: Estimate) -> None:
        import rerun as rr

        self._time(m.step, m.stamp_s)
        c = m.cov
        self._style(m.sender)
        self.batch.point(ent.estimate(m.sender), m.step, m.stamp_s, m.x_m, m.y_m)
        self.batch.arrow(ent.estimate_heading(m.sender), m.step, m.stamp_s, m.x_m, m.y_m, m.yaw_rad)
        self.rec.log(ent.estimate_ellipse(m.sender), rr.LineStrips2D([ellipse_points(m.x_m, m.y_m, c[0], c[1], c[4])],
                                                                  colors=[self.color_of[m.sender]]))
        self.batch.scalar(ent.trace_cov(m.sender), m.step, m.stamp_s, c[0] + c[4] + c[8])
        self.last_xy[m.sender] = (m.x_m, m.y_m)
        self._trail("estimate", m.sender, m.step, m.x_m, m.y_m)
        self.logged_estimates += 1

    def _log_traffic(self, m: Any, n_bytes: int) -> None:
        import rerun as rr

        # Each reply answers one request: count both (the request's size is about a fifth).
        self.inter_agent_messages += 1 if isinstance(m, Anchor) else 2
        self.inter_agent_bytes += n_bytes
        if isinstance(m, Belief):
            self._time(m.step, m.stamp_s)
            # A granted belief: draw the partner -> observer link at the observer's last position.
            to = self.last_xy.get(m.target)
            if to is not None:
                self.rec.log(ent.fused_link(m.target), rr.LineStrips2D([[(m.x_m, m.y_m), to]], colors=[[60, 160, 60]]))

    def _style(self, robot_id: str) -> None:
        """Labels, sizes and colours of a robot's points: static, logged once."""
        import rerun as rr

        if robot_id in self.styled:
            return
        self.styled.add(robot_id)
        color = [ROBOT_COLORS[len(self.styled) % len(ROBOT_COLORS)]]
        self.color_of[robot_id] = color[0]
        self.rec.log(ent.estimate(robot_id), rr.Points2D.from_fields(labels=[robot_id], radii=[0.05], colors=color),
                     static=True)
        self.rec.log(ent.estimate_heading(robot_id), rr.Arrows2D.from_fields(colors=color), static=True)
        self.rec.log(ent.truth(robot_id), rr.Points2D.from_fields(radii=[0.03], colors=[[0, 0, 0]]), static=True)
        self.rec.log(ent.truth_heading(robot_id), rr.Arrows2D.from_fields(colors=[[0, 0, 0]]), static=True)

    def _log_truth(self, t: Truth) -> None:
        import rerun as rr

        self._time(t.step, t.stamp_s)
        self._style(t.sender)
        self.batch.point(ent.truth(t.sender), t.step, t.stamp_s, t.x_m, t.y_m)
        self.batch.arrow(ent.truth_heading(t.sender), t.step, t.stamp_s, t.x_m, t.y_m, t.yaw_rad, 0.2)
        self._trail("truth", t.sender, t.step, t.x_m, t.y_m)

    def _trail(self, kind: str, robot_id: str, step: int, x_m: float, y_m: float) -> None:
        """The last TRAIL_S seconds of a path, re-logged every few steps."""
        import rerun as rr

        trail = self.trails.setdefault((kind, robot_id), deque(maxlen=int(ent.TRAIL_S / 0.05)))
        trail.append((x_m, y_m))
        if step % ent.TRAIL_EVERY_STEPS == 0 and len(trail) > 1:
            path = ent.estimate_trail(robot_id) if kind == "estimate" else ent.truth_trail(robot_id)
            color = [[0, 0, 0]] if kind == "truth" else [self.color_of.get(robot_id, ROBOT_COLORS[0])]
            self.rec.log(path, rr.LineStrips2D([list(trail)], colors=color, radii=[0.01 if kind == "truth" else 0.015]))

    def _log_errors(self, e: Estimate, t: Truth) -> None:
        import rerun as rr

        self._time(e.step, e.stamp_s)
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


def _reachable(url: str) -> bool:
    """Whether something accepts TCP connections at a rerun+http://host:port/... URL."""
    import re

    m = re.match(r"rerun\+https?://([^:/]+):(\d+)", url)
    return bool(m) and wait_for_port(f"tcp/{m.group(1)}:{m.group(2)}", 1.0)


def run_viewer(session_opener: Any, keys: Keys, save: Path | None, recording_id: str,
               stop: threading.Event | None = None, log: TextIO = sys.stderr,
               exit_with_parent: bool = False, team: tuple[str, ...] = (),
               landmarks: dict[str, tuple[float, float]] | None = None,
               connect_url: str | None = None, report_path: Path | None = None) -> dict[str, Any]:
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
    if connect_url is not None:
        if _reachable(connect_url):
            sinks.append(rr.GrpcSink(connect_url))  # a live viewer: native, or `rerun --serve-web`
        else:
            print(f"viewer: no Rerun viewer answers at {connect_url} (start one with `rerun`); not streaming",
                  file=log, flush=True)
    if not sinks:
        raise ValueError("the viewer needs --save or --connect")
    rec.set_sinks(*sinks, default_blueprint=blueprint(list(team)))
    log_landmarks(rec, landmarks or {})
    viewer = Viewer(rec, keys, log, len(team))
    parent = os.getppid()
    with session_opener() as session:
        subs = [
            session.declare_subscriber(keys.all_robots(Leaf.ESTIMATE), direct(viewer.on_sample)),
            session.declare_subscriber(keys.all_robots(Leaf.TRUTH), direct(viewer.on_sample)),
            session.declare_subscriber(keys.clock, direct(viewer.on_sample)),
            # Replies only (one per request): half the traffic, and the granted beliefs are among them.
            session.declare_subscriber(keys.all_robots(Leaf.BELIEF_REPLY), direct(viewer.on_sample)),
            session.declare_subscriber(keys.all_anchors, direct(viewer.on_sample)),
            session.liveliness().declare_subscriber(keys.alive_simhub, direct(viewer.on_simhub), history=True),
        ]
        token = session.liveliness().declare_token(keys.alive_observer("viewer"))
        print(f"viewer: up{f', recording to {save}' if save else ''}{f', streaming to {connect_url}' if connect_url else ''}",
              file=log, flush=True)
        lag = LatencyHistogram()
        max_backlog = 0
        backlog_windows: list[int] = []  # the largest backlog of each 10 s of wall time, to see a trend
        window_end = time.monotonic() + 10.0
        while not stop.is_set():
            try:
                kind, raw, arrived, key = viewer.q.get(timeout=0.2)
            except queue.Empty:
                if viewer.simhub_gone_at is not None and time.monotonic() - viewer.simhub_gone_at > _LINGER_S:
                    break
                if exit_with_parent and os.getppid() != parent:
                    break
                continue
            viewer.handle(kind, raw, key)
            now = time.monotonic()
            lag.add(now - arrived)  # from arrival to logged: the viewer's lag
            backlog = viewer.q.qsize()
            max_backlog = max(max_backlog, backlog)
            if now > window_end:
                backlog_windows.append(0)
                window_end = now + 10.0
            if not backlog_windows:
                backlog_windows.append(0)
            backlog_windows[-1] = max(backlog_windows[-1], backlog)
            if len(backlog_windows) > 64:
                backlog_windows = backlog_windows[-64:]
        token.undeclare()
        for s in subs:
            s.undeclare()
    viewer.batch.flush(force=True)
    rec.flush()
    rec.disconnect()
    times = os.times()
    report = {"logged_estimates": viewer.logged_estimates, "rejected": viewer.rejected,
              "lag_ms": lag.summary_ms(), "max_backlog": max_backlog, "max_backlog_per_10s": backlog_windows,
              "cpu_s": times.user + times.system, "wall_s": time.monotonic() - started}
    print(f"viewer: done, {viewer.logged_estimates} estimates logged, {viewer.rejected} rejected, "
          f"lag p99 {report['lag_ms']['p99']} ms, max backlog {max_backlog}", file=log, flush=True)
    if report_path is not None:
        report_path.write_text(json.dumps(report, indent=2) + "\n")
    return report


def run_viewer_process(session_opener: Any, keys: Keys, save: Path | None, recording_id: str, serve: bool,
                       connect_url: str | None, exit_with_parent: bool, team: tuple[str, ...],
                       landmarks: dict[str, tuple[float, float]], report_path: Path | None,
                       log: TextIO = sys.stderr, serve_info: Path | None = None) -> dict[str, Any]:
    """``swarmloc viewer``: ``run_viewer`` until SIGTERM or SIGINT, with a web
    viewer of its own on 127.0.0.1 if ``serve`` (stopped on the way out)."""
    from swarmloc.viz.web import serve_live, stop

    # Handlers first: a signal during start-up must still stop the web viewer we start.
    stop_event = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop_event.set())
    server = None
    if serve:
        server, url, connect_url = serve_live()
        print(f"viewer: live web viewer on 127.0.0.1 only: open {url}", file=log, flush=True)
        if serve_info is not None:  # before our token: whoever sees it finds the file
            serve_info.write_text(json.dumps({"url": url, "pid": server.pid}) + "\n")
    try:
        return run_viewer(session_opener, keys, save, recording_id, stop=stop_event, log=log,
                          exit_with_parent=exit_with_parent, team=team, landmarks=landmarks,
                          connect_url=connect_url, report_path=report_path)
    finally:
        if server is not None:
            stop(server)
