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

import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from protocol.keys import Keys
from protocol.session import ZenohOptions, open_session
from simhub.config import ScenarioConfig
from swarmloc.eval.progress import Progress
from swarmloc.eval.report import clear_outputs, markdown_table, write_json
from swarmloc.launch.collector import Collector
from swarmloc.launch.outputs import read_json, summarize_run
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


def run_collect(req: CollectRequest) -> int:
    """Record a run of a team started elsewhere; write its folder; return the exit code."""
    import zenoh

    cfg = req.config
    keys = Keys(req.team_name)
    out = req.out_dir
    out.mkdir(parents=True, exist_ok=True)
    clear_outputs(out, _EARLIER)
    for report in (out / "agents").glob("*.json"):
        report.unlink()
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
