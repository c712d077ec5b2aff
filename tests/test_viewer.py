"""The viewer's Rerun recording, read back with rerun.chunk.RrdReader."""

from __future__ import annotations

import csv
import json
from collections import defaultdict

import numpy as np
import pytest

from swarmloc.viz import entities as ent
from swarmloc.viz.viewer import ellipse_points

STEPS, ROBOTS = 300, 5


def _column(rb, name):
    return rb.column(rb.schema.get_field_index(name)).to_pylist()


def test_recording_equals_the_estimates_csv(runs, tmp_path):
    import rerun.chunk as rc

    out = tmp_path / "run"
    r = runs.run(out, "--robots", str(ROBOTS), "--steps", str(STEPS), "--seed", "3", "--p", "0.5", "--rerun", "save")
    assert r.returncode == 0, r.stderr
    reader = rc.RrdReader(out / "recording.rrd")
    (entry,) = reader.recordings()
    assert entry.application_id == ent.APPLICATION_ID
    positions: dict[str, dict[int, list[float]]] = defaultdict(dict)
    traces: dict[str, dict[int, float]] = defaultdict(dict)
    paths = set()
    for chunk in reader.stream():
        if chunk.is_static or chunk.num_rows == 0:
            continue
        path = chunk.entity_path
        paths.add(path)
        rb = chunk.to_record_batch()
        steps = _column(rb, ent.STEP)
        if path.endswith("/estimate") and "Points2D:positions" in rb.schema.names:
            robot = path.split("/")[3]
            for k, pts in zip(steps, _column(rb, "Points2D:positions")):
                assert k not in positions[robot], "an estimate logged twice"
                positions[robot][k] = pts[0]
        elif path.endswith("/trace_cov"):
            robot = path.split("/")[2]
            for k, v in zip(steps, _column(rb, "Scalars:scalars")):
                traces[robot][k] = v[0]
    team = [f"r{i + 1}" for i in range(ROBOTS)]
    expected_paths = {"/" + p(r) for r in team for p in (ent.estimate, ent.estimate_heading, ent.estimate_ellipse,
                                                          ent.truth, ent.trace_cov, ent.position_error, ent.yaw_error)}
    assert expected_paths <= paths
    rows = list(csv.DictReader((out / "estimates" / "de-ekf.csv").open()))
    assert len(rows) == STEPS * ROBOTS
    for row in rows:
        k, robot = int(row["step"]), row["robot"]
        x, y = positions[robot][k]
        # Rerun stores positions as float32.
        assert x == pytest.approx(float(row["x_m"]), rel=1e-6, abs=1e-6)
        assert y == pytest.approx(float(row["y_m"]), rel=1e-6, abs=1e-6)
        assert traces[robot][k] == pytest.approx(float(row["cov_xx"]) + float(row["cov_yy"]) + float(row["cov_tt"]), rel=1e-12)
    assert all(len(positions[r]) == STEPS for r in team)


def _estimate_steps(rrd) -> dict[str, set[int]]:
    """The steps at which each robot's estimated position is in a recording."""
    import rerun.chunk as rc

    steps: dict[str, set[int]] = defaultdict(set)
    for chunk in rc.RrdReader(rrd).stream():
        if chunk.is_static or chunk.num_rows == 0 or not chunk.entity_path.endswith("/estimate"):
            continue
        rb = chunk.to_record_batch()
        if "Points2D:positions" in rb.schema.names:
            steps[chunk.entity_path.split("/")[3]].update(_column(rb, ent.STEP))
    return steps


def test_at_20_robots_in_lockstep_the_viewer_fails_no_run_and_records_every_estimate(large_recording):
    """The viewer may fall behind a lockstep team of 20 (it draws on a share of
    two cores); the launcher waits for it while it gets on, so the run exits 0,
    and the recording holds every estimate of every step."""
    out, done = large_recording
    assert done.returncode == 0, done.stderr
    report = json.loads((out / "viewer.json").read_text())
    print(f"viewer at N = 20, lockstep: at most {report['max_steps_behind']} steps behind, "
          f"CPU {report['cpu_s']:.0f} s in {report['wall_s']:.0f} s")
    steps = _estimate_steps(out / "recording.rrd")
    assert sorted(steps) == sorted(f"r{i}" for i in range(1, 21))
    assert all(steps[r] == set(range(1500)) for r in steps), {r: 1500 - len(v) for r, v in steps.items()}
    assert report["logged_estimates"] == 20 * 1500
    # The viewer was far behind, yet the links drawn by the last ticks are of their own steps.
    assert _link_steps(out / "recording.rrd", ent.links("fused")) & set(range(1400, 1500))


