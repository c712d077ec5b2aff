"""``swarmloc swarm``: the launcher of a distributed run.

It starts the router (with --router), the viewer (with --rerun), the simhub
and N agents as separate OS processes, each in its own process group, and
supervises them. Its own Zenoh session records what a user or an evaluator
sees (``swarmloc.launch.collector``). At the end it writes a run folder in
the same formats as ``swarmloc sim`` (``swarmloc.launch.outputs``).

A run goes through four phases, one method each of ``SwarmRun``: start the
children, supervise them until the simhub is done, wind down (let the last
estimates arrive, stop what is left), and write the run folder.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.faults import FaultSettings
from agent.histogram import MAX_S
from protocol.keys import Keys
from protocol.session import open_session
from protocol.keys import DEFAULT_TEAM
from simhub.config import DEFAULT_BARRIER_TIMEOUT_S, DEFAULT_STARTUP_TIMEOUT_S, LOCKSTEP, REALTIME, ScenarioConfig
from swarmloc.eval.progress import Progress
from swarmloc.eval.report import markdown_table, write_json
from swarmloc.launch import children as argv_of
from swarmloc.launch.collector import Collector
from swarmloc.launch.outputs import HEADLINE_LATENCIES, clear_swarm_folder, read_json, summarize_run
from swarmloc.launch.supervisor import Child, spawn, stop_children
from swarmloc.launch.team import (SERVE_INFO, finish_viewer, live_sink, note_live_server, router_failure, start_router,
                                  start_viewer, stop_at_once, stop_live_sink)
from swarmloc.launch.secure import plan_network

# How long the last estimates may take to arrive once the simhub is done,
# and the agents to leave by themselves after them.
_LAST_ESTIMATES_S = 2.0
_AGENTS_LEAVE_S = 3.0
_STATUS_EVERY_S = 1.0
# --restart: how many times one agent is started again before it counts as dead.
MAX_RESTARTS = 3


@dataclass(frozen=True)
class SwarmRequest:
    config: ScenarioConfig
    seed: int
    out_dir: Path
    scenario_name: str = "paper"
    mode: str = LOCKSTEP
    speed: float = 1.0
    router: bool = False
    team_name: str = DEFAULT_TEAM
    rerun: str = "none"
    reply_timeout_s: float | None = None  # real time: default half a period
    startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S
    barrier_timeout_s: float = DEFAULT_BARRIER_TIMEOUT_S
    progress: bool = True
    tap: bool = False
    command: tuple[str, ...] = ()
    rerun_connect_url: str = ""  # --rerun connect: the native viewer's gRPC URL
    rerun_keep_chunks: bool = False  # leave the recording unoptimized, as written
    insecure: bool = False  # plain TCP, no certificates, no access control
    faults: FaultSettings | None = None  # injected on inter-agent messages (real time)
    restart: bool = False  # an agent that dies is started again from its persisted belief
    plots: bool = True  # plots/ in the run folder


def _ms(value: float | None) -> str:
    """A latency percentile as printed: None lies beyond the histogram's last edge."""
    return f"{value} ms" if value is not None else f"over {MAX_S:g} s"


def _say(text: str) -> None:
    print(f"swarm: {text}", file=sys.stderr, flush=True)


