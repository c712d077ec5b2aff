"""``swarmloc swarm --source mrclam:DIR``: a real log replayed through the distributed runtime.

The same processes as a simulated swarm (``swarmloc.launch.swarm``): a
Zenoh router with --router, a viewer with --rerun, the simhub (here
replaying the log, ``simhub.logplay``) and one time-stamped agent per robot
(``agent.timed``), each its own process group. The launcher records every
estimate, and writes a run folder: ``summary.json`` and ``summary.md``
(the estimates scored against the log's truth at their stamps, and the
log's hard inputs), ``estimates/<robot>.csv``, ``tum/<method>/<robot>.txt``
(de-ekf, or de-pairwise with ``--fusion pairwise``) and
``tum/truth/<robot>.txt``, ``plots/`` (every robot's path, and the error
and NEES over time), ``agents/<robot>.json``, ``simhub.json``, ``logs/``.

``swarm --fusion pairwise`` without ``--source`` runs the simulated
scenario the same way (``write_simulated_source``): the pairwise rule
corrects both robots of a detection, which the time-stamped agents' exchange
does and the simulated swarm's ordered step does not. The run folder then
also holds the scenario as a log (``log/``), the filter settings of its noise
(``filter.json``) and the scenario itself (``scenario.json``).
"""

from __future__ import annotations

import os
import signal
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.fusion import PAIRWISE
from protocol.keys import DEFAULT_TEAM, Keys
from protocol.session import open_session
from simhub.config import DEFAULT_BARRIER_TIMEOUT_S, DEFAULT_STARTUP_TIMEOUT_S, LOCKSTEP, ScenarioConfig
from simhub.export import filter_settings_of, write_mrclam
from simhub.mrclam import MrclamLog, read_log
from simhub.replay import ReplayConfig, ReplayInputs, replay_inputs
from simhub.scenario import simulate
from swarmloc.eval.catalog import decentralized, label_of
from swarmloc.eval.logrun import COLO_LS_CEN_MEAN_ERROR_M, DATASET_CITATION, hard_inputs, truth_on_grid
from swarmloc.eval.metrics import Errors, errors, summarize
from swarmloc.eval.plots import plot_log_run
from swarmloc.eval.progress import Progress
from swarmloc.eval.replay import sample_stamps_s
from swarmloc.eval.report import write_json
from swarmloc.eval.tum import write_tum
from swarmloc.launch import children as argv_of
from swarmloc.launch.collector import EstimateLog, write_estimates_csv
from swarmloc.launch.outputs import clear_swarm_folder, draw_plots, read_json, rejections
from swarmloc.launch.supervisor import Child, spawn, stop_children
from swarmloc.launch.team import (SERVE_INFO, LaunchError, finish_viewer, live_sink, note_live_server, start_router,
                                  router_failure, start_viewer, stop_at_once, stop_live_sink)
from swarmloc.launch.secure import plan_network

_AGENTS_LEAVE_S = 5.0


@dataclass(frozen=True)
class LogSwarmRequest:
    folder: Path
    config: ReplayConfig
    out_dir: Path
    mode: str = LOCKSTEP
    speed: float = 1.0
    router: bool = False
    team_name: str = DEFAULT_TEAM
    rerun: str = "none"
    reply_timeout_s: float | None = None  # real time: default 0.5 s
    startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S
    barrier_timeout_s: float = DEFAULT_BARRIER_TIMEOUT_S
    progress: bool = True
    command: tuple[str, ...] = ()
    rerun_connect_url: str = ""
    filter_config: Path | None = None  # passed on to the simhub and the agents
    insecure: bool = False  # plain TCP, no certificates, no access control
    fusion: str = "ekf"  # the agents' rule: agent.timed.TIMED_FUSION_RULES
    # The log is a simulated scenario (write_simulated_source): its seed, or None for a real log.
    simulated_seed: int | None = None
    plots: bool = True  # plots/ in the run folder

    @property
    def real_log(self) -> bool:
        return self.simulated_seed is None

    @property
    def source(self) -> str:
        """What the run replays, as run.json and the summary name it."""
        return f"mrclam:{self.folder}" if self.real_log else f"simulated:seed={self.simulated_seed}"

    @property
    def method(self) -> str:
        """The in-process method the distributed run is: de-ekf or de-pairwise."""
        return decentralized(self.fusion)


def on_grid(rows: list[tuple], stamps_s: np.ndarray) -> np.ndarray:
    """(samples, 9): a robot's estimates at the grid's stamps (the last at each), NaN where none came."""
    index = {t: g for g, t in enumerate(stamps_s.tolist())}
    out = np.full((len(stamps_s), 9), np.nan)
    for _, stamp, x, y, yaw, c in rows:
        g = index.get(stamp)
        if g is not None:
            out[g] = (x, y, yaw, c[0], c[1], c[2], c[4], c[5], c[8])
    return out