def _link_steps(rrd, path: str) -> set[int]:
    """The steps at which lines are logged at ``path`` in a recording."""
    import rerun.chunk as rc

    steps: set[int] = set()
    for chunk in rc.RrdReader(rrd).stream():
        if chunk.is_static or chunk.num_rows == 0 or chunk.entity_path != "/" + path:
            continue
        rb = chunk.to_record_batch()
        if "LineStrips2D:strips" in rb.schema.names:
            steps.update(k for k, v in zip(_column(rb, ent.STEP), _column(rb, "LineStrips2D:strips")) if v)
    return steps


def test_ellipse_is_the_95_percent_contour():
    pts = np.array(ellipse_points(1.0, 2.0, 4.0, 0.0, 1.0))
    d = pts - [1.0, 2.0]
    # On the contour, the Mahalanobis distance squared is the chi-square(2) 95 % value.
    m2 = d[:, 0] ** 2 / 4.0 + d[:, 1] ** 2 / 1.0
    assert np.allclose(m2, 5.991464547107979)
    assert np.allclose(pts[0], pts[-1])


def test_live_serve_is_loopback_only_and_leaves_nothing_behind(runs, tmp_path):
    import json
    import socket
    from urllib.parse import urlparse

    out = tmp_path / "run"
    r = runs.run(out, "--robots", "3", "--steps", "200", "--seed", "1", "--p", "0.5", "--rerun", "serve")
    assert r.returncode == 0, r.stderr
    url = json.loads((out / "run.json").read_text())["rerun_web_viewer"]
    assert url.startswith("http://127.0.0.1:") and "live web viewer on 127.0.0.1 only" in r.stderr
    assert (out / "recording.rrd").stat().st_size > 0
    # The server is gone with the run.
    port = urlparse(url).port
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_connect_without_a_native_viewer_still_records(runs, tmp_path):
    out = tmp_path / "run"
    r = runs.run(out, "--robots", "3", "--steps", "100", "--seed", "1", "--p", "0.5", "--rerun", "connect")
    assert r.returncode == 0, r.stderr
    assert "swarm: no Rerun viewer answers at rerun+http://127.0.0.1:9876/proxy" in r.stderr  # said on the console
    log = (out / "logs" / "viewer.log").read_text()
    assert "no Rerun viewer answers" in log and "streaming to" not in log
    assert (out / "recording.rrd").stat().st_size > 0


