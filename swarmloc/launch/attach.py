"""``swarmloc collect``: the launcher's record of a team it did not start.

In a compose demo, or across hosts, someone else starts the router, the
simhub, the agents and the viewer. ``collect`` joins the team as the
launcher would (its role, and so its certificate, is ``launcher``),
records every estimate and truth from the start (the simhub waits for its
token, with ``--observers launcher``), and when the simhub has ended the
run writes the same run folder as ``swarmloc swarm``: summary.json,
summary.md, the CSVs. The agents' and the viewer's report files are read
from the folder if they write there. The exit code is the run's: 0, or 1
if the simhub never came or failed, or an agent's estimates are missing.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from protocol.keys import Keys
from protocol.session import ZenohOptions, open_session
from simhub.config import ScenarioConfig
from swarmloc.eval.plots import plot_tracks
from swarmloc.eval.progress import Progress
from swarmloc.eval.report import clear_outputs, markdown_table, write_json
from swarmloc.eval.tum import write_tum
from swarmloc.launch.collector import Collector, EstimateLog, write_estimates_csv
from swarmloc.launch.outputs import draw_plots, read_json, summarize_run
from swarmloc.launch.team import VIEWER_STALL_S, VIEWER_STATUS, wait_while_progressing

# After the simhub has gone: how long the last estimates may take, and the
# agents' report files to appear in a shared folder.
_LAST_ESTIMATES_S = 2.0
_REPORTS_S = 10.0
# What an earlier run left in the folder that would pass for this one's: the other
# processes' reports (they write theirs only at the end), and what collect itself
# writes. Not the viewer's recording, nor a security/ folder, which the team's other
# processes may be writing or reading in the same folder already.
_EARLIER = ("simhub.json", "viewer.json", VIEWER_STATUS, "summary.json", "summary.md", "run.json", "truth.csv",
            "transport_per_step.csv", "estimates", "plots")


def _say(text: str) -> None:
    print(f"collect: {text}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class CollectRequest:
    config: ScenarioConfig
    seed: int
    out_dir: Path
    zenoh: ZenohOptions
    team_name: str
    mode: str
    speed: float = 1.0
    scenario_name: str = "paper"
    startup_timeout_s: float = 120.0
    progress: bool = True
    command: tuple[str, ...] = ()
    plots: bool = True  # plots/ in the run folder


@dataclass
class _Presence:
    """The simhub's and the viewer's liveliness, as callbacks report it."""

    simhub_up: bool = False
    simhub_gone: bool = False
    viewer_seen: bool = False
    interrupted: list[int] = field(default_factory=list)


def _until(done: Callable[[], bool], timeout_s: float, interrupted: Callable[[], bool]) -> bool:
    deadline = time.monotonic() + timeout_s
    while not done():
        if interrupted() or time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def _clear_earlier(out: Path, *also: str) -> None:
    """What an earlier run left in ``out`` (_EARLIER, the agents' reports, and ``also``)."""
    clear_outputs(out, (*_EARLIER, *also))
    for report in (out / "agents").glob("*.json"):
        report.unlink()


def run_collect(req: CollectRequest) -> int:
    """Record a run of a team started elsewhere; write its folder; return the exit code."""
    import zenoh

    cfg = req.config
    keys = Keys(req.team_name)
    out = req.out_dir
    out.mkdir(parents=True, exist_ok=True)
    _clear_earlier(out)
    write_json(out / "scenario.json", cfg.to_dict())
    seen = _Presence()
    handlers = {s: signal.signal(s, lambda signum, _f: seen.interrupted.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    interrupted = lambda: bool(seen.interrupted)  # noqa: E731

    def on_simhub(sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            seen.simhub_gone = seen.simhub_up
        else:
            seen.simhub_up = True

    def on_observer(sample: Any) -> None:
        if sample.kind != zenoh.SampleKind.DELETE and str(sample.key_expr).endswith("/viewer"):
            seen.viewer_seen = True

    collector = Collector(keys, cfg.team, cfg.steps)
    failures: list[str] = []
    try:
        with open_session(req.zenoh) as session:
            subs = collector.subscribe(session, False)
            subs += [session.liveliness().declare_subscriber(keys.alive_simhub, on_simhub, history=True),
                     session.liveliness().declare_subscriber(keys.all_alive_observers, on_observer, history=True)]
            # After our subscribers: the simhub waits for this token, so no estimate is missed.
            token = session.liveliness().declare_token(keys.alive_observer("launcher"))
            _say(f"recording team {keys.prefix} ({len(cfg.team)} robots, {cfg.steps} steps) into {out}")
            if not _until(lambda: seen.simhub_up, req.startup_timeout_s, interrupted) and not interrupted():
                failures.append(f"no simhub came within {req.startup_timeout_s:g} s")
            bar = Progress(cfg.steps, "steps", enabled=req.progress and not failures)
            shown = -1
            while not failures and not seen.simhub_gone and not interrupted():
                step = collector.progress_step(set(cfg.team))
                if step > shown:
                    bar.advance(step - shown)
                    shown = step
                time.sleep(0.05)
            if not interrupted():
                _until(lambda: collector.progress_step(set(cfg.team)) >= cfg.steps - 1, _LAST_ESTIMATES_S, interrupted)
            token.undeclare()
            for s in subs:
                s.undeclare()
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    if not seen.simhub_up and not interrupted():  # nothing ran: nothing to summarize
        for f in failures:
            _say(f)
        return 1
    if not failures and not interrupted():
        _until(lambda: all((out / "agents" / f"{r}.json").exists() for r in cfg.team), _REPORTS_S, interrupted)
        if seen.viewer_seen:  # its recording is compacted once the run is over: wait while it gets on
            if not wait_while_progressing(out / VIEWER_STATUS, lambda: (out / "viewer.json").exists(),
                                          VIEWER_STALL_S, interrupted):
                failures.append(f"the viewer made no progress with its recording for {VIEWER_STALL_S:g} s")
        if read_json(out / "simhub.json") is None:
            failures.append("the simhub wrote no report (simhub.json): it failed, or writes elsewhere")
    steps = collector.truncate() if interrupted() else cfg.steps
    collector.finalize(cfg.schedule(req.seed))
    if not interrupted() and not failures:
        for r, n in collector.missing_of_survivors(set()).items():
            failures.append(f"agent {r} is missing {n} of {cfg.steps} estimates")
    record = {"command": list(req.command), "scenario": req.scenario_name, "mode": req.mode, "speed": req.speed,
              "seed": req.seed, "team": list(cfg.team), "key_prefix": keys.prefix, "collected": True,
              "zenoh": {"mode": req.zenoh.mode, "connect": list(req.zenoh.connect), "config_file":
                        str(req.zenoh.config_file) if req.zenoh.config_file else None},
              "config": cfg.to_dict()}
    summary = summarize_run(out, collector, (np.arange(steps) + 1) * cfg.dt_s, req.seed, record, failures,
                            interrupted(), False, req.plots, "collect")
    if not interrupted():
        print(markdown_table(summary["methods"], 1), end="")
        print(f"run folder: {out}")
    for f in failures + summary["warnings"]:
        _say(f)
    if interrupted():
        return 130 if seen.interrupted[0] == signal.SIGINT else 143
    return 1 if failures else 0


# --- a live team: time-stamped agents, no simhub, no truth ---------------------------------------

_STATUS_EVERY_S = 10.0


@dataclass(frozen=True)
class LiveCollectRequest:
    team: tuple[str, ...]
    out_dir: Path
    zenoh: ZenohOptions
    team_name: str
    startup_timeout_s: float = 120.0
    progress: bool = True  # a status line every 10 s
    command: tuple[str, ...] = ()
    plots: bool = True


def track_of(rows: list[tuple]) -> np.ndarray:
    """One robot's estimates, as EstimateLog keeps them, in stamp order: rows of
    (stamp_s, x_m, y_m, yaw_rad, position std in m)."""
    out = np.array([(stamp, x, y, yaw, math.sqrt(max(c[0] + c[4], 0.0))) for _, stamp, x, y, yaw, c in rows],
                   dtype=float).reshape(-1, 5)
    return out[np.argsort(out[:, 0], kind="stable")]


def track_summary(track: np.ndarray) -> dict[str, Any]:
    """What a robot's track says without truth: how many estimates, over which
    stamps, how far it went, and where it ended and how sure it was."""
    if not len(track):
        return {"estimates": 0}
    steps_m = np.hypot(np.diff(track[:, 1]), np.diff(track[:, 2]))
    last = track[-1]
    return {"estimates": len(track), "first_stamp_s": float(track[0, 0]), "last_stamp_s": float(last[0]),
            "path_length_m": float(steps_m.sum()), "last_pose": [float(v) for v in last[1:4]],
            "last_position_std_m": float(last[4]), "median_position_std_m": float(np.median(track[:, 4]))}


def _tracks_table(robots: dict[str, dict[str, Any]]) -> str:
    lines = ["| robot | estimates | stamps [s] | path [m] | last x, y [m] | position std, last / median [m] |",
             "|---|---|---|---|---|---|"]
    for rid, s in robots.items():
        if not s["estimates"]:
            lines.append(f"| {rid} | 0 | | | | |")
            continue
        x, y, _ = s["last_pose"]
        lines.append(f"| {rid} | {s['estimates']} | {s['first_stamp_s']:.1f} to {s['last_stamp_s']:.1f} | "
                     f"{s['path_length_m']:.2f} | {x:.3f}, {y:.3f} | "
                     f"{s['last_position_std_m']:.3f} / {s['median_position_std_m']:.3f} |")
    return "\n".join(lines) + "\n"


def run_live_collect(req: LiveCollectRequest) -> int:
    """Record the estimates of a live team (time-stamped agents fed by the robots' own
    processes) until a signal ends the recording or every agent seen has left; write
    the run folder; return the exit code: 0, or 1 if no agent or no estimate came
    (no agent: no folder either)."""
    import zenoh

    keys = Keys(req.team_name)
    out = req.out_dir
    out.mkdir(parents=True, exist_ok=True)
    _clear_earlier(out, "tum")
    estimates = EstimateLog(keys, req.team)
    alive: set[str] = set()
    seen: set[str] = set()
    stopped: list[int] = []
    lock = threading.Lock()

    def on_agent(sample: Any) -> None:
        rid = str(sample.key_expr).rsplit("/", 1)[-1]
        if rid not in req.team:
            return
        with lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                alive.discard(rid)
            else:
                alive.add(rid)
                seen.add(rid)

    handlers = {s: signal.signal(s, lambda signum, _f: stopped.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    failures: list[str] = []
    ended = "a signal"
    try:
        with open_session(req.zenoh) as session:
            subs = [estimates.subscribe(session),
                    session.liveliness().declare_subscriber(keys.all_alive_agents, on_agent, history=True)]
            token = session.liveliness().declare_token(keys.alive_observer("launcher"))
            _say(f"recording the live team {keys.prefix} ({', '.join(req.team)}) into {out}; Ctrl-C ends it")
            if not _until(lambda: bool(seen), req.startup_timeout_s, lambda: bool(stopped)) and not stopped:
                failures.append(f"no agent of team {keys.prefix} came within {req.startup_timeout_s:g} s")
            next_status_s = time.monotonic() + _STATUS_EVERY_S
            all_said = False
            while not failures and not stopped:
                with lock:
                    gone = bool(seen) and not alive
                    all_up = len(seen) == len(req.team)
                if all_up and not all_said:
                    all_said = True
                    _say(f"the agents of all {len(req.team)} robots are up")
                if gone:
                    ended = "every agent left"
                    break
                if req.progress and time.monotonic() >= next_status_s:
                    next_status_s += _STATUS_EVERY_S
                    with estimates.lock:
                        n = sum(len(r) for r in estimates.rows.values())
                    _say(f"{n} estimates from {len(seen)} of {len(req.team)} robots, the newest stamped "
                         f"{estimates.latest_stamp_s:.1f} s")
                time.sleep(0.1)
            token.undeclare()
            for s in subs:
                s.undeclare()
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    if not seen:  # nothing ran: nothing to summarize
        for f in failures:
            _say(f)
        return 1
    with estimates.lock:
        rows = {rid: list(r) for rid, r in estimates.rows.items()}
    tracks = {rid: track_of(rows[rid]) for rid in req.team}
    robots = {rid: track_summary(tracks[rid]) for rid in req.team}
    if not failures and not any(len(t) for t in tracks.values()):
        failures.append(f"no estimate came from team {keys.prefix}")
    (out / "estimates").mkdir(exist_ok=True)
    (out / "tum").mkdir(exist_ok=True)
    for rid in req.team:
        write_estimates_csv(out / "estimates" / f"{rid}.csv", rows[rid])
        write_tum(out / "tum" / f"{rid}.txt", tracks[rid][:, 0], tracks[rid][:, 1:4])
    agents = {rid: read_json(out / "agents" / f"{rid}.json") for rid in req.team}
    summary = {"source": "live", "team": list(req.team), "key_prefix": keys.prefix, "ended": ended,
               "robots": robots, "agents": agents, "rejected": estimates.rejected, "failures": failures}
    write_json(out / "summary.json", summary)
    table = _tracks_table(robots)
    (out / "summary.md").write_text(f"A live team ({keys.prefix}), recorded until {ended}. No truth: the "
                                    f"estimates as the agents published them.\n\n{table}")
    write_json(out / "run.json", {"command": list(req.command), "source": "live", "team": list(req.team),
                                  "key_prefix": keys.prefix, "collected": True, "failures": failures,
                                  "zenoh": {"mode": req.zenoh.mode, "connect": list(req.zenoh.connect),
                                            "config_file": str(req.zenoh.config_file) if req.zenoh.config_file
                                            else None}})
    if req.plots and any(len(t) for t in tracks.values()):
        draw_plots("collect", lambda: plot_tracks(out / "plots" / "tracks.png",
                                                  {rid: t[:, [0, 1, 2, 4]] for rid, t in tracks.items()}))
    print(table, end="")
    print(f"run folder: {out}")
    for f in failures:
        _say(f)
    return 1 if failures else 0
