"""``swarmloc swarm``: the launcher of a distributed run.

It starts the router (with --router), the simhub and N agents as separate OS
processes, each in its own process group, and supervises them. Its own Zenoh
session records what a user or an evaluator sees: estimates, truth,
detections, and the inter-agent traffic (as an independent tap). At the end
it writes a run folder in the same formats as ``swarmloc sim``.

Topology. Peer mode (default): every process listens on its own free
loopback port and connects to all the others, a full mesh with no router.
Router mode: one router, and every other process is its client.
"""

from __future__ import annotations

import json
import os
import signal
import uuid
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from agent.histogram import LatencyHistogram

from protocol.ids import team_ids
from protocol.keys import Keys
from protocol.messages import Anchor, Belief, BeliefRequest, Estimate, ProtocolError, Refusal, Sensors, Tick, Truth, decode
from protocol.schedule import stationary_robot
from simhub.config import ScenarioConfig
from simhub.process import LOCKSTEP, REALTIME
from swarmloc.evaluate import SeedResult, _method_seed_result, aggregate
from swarmloc.methods import MethodResult
from swarmloc.net import QueuedSubscriber, ZenohOptions, direct, free_ports, loopback, open_session, wait_for_port
from swarmloc.progress import Progress
from swarmloc.report import clear_outputs, markdown_table, write_estimates, write_json, write_truth

RERUN_MODES = ("none", "save", "serve", "connect")
LAUNCHER_NICENESS = 10
SWARM_OUTPUTS = ("run.json", "status.json", "scenario.json", "summary.json", "summary.md", "truth.csv", "recording.rrd",
                 "viewer.json",
                 "estimates", "agents", "logs", "simhub.json", "transport_per_step.csv")


class SwarmError(RuntimeError):
    """The run could not be set up."""


@dataclass(frozen=True)
class SwarmRequest:
    config: ScenarioConfig
    seed: int
    out_dir: Path
    mode: str = LOCKSTEP
    speed: float = 1.0
    router: bool = False
    team_name: str = "team"
    rerun: str = "none"
    reply_timeout_s: float | None = None  # real time: default half a period
    warm_up_ms: float | None = None  # the agents' rehearsal lead (None: their default)
    startup_timeout_s: float = 60.0
    barrier_timeout_s: float = 10.0
    progress: bool = True
    tap: bool = False
    command: tuple[str, ...] = ()


@dataclass
class Child:
    name: str
    popen: subprocess.Popen
    log_path: Path
    expected_exit: bool = False
    reaped: bool = False  # stopped and its group cleaned: never signal its ids again

    def tail(self, lines: int = 5) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").strip().splitlines()[-lines:])
        except OSError:
            return ""


def _signal_name(code: int) -> str:
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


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
            self._queued = [QueuedSubscriber(session, k.all_robots("estimate"), self._on_estimate),
                            QueuedSubscriber(session, k.all_robots("truth"), self._on_truth)]
            return list(self._queued)
        return [session.declare_subscriber(k.all_robots("estimate"), direct(self._on_estimate)),
                session.declare_subscriber(k.all_robots("truth"), direct(self._on_truth)),
                session.declare_subscriber(k.clock, direct(self._on_clock)),
                session.declare_subscriber(k.all_robots("sensors"), direct(self._on_sensors)),
                session.declare_subscriber(k.all_belief_traffic, direct(self._on_inter_agent)),
                session.declare_subscriber(k.anchor, direct(self._on_inter_agent))]

    def drain(self) -> None:
        """Handle what the queued subscribers hold (none with the tap)."""
        for sub in self._queued:
            sub.drain()

    def _decode(self, sample: Any) -> Any:
        try:
            return decode(sample.payload.to_bytes())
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
        c = m.cov
        with self.lock:
            self.states[m.step, i] = (m.x_m, m.y_m, m.yaw_rad, c[0], c[1], c[2], c[4], c[5], c[8])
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

    def progress_step(self, alive: set[str]) -> int:
        self.drain()
        with self.lock:
            idx = [self.index[r] for r in alive if r in self.index]
            return int(self._last_per_robot[idx].min()) if idx else -1

    def finalize(self, stationary_at: Callable[[int], str]) -> None:
        """Counts that need the schedule (which robot stood still at each step).

        Without the tap no clock was seen: the stationary robots then come from
        ``stationary_at``, the public schedule that the agents follow too.
        """
        self.rejected += sum(q.errors for q in self._queued)
        self.stationary = [s if s is not None else stationary_at(k) for k, s in enumerate(self.stationary)]
        for step, observer, n in self._detections_seen:
            if self.stationary[step] != observer:
                self.robot_detections[step] += n