@dataclass
class SwarmRun:
    """One run of the launcher, phase by phase."""

    req: SwarmRequest
    children: list[Child] = field(default_factory=list)
    agents: dict[str, Child] = field(default_factory=dict)
    simhub: Child | None = None
    viewer: Child | None = None
    live_server: int | None = None  # pid of the live web viewer (--rerun serve)
    interrupted: list[int] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    dead: set[str] = field(default_factory=set)
    router: Child | None = None
    aborted: bool = False  # the router died: everything is stopped at once
    agent_argv: dict[str, list[str]] = field(default_factory=dict)
    simhub_argv: list[str] = field(default_factory=list)
    restarts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        req = self.req
        cfg = req.config
        self.team = cfg.team
        self.keys = Keys(req.team_name)
        self.out = req.out_dir
        self.logs = self.out / "logs"
        self.scenario_path = self.out / "scenario.json"
        self.recording = self.out / "recording.rrd" if req.rerun != "none" else None
        self.topology, security = plan_network(self.team, req.router, self.recording is not None, self.out,
                                               self.keys, req.insecure)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.reply_timeout_s = req.reply_timeout_s
        if req.mode == REALTIME and self.reply_timeout_s is None:
            self.reply_timeout_s = 0.5 * cfg.dt_s / req.speed
        self.collector = Collector(self.keys, self.team, cfg.steps)
        self.record: dict[str, Any] = {
            "command": list(req.command),
            "scenario": req.scenario_name,
            "mode": req.mode,
            "speed": req.speed,
            "seed": req.seed,
            "team": list(self.team),
            "key_prefix": self.keys.prefix,
            "zenoh": {
                "topology": "router" if req.router else "peer-mesh",
                "connect_endpoints_for_clients": self.topology.client_endpoints,
                "multicast_scouting": False,
            },
            "config": cfg.to_dict(),
            "security": security,
            "injected_faults": asdict(req.faults) if req.faults else None,
            "restart": req.restart,
            "rerun": req.rerun,
            "recording": str(self.recording) if self.recording else None,
            "processes": {},
        }

    # --- phase 1 -----------------------------------------------------------

    def start_router(self) -> None:
        self.router = start_router(self.topology, self.logs, self.env)
        if self.router is not None:
            self.children.append(self.router)

    def start_viewer(self, session: Any, run: argv_of.RunArgs) -> None:
        if self.recording is None:
            return
        assert self.topology.viewer is not None
        connect_url = live_sink(self.req.rerun, self.req.rerun_connect_url)
        serve_info = self.out / SERVE_INFO if self.req.rerun == "serve" else None
        recording_id = f"{self.keys.prefix}/seed-{self.req.seed}/{uuid.uuid4()}"
        argv = argv_of.viewer_argv(run, self.recording, recording_id, self.out / "viewer.json", self.topology.viewer,
                                   connect_url, serve_info, self.req.rerun_keep_chunks)
        self.viewer = start_viewer(session, self.keys.alive_observer("viewer"), argv, self.logs, self.env,
                                   lambda: bool(self.interrupted))
        self.children.append(self.viewer)
        if serve_info is not None:
            self.live_server = note_live_server(serve_info, self.record)

    def start_team(self, run: argv_of.RunArgs) -> None:
        req = self.req
        self.simhub_argv = argv_of.simhub_argv(run, req.mode, req.speed, req.startup_timeout_s, req.barrier_timeout_s,
                                               self.out / "simhub.json", self.topology.simhub)
        self.simhub = spawn("simhub", self.simhub_argv, self.logs, self.env)
        self.children.append(self.simhub)
        for rid in self.team:
            argv = argv_of.agent_argv(run, rid, self.out / "agents" / f"{rid}.json", self.topology.agents[rid],
                                      self.reply_timeout_s, req.faults)
            if req.restart:
                argv += ["--persist", str(self._belief_file(rid))]
            self.agent_argv[rid] = argv
            self.agents[rid] = spawn(f"agent-{rid}", argv, self.logs, self.env)
            self.children.append(self.agents[rid])
        self.record["processes"].update({c.name: c.popen.pid for c in self.children})
        write_json(self.out / "run.json", self.record)
        _say(f"started {'router, ' if self.topology.router else ''}simhub and {len(self.team)} agents "
             f"({req.mode}{'' if req.mode == LOCKSTEP else f', speed {req.speed:g}'}); logs in {self.logs}")

    # --- phase 2 -----------------------------------------------------------

    def _belief_file(self, rid: str) -> Path:
        return self.out / "agents" / f"{rid}.belief.json"

    def _restart(self, rid: str, c: Child) -> None:
        """``--restart``: the dead agent again, from its last persisted belief; it rejoins."""
        n = self.restarts[rid] = self.restarts.get(rid, 0) + 1
        step = self.collector.progress_step({rid}) + 1
        _say(f"agent {rid} died ({c.how_it_ended()}) near step {step}; restarting it from its last belief ({n})")
        c.expected_exit = c.reaped = True
        self.children.remove(c)
        argv = self.agent_argv[rid] + (["--resume", str(self._belief_file(rid))]
                                       if self._belief_file(rid).exists() else [])
        self.agents[rid] = spawn(f"agent-{rid}.restart{n}", argv, self.logs, self.env)
        self.children.append(self.agents[rid])
        self.record["processes"][f"agent-{rid}"] = self.agents[rid].popen.pid
        write_json(self.out / "run.json", self.record)

    def _restart_router(self) -> None:
        """``--restart``: the router again, on its endpoint; everyone reconnects and rejoins."""
        assert self.router is not None
        n = self.restarts["router"] = self.restarts.get("router", 0) + 1
        _say(f"the router died ({self.router.how_it_ended()}); restarting it ({n})")
        self.router.reaped = True
        self.children.remove(self.router)
        self.router = start_router(self.topology, self.logs, self.env, name=f"router.restart{n}")
        assert self.router is not None
        self.children.append(self.router)
        self.record["processes"]["router"] = self.router.popen.pid
        write_json(self.out / "run.json", self.record)

    def _restart_simhub(self) -> None:
        """``--restart``: the simhub again, on its endpoint. It computes the world
        again up to the newest step an agent estimated, sends each agent the
        odometry it missed, and goes on from the next step."""
        assert self.simhub is not None
        n = self.restarts["simhub"] = self.restarts.get("simhub", 0) + 1
        last = self.collector.newest_step()
        _say(f"the simhub died ({self.simhub.how_it_ended()}) after step {last}; restarting it ({n})")
        self.simhub.reaped = True
        self.children.remove(self.simhub)
        argv = self.simhub_argv + (["--resume-after-step", str(last)] if last >= 0 else [])
        self.simhub = spawn(f"simhub.restart{n}", argv, self.logs, self.env)
        self.children.append(self.simhub)
        self.record["processes"]["simhub"] = self.simhub.popen.pid
        write_json(self.out / "run.json", self.record)

    def _note_dead_agents(self) -> None:
        for rid, c in list(self.agents.items()):
            code = c.popen.poll()
            if (code not in (None, 0) and self.req.restart and rid not in self.dead
                    and self.restarts.get(rid, 0) < MAX_RESTARTS):
                self._restart(rid, c)
                continue
            # Exit code 0 is an agent leaving after the simhub: not a death.
            if code not in (None, 0) and rid not in self.dead:
                self.dead.add(rid)
                msg = f"agent {rid} died ({c.how_it_ended()}) near step {self.collector.progress_step({rid}) + 1}"
                self.failures.append(msg)
                _say(msg + (f"; last log lines:\n{c.tail()}" if code > 0 else ""))

    def _write_status(self, step: int, done: bool = False) -> None:
        write_json(self.out / "status.json", {"step": step, "dead": sorted(self.dead), "done": done,
                                              "interrupted": bool(self.interrupted)})

    def supervise(self, bar: Progress) -> int:
        """Until the simhub exits (or a signal, or the team fails before it
        starts): watch for dead agents, advance the progress bar, keep
        status.json fresh. Returns the last step every live agent finished."""
        assert self.simhub is not None
        shown = -1
        last_status = 0.0
        team = set(self.team)
        while not self.interrupted:
            if (why := router_failure(self.router)) is not None:
                if self.req.restart and self.restarts.get("router", 0) < MAX_RESTARTS:
                    self._restart_router()
                    continue
                self.failures.append(why.split(";")[0])
                _say(why)
                self.aborted = True
                break
            self._note_dead_agents()
            if self.dead and (self.collector.progress_step(team) < 0 and not self.collector.any_estimate()
                              or self.dead == team):
                _say("every agent died; stopping" if self.dead == team and self.collector.any_estimate() else
                     "an agent failed before the run started; stopping")
                break
            step = self.collector.progress_step(team - self.dead)
            if step > shown:
                bar.advance(step - shown)
                shown = step
            now = time.monotonic()
            if now - last_status > _STATUS_EVERY_S:
                self._write_status(step)
                last_status = now
            if self.simhub.popen.poll() is not None:
                # Killed (a signal): started again. An exit code is its own verdict (the
                # team never came up, or went silent), which a new simhub would only repeat.
                if (self.req.restart and self.simhub.popen.returncode < 0
                        and self.restarts.get("simhub", 0) < MAX_RESTARTS):
                    self._restart_simhub()
                    continue
                self.simhub.expected_exit = True
                if self.simhub.popen.returncode != 0:
                    self.failures.append(f"simhub failed ({self.simhub.how_it_ended()})")
                    _say(self.failures[-1] + f"; last log lines:\n{self.simhub.tail()}")
                break
            time.sleep(0.05)
        if self.interrupted:
            _say(f"{signal.Signals(self.interrupted[0]).name}: stopping every process")
        return shown

    # --- phase 3 -----------------------------------------------------------

    def wind_down(self, bar: Progress, shown: int) -> None:
        """Let the last estimates arrive, let the agents leave (stop those that
        do not), and let the viewer finish its recording. Interrupted: stop them all at once."""
        if self.interrupted or self.aborted:
            stop_at_once(self.children)
            return
        live = set(self.team) - self.dead
        end = time.monotonic() + _LAST_ESTIMATES_S
        while (time.monotonic() < end and self.collector.progress_step(live) < self.req.config.steps - 1
               and not self.interrupted):
            time.sleep(0.02)
        final = self.collector.progress_step(live)
        if final > shown:
            bar.advance(final - shown)
        self._write_status(final, done=True)
        agents_alive = [c for c in self.agents.values() if c.popen.poll() is None]
        end = time.monotonic() + _AGENTS_LEAVE_S
        while agents_alive and time.monotonic() < end and not self.interrupted:
            time.sleep(0.02)
            agents_alive = [c for c in agents_alive if c.popen.poll() is None]
        for rid, c in self.agents.items():
            c.expected_exit = True
            if c.popen.poll() not in (None, 0) and rid not in self.dead:
                self.failures.append(f"{c.name} exited with {c.popen.returncode} at the end")
        stop_children(agents_alive)
        for c in agents_alive:
            if c.popen.returncode not in (0, -signal.SIGTERM):
                self.failures.append(f"{c.name} exited with {c.popen.returncode} when stopped")
        finish_viewer(self.viewer, self.failures, interrupted=lambda: bool(self.interrupted))

    def stop_all(self) -> None:
        stop_children(self.children)
        stop_live_sink(self.live_server)

    # --- phase 4 -----------------------------------------------------------

    def finish(self) -> int:
        """Write the run folder, print the summary, return the exit code."""
        cfg = self.req.config
        # Stopped early: the run folder holds the steps that were run, not the ones planned.
        steps = self.collector.truncate() if self.interrupted or self.aborted else cfg.steps
        self.collector.finalize(cfg.schedule(self.req.seed))
        if not self.interrupted and not self.aborted:
            rejoined = set((read_json(self.out / "simhub.json") or {}).get("rejoined", []))
            for r, n in self.collector.missing_of_survivors(self.dead | rejoined).items():
                self.failures.append(f"agent {r} is missing {n} of {cfg.steps} estimates")
        stamps_s = (np.arange(steps) + 1) * cfg.dt_s
        self.record["restarts"] = dict(self.restarts)
        summary = summarize_run(self.out, self.collector, stamps_s, self.req.seed, self.record, self.failures,
                                bool(self.interrupted), self.req.tap, self.req.plots)
        if not self.interrupted:
            print(markdown_table(summary["methods"], 1), end="")
            t = summary["transport"]
            which, lat = next(((name, t[k]) for k, name in HEADLINE_LATENCIES if t[k]["n"]),
                              ("in-agent", t["in_agent_latency_ms"]))
            print(f"transport: {t['inter_agent_messages']} inter-agent messages ({t['inter_agent_bytes']} B) for "
                  f"{t['detections']} detections; {which} latency ({self.req.mode}) p50 {_ms(lat['p50'])}, "
                  f"p99 {_ms(lat['p99'])}")
            print(f"run folder: {self.out}")
        for f in self.failures + summary["warnings"]:
            _say(f)
        if self.interrupted:
            return 130 if self.interrupted[0] == signal.SIGINT else 143
        return 1 if self.failures else 0