def _score(log: MrclamLog, inputs: ReplayInputs, rows: dict[str, list], team: tuple[str, ...],
           period_s: float) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """The estimates on the evaluation's grid (``swarmloc.eval.replay``), scored as
    ``swarmloc sim --source`` scores them: metrics pooled and per robot."""
    stamps = sample_stamps_s(inputs, period_s)
    states = np.stack([on_grid(rows[rid], stamps) for rid in team], axis=1).reshape(len(stamps), len(team), 9)
    truth = truth_on_grid(log, team, stamps)
    err = errors(states, truth)
    per_robot = {rid: summarize(Errors(*(a[:, r] for a in err))) | {"n_samples": int(np.isfinite(err.pos_err_m[:, r]).sum())}
                 for r, rid in enumerate(team)}
    return summarize(err) | {"per_robot": per_robot}, stamps, states, truth


@dataclass
class LogSwarmRun:
    req: LogSwarmRequest
    log: MrclamLog
    inputs: ReplayInputs
    children: list[Child] = field(default_factory=list)
    agents: dict[str, Child] = field(default_factory=dict)
    simhub: Child | None = None
    viewer: Child | None = None
    live_server: int | None = None  # pid of the live web viewer (--rerun serve)
    interrupted: list[int] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    dead: set[str] = field(default_factory=set)  # agents that exited with an error
    router: Child | None = None
    aborted: bool = False  # the router or every agent died: everything is stopped at once

    def __post_init__(self) -> None:
        req = self.req
        self.team = tuple(self.inputs.starts)
        self.keys = Keys(req.team_name)
        self.out = req.out_dir
        self.logs = self.out / "logs"
        self.landmark_file = Path(req.folder) / "Landmark_Groundtruth.dat" if self.log.landmarks else None
        self.recording = self.out / "recording.rrd" if req.rerun != "none" else None
        self.topology, security = plan_network(self.team, req.router, self.recording is not None, self.out,
                                               self.keys, req.insecure)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.reply_timeout_s = req.reply_timeout_s if req.reply_timeout_s is not None else (
            None if req.mode == LOCKSTEP else 0.5)
        self.estimates = EstimateLog(self.keys, self.team)
        self.record: dict[str, Any] = {"command": list(req.command), "source": req.source,
                                       "mode": req.mode, "speed": req.speed, "team": list(self.team),
                                       "key_prefix": self.keys.prefix, "config": req.config.to_dict(),
                                       "rerun": req.rerun, "processes": {}, "security": security,
                                       "zenoh": {"topology": "router" if req.router else "peer-mesh",
                                                 "multicast_scouting": False}}

    def start(self, session: Any, observers: tuple[str, ...]) -> None:
        req = self.req
        router = self.router = start_router(self.topology, self.logs, self.env)
        if router is not None:
            self.children.append(router)
        if self.recording is not None:
            assert self.topology.viewer is not None
            connect_url = live_sink(req.rerun, req.rerun_connect_url)
            serve_info = self.out / SERVE_INFO if req.rerun == "serve" else None
            argv = argv_of.log_viewer_argv(self.team, self.landmark_file, req.team_name, self.recording,
                                           f"{self.keys.prefix}/{uuid.uuid4()}", self.out / "viewer.json",
                                           self.topology.viewer, connect_url, serve_info)
            self.viewer = start_viewer(session, self.keys.alive_observer("viewer"), argv, self.logs, self.env,
                                   lambda: bool(self.interrupted))
            self.children.append(self.viewer)
            if serve_info is not None:
                self.live_server = note_live_server(serve_info, self.record)
        replay = argv_of.ReplayArgs(Path(req.folder), req.config.anchors, req.config.until_s, req.config.blind,
                                    req.team_name, observers, req.filter_config, req.fusion)
        self.simhub = spawn("simhub", argv_of.log_simhub_argv(replay, req.mode, req.speed, req.startup_timeout_s,
                                                              req.barrier_timeout_s, self.out / "simhub.json",
                                                              self.topology.simhub), self.logs, self.env)
        self.children.append(self.simhub)
        for rid in self.team:
            argv = argv_of.timed_agent_argv(replay, rid, self.team, self.landmark_file,
                                            self.out / "agents" / f"{rid}.json", self.topology.agents[rid],
                                            self.reply_timeout_s)
            self.agents[rid] = spawn(f"agent-{rid}", argv, self.logs, self.env)
            self.children.append(self.agents[rid])
        self.record["processes"].update({c.name: c.popen.pid for c in self.children})
        write_json(self.out / "run.json", self.record)
        print(f"swarm: replaying {self.inputs.end_s:.0f} s of {self.what()} with "
              f"{'a router, ' if router else ''}the simhub and {len(self.team)} agents ({req.mode}); "
              f"logs in {self.logs}", file=sys.stderr, flush=True)

    def what(self) -> str:
        """The log, as the messages name it."""
        req = self.req
        return Path(req.folder).name if req.real_log else f"the simulated scenario (seed {req.simulated_seed}) as a log"

    def supervise(self, bar: Progress) -> None:
        assert self.simhub is not None
        shown = 0
        while not self.interrupted:
            if (why := router_failure(self.router)) is not None:
                self.failures.append(why.split(";")[0])
                print(f"swarm: {why}", file=sys.stderr, flush=True)
                self.aborted = True
                break
            for rid, c in self.agents.items():
                if rid not in self.dead and c.popen.poll() not in (None, 0):  # 0: it left after the simhub
                    self.dead.add(rid)
                    self.failures.append(f"agent {rid} died ({c.how_it_ended()})")
                    print(f"swarm: {self.failures[-1]}; last log lines:\n{c.tail()}", file=sys.stderr, flush=True)
            if self.dead == set(self.agents):
                self.failures.append("every agent died, so the replay was stopped")  # nothing is left to replay to
                print(f"swarm: {self.failures[-1]}", file=sys.stderr, flush=True)
                self.aborted = True
                break
            done = int(max(0.0, self.estimates.latest_stamp_s))
            if done > shown:
                bar.advance(min(done, bar.total) - shown)
                shown = min(done, bar.total)
            if self.simhub.popen.poll() is not None:
                self.simhub.expected_exit = True
                if self.simhub.popen.returncode != 0:
                    self.failures.append(f"simhub failed ({self.simhub.how_it_ended()})")
                    print(f"swarm: {self.failures[-1]}; last log lines:\n{self.simhub.tail()}", file=sys.stderr,
                          flush=True)
                break
            time.sleep(0.05)
        bar.advance(bar.total - bar.done)

    def wind_down(self) -> None:
        if self.interrupted or self.aborted:
            stop_at_once(self.children)
            return
        alive = [c for c in self.agents.values() if c.popen.poll() is None]
        end = time.monotonic() + _AGENTS_LEAVE_S
        while alive and time.monotonic() < end and not self.interrupted:
            time.sleep(0.02)
            alive = [c for c in alive if c.popen.poll() is None]
        for c in self.agents.values():
            c.expected_exit = True
        stop_children(alive)
        finish_viewer(self.viewer, self.failures, interrupted=lambda: bool(self.interrupted))

    def stop_all(self) -> None:
        stop_children(self.children)
        stop_live_sink(self.live_server)

    def finish(self) -> int:
        rows = self.estimates.rows
        scored, stamps, states, truth = _score(self.log, self.inputs, rows, self.team, self.req.config.sample_period_s)
        (self.out / "estimates").mkdir(exist_ok=True)
        method = self.req.method
        (self.out / "tum" / method).mkdir(parents=True, exist_ok=True)
        (self.out / "tum" / "truth").mkdir(parents=True, exist_ok=True)
        for r, rid in enumerate(self.team):
            write_estimates_csv(self.out / "estimates" / f"{rid}.csv", rows[rid])
            write_tum(self.out / "tum" / method / f"{rid}.txt", stamps, states[:, r, :3])
            write_tum(self.out / "tum" / "truth" / f"{rid}.txt", stamps, truth[:, r])
        agents = {r: read_json(self.out / "agents" / f"{r}.json") for r in self.team}
        totals = {k: sum((rep or {}).get(k, 0) for rep in agents.values())
                  for k in ("inputs", "frames", "fused", "gated", "degenerate", "corrected_target",
                            "corrected_by_teammates", "corrected_late", "skipped_rule", "refused_exchanging",
                            "factors_disagreed", "skipped", "skipped_timeout", "too_old", "rejected", "stale",
                            "inter_agent_messages_out", "inter_agent_bytes_out", "relay_parts_out")}
        simhub = read_json(self.out / "simhub.json") or {}
        real = self.req.real_log
        summary = {
            "source": self.req.source, "dataset": Path(self.req.folder).name if real else None,
            "dataset_citation": DATASET_CITATION if real else None,
            "mode": self.req.mode, "speed": self.req.speed,
            "team": list(self.team), "anchors": self.req.config.anchors, "fusion": self.req.fusion,
            "blind": list(self.req.config.blind),
            "until_s": self.req.config.until_s, "replayed_s": self.inputs.end_s,
            "methods": {method: scored | {"n_fused": totals["fused"], "n_gated": totals["gated"],
                                            # the paper's rule corrects the target instead of the observer,
                                            # the pairwise rule beside it
                                            "n_corrected_target": totals["corrected_by_teammates" if
                                                                         self.req.fusion == PAIRWISE else
                                                                         "corrected_target"]}},
            "agents": totals, "simhub": simhub, "hard_inputs": hard_inputs(self.log, self.inputs),
            "rejections": rejections(self.estimates.rejected, agents, simhub),
            "reference": ({"colo_ls_cen_mean_position_error_m_first_600_s_dataset6": COLO_LS_CEN_MEAN_ERROR_M}
                          if real else {}),
            "failures": self.failures, "interrupted": bool(self.interrupted),
        }
        write_json(self.out / "summary.json", summary)
        s = scored
        table = ("| method | mean position error [m] | position RMSE [m] | yaw RMSE [rad] | ANEES | fused | gated |\n"
                 "|---|---|---|---|---|---|---|\n"
                 f"| {label_of(method)} (distributed, {self.req.mode}) | {s['pos_mean_err_m']:.3f} | {s['pos_rmse_m']:.3f} | "
                 f"{s['yaw_rmse_rad']:.3f} | {s['anees']:.1f} | {totals['fused']} | {totals['gated']} |\n"
                 if s["pos_mean_err_m"] is not None else "no estimate was scored\n")
        what = self.what()
        text = (f"{what[:1].upper()}{what[1:]}, {self.inputs.end_s:.0f} s replayed through "
                f"{len(self.team)} agent processes, anchors: {self.req.config.anchors}. The estimates at every "
                f"{self.req.config.sample_period_s:g} s scored against truth where it is known, as "
                f"`swarmloc sim --source` scores them.\n\n{table}")
        (self.out / "summary.md").write_text(text + (f"\nData: {DATASET_CITATION}.\n" if real else ""))
        if self.req.plots and s["pos_mean_err_m"] is not None and not self.interrupted:
            draw_plots("swarm", lambda: plot_log_run(self.out / "plots", self.team, stamps, {method: states}, truth))
        if not self.interrupted:
            print(text, end="")
            if simhub.get("wall_s") is not None:
                print(f"replay: {simhub.get('inputs', 0)} inputs in {simhub['wall_s']:.1f} s; "
                      f"{totals['inter_agent_messages_out']} inter-agent messages")
            print(f"run folder: {self.out}")
        for f in self.failures:
            print(f"swarm: {f}", file=sys.stderr, flush=True)
        if self.interrupted:
            return 130 if self.interrupted[0] == signal.SIGINT else 143
        return 1 if self.failures else 0