def _spawn(name: str, args: list[str], logs: Path, env: dict[str, str]) -> Child:
    logs.mkdir(parents=True, exist_ok=True)
    log_path = logs / f"{name}.log"
    log = log_path.open("w")
    popen = subprocess.Popen(
        [sys.executable, "-m", "swarmloc.cli", *args],
        stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        start_new_session=True, env=env,
    )
    log.close()
    return Child(name, popen, log_path)


def _wait_for_token(session: Any, key: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return True
        time.sleep(0.05)
    return False


def _nice_all_threads(niceness: int) -> None:
    """The launcher only watches: let the agents and the simhub have the CPU first.

    Linux applies nice per thread, so Zenoh's threads are niced one by one.
    """
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, niceness)
        except OSError:
            pass


def _signal_group(child: Child, sig: int) -> None:
    try:
        os.killpg(child.popen.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def stop_children(children: list[Child], grace_s: float = 5.0) -> None:
    """SIGTERM each process group, then SIGKILL what is left after ``grace_s``."""
    for c in children:
        if c.popen.poll() is None:
            c.expected_exit = True
            _signal_group(c, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for c in children:
        if c.popen.returncode is not None and c.reaped:
            continue
        try:
            c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal_group(c, signal.SIGKILL)
            c.popen.wait()
        # The group may hold grandchildren; make sure nothing outlives us.
        _signal_group(c, signal.SIGKILL)
        c.reaped = True


@dataclass
class Topology:
    launcher: ZenohOptions
    router: ZenohOptions | None
    simhub: ZenohOptions
    viewer: ZenohOptions | None  # None: no viewer runs
    agents: dict[str, ZenohOptions]
    client_endpoints: list[str] = field(default_factory=list)


def plan_topology(team: tuple[str, ...], router: bool, viewer: bool = True) -> Topology:
    """Every process's Zenoh options. Peers form a full mesh over loopback: each
    listens on a port of its own and connects to every other process's, and
    only to processes that run (a peer retries an endpoint nobody listens on)."""
    if router:
        (port,) = free_ports(1)
        ep = loopback(port)
        client = ZenohOptions("client", (), (ep,))
        return Topology(client, ZenohOptions("router", (ep,), ()), client, client if viewer else None,
                        {r: client for r in team}, [ep])
    names = ["launcher", "simhub", *(["viewer"] if viewer else []), *team]
    eps = dict(zip(names, (loopback(p) for p in free_ports(len(names))), strict=True))

    def peer(name: str) -> ZenohOptions:
        return ZenohOptions("peer", (eps[name],), tuple(e for other, e in eps.items() if other != name))

    return Topology(peer("launcher"), None, peer("simhub"), peer("viewer") if viewer else None,
                    {r: peer(r) for r in team}, [eps["launcher"]])


def run_swarm(req: SwarmRequest) -> int:
    """Run the whole team; write the run folder; return the exit code."""
    cfg = req.config
    team = team_ids(cfg.robots)
    keys = Keys(req.team_name)
    out = req.out_dir
    out.mkdir(parents=True, exist_ok=True)
    clear_outputs(out, SWARM_OUTPUTS)
    logs = out / "logs"
    scenario_path = out / "scenario.json"
    write_json(scenario_path, cfg.to_dict())
    recording = out / "recording.rrd" if req.rerun != "none" else None
    topo = plan_topology(team, req.router, viewer=recording is not None)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    reply_timeout = req.reply_timeout_s
    if req.mode == REALTIME and reply_timeout is None:
        reply_timeout = 0.5 * cfg.dt_s / req.speed
    say = lambda text: print(f"swarm: {text}", file=sys.stderr, flush=True)  # noqa: E731

    run_info: dict[str, Any] = {
        "command": list(req.command),
        "mode": req.mode,
        "speed": req.speed,
        "seed": req.seed,
        "team": list(team),
        "key_prefix": keys.prefix,
        "zenoh": {
            "topology": "router" if req.router else "peer-mesh",
            "connect_endpoints_for_clients": topo.client_endpoints,
            "multicast_scouting": False,
        },
        "config": cfg.to_dict(),
        "rerun": req.rerun,
        "processes": {},
    }
    run_info["recording"] = str(recording) if recording else None
    live_server = None
    children: list[Child] = []
    interrupted: list[int] = []
    failures: list[str] = []
    dead: set[str] = set()

    def on_signal(signum: int, _frame: Any) -> None:
        interrupted.append(signum)

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    collector = Collector(keys, team, cfg.steps)
    agent_children: dict[str, Child] = {}
    try:
        if topo.router is not None:
            children.append(_spawn("router", ["router", "--exit-with-parent", *topo.router.to_args()], logs, env))
            if not wait_for_port(topo.router.listen[0], 10.0):
                raise SwarmError(f"the router did not listen on {topo.router.listen[0]} within 10 s")
        with open_session(topo.launcher) as session:
            subs = collector.subscribe(session, req.tap)
            # Declared after our subscribers: agents wait for it, so no estimate is missed.
            observer_token = session.liveliness().declare_token(keys.alive_observer("launcher"))
            observers = "launcher" + (",viewer" if recording is not None else "")
            viewer = None
            if recording is not None:
                assert topo.viewer is not None
                live = []
                if req.rerun == "serve":
                    from swarmloc.view import serve_live

                    live_server, url, grpc_url = serve_live()
                    run_info["processes"]["rerun-web-viewer"] = live_server.pid  # for cleanup by others too
                    live = ["--rerun-connect", grpc_url]
                    run_info["rerun_web_viewer"] = url
                    say(f"live web viewer on 127.0.0.1 only: open {url}")
                elif req.rerun == "connect":
                    live = ["--rerun-connect"]
                viewer = _spawn("viewer", ["viewer", "--save", str(recording), *live, "--team", req.team_name,
                                           "--report", str(out / "viewer.json"),
                                           "--config", str(scenario_path),
                                           "--recording-id", f"{keys.prefix}/seed-{req.seed}/{uuid.uuid4()}",
                                           "--exit-with-parent", *topo.viewer.to_args()], logs, env)
                children.append(viewer)
                if not _wait_for_token(session, keys.alive_observer("viewer"), 30.0):
                    raise SwarmError(f"the viewer did not come up within 30 s; see {viewer.log_path}")
            common = ["--config", str(scenario_path), "--seed", str(req.seed), "--team", req.team_name]
            simhub_args = ["simhub", *common, f"--{req.mode}", "--speed", repr(req.speed),
                           "--startup-timeout-s", repr(req.startup_timeout_s),
                           "--barrier-timeout-s", repr(req.barrier_timeout_s),
                           "--report", str(out / "simhub.json"), "--exit-with-parent", "--observers", observers,
                           *topo.simhub.to_args()]
            simhub = _spawn("simhub", simhub_args, logs, env)
            children.append(simhub)
            for rid in team:
                args = ["agent", "--id", rid, *common, "--report", str(out / "agents" / f"{rid}.json"),
                        "--exit-with-parent", "--observers", observers, *topo.agents[rid].to_args()]
                if reply_timeout is not None:
                    args += ["--reply-timeout-s", repr(reply_timeout)]
                if req.mode == LOCKSTEP:
                    args += ["--warm-up-ms", "0"]  # steps come when the team is done, not on a clock
                elif req.warm_up_ms is not None:
                    args += ["--warm-up-ms", repr(req.warm_up_ms)]
                agent_children[rid] = _spawn(f"agent-{rid}", args, logs, env)
                children.append(agent_children[rid])
            _nice_all_threads(LAUNCHER_NICENESS)
            run_info["processes"].update({c.name: c.popen.pid for c in children})
            write_json(out / "run.json", run_info)
            say(f"started {'router, ' if topo.router else ''}simhub and {len(team)} agents "
                f"({req.mode}{'' if req.mode == LOCKSTEP else f', speed {req.speed:g}'}); logs in {logs}")

            bar = Progress(cfg.steps, "steps", enabled=req.progress)
            shown = -1
            last_status = 0.0
            while True:
                if interrupted:
                    say(f"{signal.Signals(interrupted[0]).name}: stopping every process")
                    break
                for rid, c in agent_children.items():
                    code = c.popen.poll()
                    # Exit code 0 is an agent leaving after the simhub: not a death.
                    if code not in (None, 0) and rid not in dead:
                        dead.add(rid)
                        how = _signal_name(code) if code < 0 else f"exit code {code}"
                        msg = f"agent {rid} died ({how}) near step {collector.progress_step({rid}) + 1}"
                        failures.append(msg)
                        say(msg + (f"; last log lines:\n{c.tail()}" if code > 0 else ""))
                if dead and (collector.progress_step(set(team)) < 0 and not collector.any_estimate() or dead == set(team)):
                    say("an agent failed before the run started; stopping")
                    break
                step = collector.progress_step(set(team) - dead)
                if step > shown:
                    bar.advance(step - shown)
                    shown = step
                now = time.monotonic()
                if now - last_status > 1.0:
                    write_json(out / "status.json", {"step": step, "dead": sorted(dead)})
                    last_status = now
                code = simhub.popen.poll()
                if code is not None:
                    simhub.expected_exit = True
                    if code != 0:
                        failures.append(f"simhub failed ({_signal_name(code) if code < 0 else f'exit code {code}'})")
                        say(failures[-1] + f"; last log lines:\n{simhub.tail()}")
                    break
                time.sleep(0.05)
            # Let the last estimates arrive before the agents are stopped.
            end = time.monotonic() + 2.0
            while time.monotonic() < end and collector.progress_step(set(team) - dead) < cfg.steps - 1 and not interrupted:
                time.sleep(0.02)
            final = collector.progress_step(set(team) - dead)
            if final > shown:
                bar.advance(final - shown)
            # Agents leave by themselves once the simhub is gone; stop the rest.
            agents_alive = [c for c in agent_children.values() if c.popen.poll() is None]
            end = time.monotonic() + 3.0
            while agents_alive and time.monotonic() < end and not interrupted:
                time.sleep(0.02)
                agents_alive = [c for c in agents_alive if c.popen.poll() is None]
            for c in agent_children.values():
                c.expected_exit = True
                if c.popen.poll() not in (None, 0) and c.name.removeprefix("agent-") not in dead:
                    failures.append(f"{c.name} exited with {c.popen.returncode} at the end")
            stop_children(agents_alive)
            for c in agents_alive:
                if c.popen.returncode not in (0, -signal.SIGTERM):
                    failures.append(f"{c.name} exited with {c.popen.returncode} when stopped")
            if viewer is not None:
                try:  # it leaves by itself a moment after the simhub
                    viewer.popen.wait(timeout=15.0)
                except subprocess.TimeoutExpired:
                    failures.append("the viewer did not finish its recording within 15 s")
                if viewer.popen.returncode not in (None, 0):
                    failures.append(f"the viewer failed (exit code {viewer.popen.returncode}); see {viewer.log_path}")
            for s in subs:
                s.undeclare()
            observer_token.undeclare()
    finally:
        stop_children(children)
        if live_server is not None:
            from swarmloc.view import stop as stop_server

            stop_server(live_server)
        for s, h in old_handlers.items():
            signal.signal(s, h)

    collector.finalize(lambda k: stationary_robot(req.seed, k, team, cfg.period_steps))
    if not interrupted:
        for r, n in _missing_of_survivors(collector, dead).items():
            failures.append(f"agent {r} is missing {n} of {cfg.steps} estimates")
    summary = _write_outputs(req, out, team, collector, run_info, failures, interrupted)
    if not interrupted:
        print(markdown_table(summary["methods"], 1), end="")
        t = summary["transport"]
        # The first of these with any sample: a run without fused detections has none of the first.
        which, lat = next(((name, t[k]) for k, name in _HEADLINE_LATENCIES if t[k]["n"]),
                          ("in-agent", t["in_agent_latency_ms"]))
        print(f"transport: {t['inter_agent_messages']} inter-agent messages ({t['inter_agent_bytes']} B) for "
              f"{t['detections']} detections; {which} latency ({req.mode}) p50 {lat['p50']} ms, p99 {lat['p99']} ms")
        print(f"run folder: {out}")
    for f in failures + summary["warnings"]:
        say(f)
    if interrupted:
        return 130 if interrupted[0] == signal.SIGINT else 143
    return 1 if failures else 0


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _percentiles_ms(values_s: np.ndarray) -> dict[str, float | int | None]:
    v = values_s[np.isfinite(values_s)] * 1e3
    if v.size == 0:
        return {"n": 0, "p50": None, "p90": None, "p99": None, "max": None}
    return {"n": int(v.size), "p50": round(float(np.percentile(v, 50)), 3),
            "p90": round(float(np.percentile(v, 90)), 3), "p99": round(float(np.percentile(v, 99)), 3),
            "max": round(float(v.max()), 3)}


_HEADLINE_LATENCIES = (("latency_ms", "detection-to-corrected-estimate"),
                       ("latency_all_detection_steps_ms", "detection-to-estimate"),
                       ("in_agent_latency_ms", "in-agent"))


def _merged_latency(reports: list[dict[str, Any]], key: str = "latency_histogram") -> dict[str, Any]:
    total = LatencyHistogram()
    for rep in reports:
        if key in rep:
            total = total.merge(LatencyHistogram(rep[key]))
    return total.summary_ms()


def _write_outputs(req: SwarmRequest, out: Path, team: tuple[str, ...], col: Collector,
                   run_info: dict[str, Any], failures: list[str], interrupted: list[int]) -> dict[str, Any]:
    cfg = req.config
    reports = {r: _read_json(out / "agents" / f"{r}.json") for r in team}
    simhub_stats = _read_json(out / "simhub.json") or {}
    count = lambda key: {r: int((rep or {}).get(key, 0)) for r, rep in reports.items()}  # noqa: E731
    result = MethodResult("de-ekf", col.states, count("fused"), count("gated"), count("skipped"),
                          count("skipped_by_sight"))
    stamps = (np.arange(cfg.steps) + 1) * cfg.dt_s
    seed_result = SeedResult(req.seed, team, stamps, col.truth,
                             {"de-ekf": _method_seed_result(result, col.truth, team, keep_states=True)})
    methods = aggregate([seed_result], ["de-ekf"])
    latency = col.est_arrival_s - col.det_arrival_s
    agents_out = [rep for rep in reports.values() if rep]
    per_kind: dict[str, int] = {}
    for rep in agents_out:
        for kind, n in rep.get("msgs_out", {}).items():
            per_kind[kind] = per_kind.get(kind, 0) + n
    def tapped(value: Any) -> Any:
        """A count the tap took on the wire; None without it (not counted is not 0)."""
        return value if req.tap else None

    transport = {
        "inter_agent_messages": sum(rep["inter_agent_messages_out"] for rep in agents_out),
        "inter_agent_bytes": sum(rep["inter_agent_bytes_out"] for rep in agents_out),
        "inter_agent_messages_tapped": tapped(int(col.inter_agent_per_step.sum())),
        "inter_agent_bytes_tapped": tapped(col.inter_agent_bytes),
        "detections": sum(int(rep.get("robot_detections", 0)) for rep in agents_out),
        "detections_tapped": tapped(int(col.robot_detections_total)),
        "detections_by_moving_robots_tapped": tapped(int(col.robot_detections.sum())),
        "fused": sum(result.fused.values()),
        # Detections of the anchor fused from the belief it gave earlier in its
        # period (it does not change while the anchor stands still): no message.
        "anchor_reused": sum(int(rep.get("anchor_reused", 0)) for rep in agents_out),
        # Detections whose target the observer saw clearly after itself in the
        # order: it was expected to refuse, so nobody asked it (agent.ordering.unasked_by_sight).
        "skipped_by_sight": sum(result.skipped_by_sight.values()),
        "gated": sum(result.gated.values()),
        "skipped": sum(result.skipped.values()),
        "messages_per_kind": per_kind,
        "inter_agent_messages_per_kind_tapped": tapped(col.kinds),
        # Detection -> corrected estimate, end to end: the simhub publishes a robot's
        # sensors (stamped with the wall clock) -> its agent publishes the estimate,
        # for the steps where a teammate's belief came and was tested, or was due
        # and missed the deadline (AgentNode.e2e_corrected_latency). Measured by
        # every agent; each percentile is the upper edge of a 2.3 % histogram bin.
        "latency_ms": _merged_latency(agents_out, "e2e_corrected_latency_histogram"),
        # The same clock, over every step with a detection of a teammate: also the
        # anchor's (which never fuses) and detections refused by the order.
        "latency_all_detection_steps_ms": _merged_latency(agents_out, "e2e_latency_histogram"),
        # Inside each agent: its step's inputs complete -> its estimate sent.
        "in_agent_latency_ms": _merged_latency(agents_out),
        # As an observer sees it (needs --tap): the launcher receives the sensors ->
        # it receives the estimate. One more hop, and the tap's own load.
        "observed_latency_ms": tapped(_percentiles_ms(latency)),
        "late_steps": simhub_stats.get("late_steps"),
        "late_estimates": simhub_stats.get("late_estimates"),
        "missing_estimates": int(np.isnan(col.states[..., 0]).sum()),
        "agents_reporting": len(agents_out),
    }
    summary = {
        "scenario": "paper",
        "seeds": [req.seed],
        "p": cfg.p,
        "n_robots": cfg.robots,
        "n_steps": cfg.steps,
        "mode": req.mode,
        "speed": req.speed,
        "wall_time_s": simhub_stats.get("wall_s"),
        "methods": methods,
        "transport": transport,
        "agents": {r: rep for r, rep in reports.items()},
        "viewer": _read_json(out / "viewer.json"),
        "failures": failures,
        "warnings": [f"agent {r} was dropped from the lockstep barrier for silence: the run is no longer "
                     "deterministic" for r in simhub_stats.get("dropped_for_silence", [])],
        "interrupted": bool(interrupted),
    }
    write_json(out / "summary.json", summary)
    (out / "summary.md").write_text(markdown_table(methods, 1))
    (out / "estimates").mkdir(exist_ok=True)
    write_estimates(out / "estimates" / "de-ekf.csv", [seed_result], "de-ekf")
    write_truth(out / "truth.csv", [seed_result])
    with (out / "transport_per_step.csv").open("w") as f:
        f.write("step,stationary,detections_by_moving_robots,anchors,requests,replies\n")
        for k in range(cfg.steps):
            a, rq, rp = col.inter_agent_per_step[k]
            counts = f"{col.robot_detections[k]},{a},{rq},{rp}" if req.tap else ",,,"  # not counted: empty, not 0
            f.write(f"{k},{col.stationary[k] or ''},{counts}\n")
    run_info["failures"] = failures
    write_json(out / "run.json", run_info)
    return summary


def _missing_of_survivors(col: "Collector", dead: set[str]) -> dict[str, int]:
    """Estimates missing from agents that did not die: a run that lost them failed."""
    out = {}
    for r, i in col.index.items():
        n = int(np.isnan(col.states[:, i, 0]).sum())
        if n and r not in dead:
            out[r] = n
    return out