def run_swarm(req: SwarmRequest) -> int:
    """Run the whole team; write the run folder; return the exit code."""
    req.out_dir.mkdir(parents=True, exist_ok=True)
    clear_swarm_folder(req.out_dir)
    run = SwarmRun(req)
    write_json(run.scenario_path, req.config.to_dict())

    def on_signal(signum: int, _frame: Any) -> None:
        run.interrupted.append(signum)

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        run.start_router()
        with open_session(run.topology.launcher) as session:
            subs = run.collector.subscribe(session, req.tap)
            # Declared after our subscribers: the others wait for it, so no estimate is missed.
            token = session.liveliness().declare_token(run.keys.alive_observer("launcher"))
            observers = ("launcher", "viewer") if run.recording is not None else ("launcher",)
            args = argv_of.RunArgs(run.scenario_path, req.seed, req.team_name, observers)
            run.start_viewer(session, args)
            if not run.interrupted:  # a signal during the viewer's start: start no more
                run.start_team(args)
                bar = Progress(req.config.steps, "steps", enabled=req.progress)
                shown = run.supervise(bar)
                run.wind_down(bar, shown)
            for s in subs:
                s.undeclare()
            token.undeclare()
    finally:
        run.stop_all()
        for s, h in old_handlers.items():
            signal.signal(s, h)
    return run.finish()