def write_simulated_source(config: ScenarioConfig, seed: int, out_dir: Path) -> tuple[Path, Path, ReplayConfig]:
    """Simulate the scenario and write it into the cleared run folder as a log
    (``log/``), with the time-stamped filter's settings that model its noise
    (``filter.json``) and the scenario's settings (``scenario.json``, as the
    simulated swarm writes them). Returns the log's folder, the settings'
    file, and the replay's config: those settings, anchors none."""
    settings = filter_settings_of(config)
    replay = ReplayConfig(anchors="none", **settings)  # a ReplayError for a noise of 0, before anything is written
    out_dir.mkdir(parents=True, exist_ok=True)
    clear_swarm_folder(out_dir)
    write_mrclam(simulate(config, seed), out_dir / "log")
    write_json(out_dir / "filter.json", settings)
    write_json(out_dir / "scenario.json", config.to_dict())
    return out_dir / "log", out_dir / "filter.json", replay


def run_log_swarm(req: LogSwarmRequest) -> int:
    """Replay the log through the whole team; write the run folder; return the exit code."""
    log = read_log(req.folder)
    inputs = replay_inputs(log, req.config)
    if not inputs.starts:
        raise LaunchError("no robot of the log has truth at any of its odometry stamps: none can start")
    if req.config.anchors == "landmarks" and not log.landmarks:
        raise LaunchError(f"{req.folder} has no landmark: --anchors landmarks needs them (pick another --anchors)")
    req.out_dir.mkdir(parents=True, exist_ok=True)
    if req.real_log:  # else write_simulated_source cleared the folder before it wrote the log
        clear_swarm_folder(req.out_dir, (req.folder, req.filter_config))
    run = LogSwarmRun(req, log, inputs)

    def on_signal(signum: int, _frame: Any) -> None:
        run.interrupted.append(signum)

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with open_session(run.topology.launcher) as session:
            sub = run.estimates.subscribe(session)
            token = session.liveliness().declare_token(run.keys.alive_observer("launcher"))
            observers = ("launcher", "viewer") if run.recording is not None else ("launcher",)
            run.start(session, observers)
            bar = Progress(max(1, int(inputs.end_s)), "log seconds", enabled=req.progress)
            run.supervise(bar)
            run.wind_down()
            sub.undeclare()
            token.undeclare()
    finally:
        run.stop_all()
        for s, h in old_handlers.items():
            signal.signal(s, h)
    return run.finish()