def test_a_viewer_with_nothing_to_log_to_says_so_in_one_line():
    import subprocess

    from tests.conftest import SWARMLOC

    r = subprocess.run([*SWARMLOC, "viewer", "--rerun-connect", "rerun+http://127.0.0.1:9/proxy"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1
    assert r.stderr.splitlines() == ["swarmloc viewer: error: no Rerun viewer answers at rerun+http://127.0.0.1:9/proxy "
                                     "(start one with `rerun`), and there is no --save: nothing to log to"]


def test_a_viewer_whose_web_port_is_taken_says_which_in_one_line(tmp_path):
    """It printed the URL of the other process's server, then failed on a port that was free."""
    import socket
    import subprocess

    from tests.conftest import SWARMLOC

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        r = subprocess.run([*SWARMLOC, "viewer", "--serve", "--serve-ports", f"{port},{port + 1}", "--robot-ids",
                            "r1,r2", "--save", str(tmp_path / "x.rrd")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr.splitlines() == [f"swarmloc viewer: error: port {port} on 127.0.0.1 is in use by another process: "
                                     "pick another"]


def test_agents_never_import_rerun():
    import subprocess
    import sys

    code = ("import sys, agent.process, agent.node, simhub.process, swarmloc.cli; "
            "sys.exit(1 if 'rerun' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_viewer_serve_prints_a_loopback_url_and_cleans_up():
    import os
    import signal
    import socket
    import subprocess
    import time
    from urllib.parse import urlparse

    from tests.conftest import SWARMLOC

    import queue
    import threading

    p = subprocess.Popen([*SWARMLOC, "viewer", "--serve", "--team", "lonely"], stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in p.stderr], daemon=True).start()
    try:
        line = ""
        deadline = time.monotonic() + 30
        while "open http" not in line:
            assert time.monotonic() < deadline, "the viewer never printed its URL"
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                continue
        url = line.split("open ", 1)[1].strip()
        host, port = urlparse(url).hostname, urlparse(url).port
        assert host == "127.0.0.1"
        with socket.socket() as s:
            assert s.connect_ex((host, port)) == 0
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0
        with socket.socket() as s:
            assert s.connect_ex((host, port)) != 0
    finally:
        if p.poll() is None:  # SIGTERM first: the viewer then stops its web server's group too
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def test_the_magnified_ellipse_is_the_3_sigma_contour_ten_times_over():
    pts = np.array(ellipse_points(1.0, 2.0, 4.0, 1.0, 2.0, ent.MAGNIFIED_SIGMA * ent.MAGNIFICATION))
    d = pts - [1.0, 2.0]
    inv = np.linalg.inv([[4.0, 1.0], [1.0, 2.0]])
    m2 = np.einsum("ij,jk,ik->i", d, inv, d)  # squared Mahalanobis distance of each point
    assert np.allclose(m2, (3.0 * 10.0) ** 2)


def test_each_robot_has_one_colour_from_its_id_far_from_the_anchor_and_the_links():
    team = [f"r{i}" for i in range(1, 21)]
    colors = [ent.robot_color(r) for r in team]
    assert colors == [ent.robot_color(r) for r in team]  # the same, run after run
    assert len(set(colors)) == len(team)
    others = [ent.ANCHOR_COLOR, *ent.LINK_KINDS.values(), (0, 0, 0)]
    for c in colors + [ent.robot_color("alpha"), ent.robot_color("robot3")]:
        assert min(max(abs(a - b) for a, b in zip(c, o)) for o in others) > 40, c


class _Rec:
    """What the viewer logs, kept: (path, archetype) per log call."""

    def __init__(self) -> None:
        self.logged: list[tuple[str, object]] = []

    def log(self, path, value, static=False) -> None:
        self.logged.append((path, value))

    def set_time(self, *args, **kwargs) -> None:
        pass

    def send_columns(self, path, indexes, columns) -> None:
        self.logged.append((path, columns))


def test_links_are_each_steps_outcome_per_pair_drawn_at_that_step_and_events_are_logged():
    import io

    from protocol.keys import Keys, Leaf
    from protocol.messages import Belief, BeliefRequest, Estimate, Refusal, Tick
    from swarmloc.viz.viewer import Viewer

    keys = Keys()
    rec = _Rec()
    now = {"step": -1}
    rec.set_time = lambda name, **kw: now.update(step=kw["sequence"]) if name == ent.STEP else None
    logged_at: list[tuple[int, str, str]] = []
    rec.log = lambda path, value, static=False: logged_at.append((now["step"], path, type(value).__name__))
    viewer = Viewer(rec, keys, io.StringIO(), 3)
    cov = (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4)

    def feed(leaf_robot, msg):
        leaf, robot = leaf_robot
        viewer.handle("msg", msg.encode(), keys.robot(robot, leaf) if leaf != "clock" else keys.clock)

    def step(k, still="r1"):
        feed(("clock", ""), Tick("simhub", 0.05 * k, k, 0.05, still))
        for i, r in enumerate(("r1", "r2", "r3")):
            feed((Leaf.ESTIMATE, r), Estimate(r, 0.05 * k, k, float(i), 0.0, 0.0, cov))

    for k in range(3):
        step(k)
    # A reply that comes before its request (two queues) still wins: an outcome over the asking.
    viewer.handle("msg", Belief("r1", 0.1, 2, "r2", 0.5, 0.0, 0.0, 0.0, cov).encode(),
                  keys.to_robot("r2", Leaf.BELIEF_REPLY).replace("*", "r1"))
    viewer.handle("msg", BeliefRequest("r2", 0.1, 2, "r1", 0.5).encode(),
                  keys.to_robot("r1", Leaf.BELIEF_REQUEST).replace("*", "r2"))
    viewer.handle("msg", BeliefRequest("r3", 0.1, 2, "r2", 0.9).encode(),
                  keys.to_robot("r2", Leaf.BELIEF_REQUEST).replace("*", "r3"))
    viewer.handle("msg", Refusal("r2", 0.1, 2, "r3", "order").encode(),
                  keys.to_robot("r3", Leaf.BELIEF_REPLY).replace("*", "r2"))
    assert viewer.links == {("r2", "r1"): "fused", ("r3", "r2"): "refused"}
    step(3)  # step 2 is over: drawn at step 2, its refusals in one line
    assert {(p, t) for k, p, t in logged_at if k == 2 and p != ent.ANCHOR} == {
        (ent.links("fused"), "LineStrips2D"), (ent.links("refused"), "LineStrips2D"), (ent.EVENTS, "TextLog")}
    assert viewer.links == {}
    step(4, still="r2")  # step 3 had no exchange: its links are cleared; a new anchor is an event
    assert {(p, t) for k, p, t in logged_at if k == 3 and p != ent.ANCHOR} == {
        (ent.links("fused"), "Clear"), (ent.links("refused"), "Clear")}
    assert [t for k, p, t in logged_at if k == 4 and p == ent.EVENTS] == ["TextLog"]


def test_queues_are_read_in_the_order_of_their_stamps_whatever_their_volume():
    from collections import deque

    from swarmloc.viz.merge import StampMerge

    ticks = deque(((0.1 * k, 0), f"tick{k}") for k in range(5))
    busy = deque(((0.1 * (k // 4), 1), f"belief{k}") for k in range(20))  # four a step
    empty: deque = deque()
    merged = StampMerge([lambda q=q: q.popleft() if q else None for q in (busy, empty, ticks)])
    handled: list[str] = []
    assert merged.drain(handled.append, limit=7) == 7
    assert handled == ["tick0", "belief0", "belief1", "belief2", "belief3", "tick1", "belief4"]
    late = [((0.05, 1), "late")]  # an empty queue is not waited for, and what comes later is taken
    merged.sources[1] = lambda: late.pop() if late else None

    def fussy(item: str) -> None:
        if item == "belief9":
            raise ValueError("a bad item")
        handled.append(item)

    assert merged.drain(fussy) == 19
    assert handled[7] == "late" and handled.count("late") == 1
    assert handled[-5:] == ["tick4", "belief16", "belief17", "belief18", "belief19"]
    assert merged.errors == 1 and "a bad item" in merged.last_error and merged.take() is None


def test_a_tick_draws_the_exchanges_of_its_steps_however_deep_the_traffic_queue():
    """A viewer far behind holds hundreds of steps in each queue; the links drawn at a
    step are those of its own exchanges, as when it keeps up."""
    import io
    from collections import deque
    from types import SimpleNamespace

    from protocol.keys import Keys, Leaf
    from protocol.messages import Belief, Estimate, Tick
    from swarmloc.viz.merge import StampMerge
    from swarmloc.viz.viewer import Viewer

    keys = Keys()
    rec = _Rec()
    viewer = Viewer(rec, keys, io.StringIO(), 2)
    cov = (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4)

    def sample(msg, key):
        return SimpleNamespace(payload=SimpleNamespace(to_bytes=msg.encode), key_expr=key)

    steps = range(200)
    clock = deque(sample(Tick("simhub", 0.05 * k, k, 0.05, "r1"), keys.clock) for k in steps)
    estimates = deque(sample(Estimate(r, 0.05 * k, k, float(i), 0.0, 0.0, cov), keys.robot(r, Leaf.ESTIMATE))
                      for k in steps for i, r in enumerate(("r1", "r2")))
    # r2 fuses r1's belief at steps 85 and 185 only, among much other traffic of the same pair.
    reply_key = keys.to_robot("r2", Leaf.BELIEF_REPLY).replace("*", "r1")
    replies = deque(sample(Belief("r1", 0.05 * k, k, "r2", 0.5, 0.0, 0.0, 0.0, cov), reply_key)
                    for k in steps if k % 100 == 85)
    merged = StampMerge([lambda q=q: viewer.decoded(q.popleft()) if q else None
                         for q in (replies, estimates, clock)])  # the replies' queue drained first
    drawn_at: list[int] = []
    step = {"now": -1}
    rec.set_time = lambda name, **kw: step.update(now=kw["sequence"]) if name == ent.STEP else None

    def log(path, value, static=False):
        if path == ent.links("fused") and type(value).__name__ == "LineStrips2D":
            drawn_at.append(step["now"])
    rec.log = log
    assert merged.drain(viewer.handle_message) == len(steps) * 3 + 2
    # Drawn at the step of the exchange, once that step is over, and then cleared.
    assert drawn_at == [85, 185]


def test_a_rerun_viewer_we_start_has_its_usage_analytics_off_and_leaves_the_users_config_alone(tmp_path, monkeypatch):
    """Without CI in the environment, the Rerun CLI wrote the user's
    ~/.config/rerun/analytics.json with analytics on at its first start, and
    queued an event. Ours read a config of their own that says off."""
    import subprocess

    from protocol.session import free_ports
    from swarmloc.viz.web import rerun_env, rerun_executable, start_web_viewer, stop

    home = tmp_path / "home"
    home.mkdir()
    for var in ("CI", "XDG_CONFIG_HOME", "XDG_CACHE_HOME", "FORCE_RERUN_ANALYTICS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(home))
    port = free_ports(1)[0]
    proc = start_web_viewer(["--web-viewer-port", str(port)], [port])
    stop(proc)
    assert not (home / ".config" / "rerun").exists()
    said = subprocess.run([rerun_executable(), "analytics", "config"], env=rerun_env(), capture_output=True, text=True,
                          timeout=30)
    assert said.returncode == 0 and json.loads(said.stdout[said.stdout.index("{"):])["analytics_enabled"] is False
