"""The ``swarmloc`` command line. argparse lives here only.

Known errors become one line on stderr and exit code 1, not a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn, Sequence

from agent.anchors import ANCHOR_POLICIES
from agent.fusion import PAIRWISE, TIMESTAMPED_ONLY, anchors_refused
from protocol.ids import SIMHUB, IdError, validate_robot_id, validate_team
from protocol.security import ROUTER, SecurityError
from protocol.keys import DEFAULT_TEAM
from protocol.session import MODES, NetError, ZenohOptions
from simhub.config import (
    DEFAULT_BARRIER_TIMEOUT_S,
    DEFAULT_STARTUP_TIMEOUT_S,
    LOCKSTEP,
    REALTIME,
    SCENARIOS,
    ConfigError,
    ScenarioConfig,
    check_settings,
    config_from_mapping,
    read_config_file,
)
from swarmloc import __version__
from swarmloc.eval.catalog import METHODS, parse_methods
from swarmloc.launch import RERUN_MODES
from swarmloc.viz.web import DEFAULT_RERUN_URL

if TYPE_CHECKING:
    from agent.timed import TimedSettings
    from simhub.replay import ReplayConfig
    from swarmloc.launch.logswarm import LogSwarmRequest

EXIT_USAGE = 1
MAX_SWEEP_VALUES = 1000
# Where a swarm's scenario differs from the named scenario's defaults. DE-EKF
# agents use no landmarks: unless asked for, the swarm's world has none,
# which spares their messages. Motion and robot detections draw from their
# own random streams, so they are the same either way.
SWARM_DEFAULTS = {"landmarks": "none"}


class CliError(Exception):
    """A mistake on the command line or in its inputs: one line, exit 1."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def parse_seeds(text: str) -> tuple[int, ...]:
    """'3' -> (3,), '0:10' -> 0..9, '1,4,7' -> (1, 4, 7)."""
    try:
        if ":" in text:
            start_s, stop_s = text.split(":")
            start, stop = int(start_s), int(stop_s)
            if stop <= start:
                raise CliError(f"--seeds {text!r}: the range START:STOP needs STOP > START")
            seeds = tuple(range(start, stop))
        else:
            seeds = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise CliError(f"--seeds {text!r}: use N, START:STOP or N,M,...") from None
    if any(s < 0 for s in seeds):
        raise CliError(f"--seeds {text!r}: seeds must be >= 0")
    if len(set(seeds)) != len(seeds):
        raise CliError(f"--seeds {text!r}: a seed is listed twice")
    return seeds


def parse_sweep(text: str) -> tuple[float, ...]:
    """'0.1:1.0:0.1' -> 0.1, 0.2, ..., 1.0 (the stop is included)."""
    try:
        start, stop, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise CliError(f"--sweep-p {text!r}: use START:STOP:STEP, e.g. 0.1:1.0:0.1") from None
    if not (0.0 <= start <= stop <= 1.0) or not (step > 0 and math.isfinite(step)):
        raise CliError(f"--sweep-p {text!r}: need 0 <= START <= STOP <= 1 and a finite STEP > 0")
    if (stop - start) / step > MAX_SWEEP_VALUES:
        raise CliError(f"--sweep-p {text!r}: more than {MAX_SWEEP_VALUES} values of p")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    return tuple(round(start + k * step, 10) for k in range(n))


def _flag(setting: str) -> str:
    return "--" + setting.replace("_", "-")


def _add_scenario_flags(parser: argparse.ArgumentParser, only: Sequence[str] | None = None,
                        overrides: dict[str, object] | None = None) -> None:
    """One flag per scenario setting; ``overrides``: this command's own defaults."""
    group = parser.add_argument_group("scenario (defaults: the paper's experiment; a --config file overrides them, flags override both)")
    group.add_argument("--scenario", choices=sorted(SCENARIOS), default="paper", help="named scenario (default: paper)")
    group.add_argument("--config", type=Path, metavar="FILE.json",
                       help="JSON object of scenario settings, e.g. {\"robots\": 8}, or a run's config.json")
    parser.set_defaults(scenario_overrides=dict(overrides or {}))
    defaults = ScenarioConfig()
    for f in dataclasses.fields(ScenarioConfig):
        if only is not None and f.name not in only:
            continue
        meta = f.metadata
        default = (overrides or {}).get(f.name, getattr(defaults, f.name))
        shown = "r1..rN" if f.name == "robot_ids" else default
        unit = f" [{meta['unit']}]" if meta.get("unit") else ""
        kind = type(default)
        group.add_argument(
            "--" + f.name.replace("_", "-"),
            dest="cfg_" + f.name,
            type=_finite_float if kind is float else kind,
            choices=meta.get("choices"),
            default=None,
            metavar=("NAME,..." if f.name == "robot_ids" else kind.__name__.upper()) if not meta.get("choices") else None,
            help=f"{meta['help']}{unit} (default: {shown})".replace("%", "%%"),
        )


def _add_fault_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("fault injection on inter-agent messages (real time only; default: none)")
    g.add_argument("--inject-loss", type=_finite_float, default=0.0, metavar="FRACTION",
                   help="drop this fraction of the belief requests, replies and anchors an agent sends")
    g.add_argument("--inject-delay-ms", type=_finite_float, default=0.0, metavar="MS",
                   help="delay every one kept by this much")
    g.add_argument("--inject-reorder", type=_finite_float, default=0.0, metavar="FRACTION",
                   help="hold this fraction back 10 ms, so that later ones overtake them")


def _faults(args: argparse.Namespace, realtime: bool, seed: int):
    """The --inject-* settings, or None; real time only (lockstep would wait for a lost message)."""
    from agent.faults import FaultError, FaultSettings

    try:
        faults = FaultSettings(args.inject_loss, args.inject_delay_ms / 1000.0, args.inject_reorder, seed)
    except FaultError as exc:
        raise CliError(f"--inject-*: {exc}") from None
    if faults.active and not realtime:
        raise CliError("fault injection needs real time (--realtime, or an agent with --reply-timeout-s): "
                       "in lockstep a lost message would be waited for")
    return faults if faults.active else None


def add_zenoh_args(parser: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    """The Zenoh flags every process takes (the zenoh-python examples' set)."""
    g = parser.add_argument_group("zenoh (defaults: loopback only, multicast scouting off)")
    g.add_argument("--mode", choices=MODES, default=None,
                   help=f"zenoh session mode (default: {default_mode}, or the --zenoh-config file's)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; default: a free loopback port)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--zenoh-config", type=Path, metavar="FILE.json5",
                   help="a zenoh config file; --mode, --listen and --connect override it")
    g.add_argument("--allow-remote", action="store_true",
                   help="allow listening on addresses other than loopback (multi-host use)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="swarmloc",
        description="Decentralized cooperative localization of robot teams (Han et al., DE-EKF).",
    )
    parser.add_argument("--version", action="version", version=f"swarmloc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    swarm = sub.add_parser(
        "swarm",
        help="run a whole team: simhub and one agent process per robot over Zenoh, with a run folder",
        description=(
            "Start the simhub and N agent processes (and a Zenoh router with --router), supervise them, "
            "and write a run folder: run.json, summary.json (methods.de-ekf, or de-<rule> with --fusion, and a "
            "transport section), estimates/de-<rule>.csv, truth.csv, transport_per_step.csv, plots/ (not with "
            "--no-plots), agents/<id>.json and logs/. With --fusion pairwise, which corrects both robots of a "
            "detection, the scenario is written "
            "into the run folder as a log (log/, filter.json, scenario.json) and replayed through time-stamped "
            "agents, and the run folder is the one --source writes: estimates/<robot>.csv and tum/<method>/<robot>.txt "
            "in place of estimates/de-<rule>.csv and truth.csv, and no transport_per_step.csv."
        ),
    )
    _add_run_mode_flags(swarm)
    swarm.add_argument("--seed", type=int, help="seed of the world and of the stationary schedule (default: 0)")
    swarm.add_argument("--out", type=Path, metavar="DIR", help="run folder to write (default: runs/swarm-<time>)")
    swarm.add_argument("--force", action="store_true", help="overwrite a run folder that already holds a summary")
    swarm.add_argument("--router", action="store_true",
                       help="run a Zenoh router and make every process its client (for many agents)")
    swarm.add_argument("--rerun", choices=RERUN_MODES, default="none",
                       help="save: the viewer writes recording.rrd into the run folder; serve: also serve it live "
                            "in a web viewer on 127.0.0.1 (the URL is printed); connect: also stream to a native "
                            f"viewer at {DEFAULT_RERUN_URL} (default: none)")
    swarm.add_argument("--rerun-keep-chunks", action="store_true",
                       help="leave recording.rrd as the viewer wrote it, thousands of small chunks, instead of "
                            "compacting it at the end (it then loads many times slower; for comparisons)")
    swarm.add_argument("--team", default=DEFAULT_TEAM, help=f"team name, the second level of every key (default: {DEFAULT_TEAM})")
    swarm.add_argument("--reply-timeout-s", type=_finite_float, metavar="S",
                       help="real time: skip a partner's reply after this long (default: half a step; "
                            "0.5 s on time-stamped agents, with --source or --fusion pairwise)")
    swarm.add_argument("--startup-timeout-s", type=_finite_float, default=DEFAULT_STARTUP_TIMEOUT_S, metavar="S",
                       help=f"give up if the agents are not all up after this long (default: {DEFAULT_STARTUP_TIMEOUT_S:g})")
    swarm.add_argument("--barrier-timeout-s", type=_finite_float, default=DEFAULT_BARRIER_TIMEOUT_S, metavar="S",
                       help=f"lockstep: drop an agent that is silent for this long (default: {DEFAULT_BARRIER_TIMEOUT_S:g})")
    _add_fault_flags(swarm)
    swarm.add_argument("--restart", action="store_true",
                       help="start a process that dies again (up to 3 times each): an agent from the belief it "
                            "persists once a second (it rejoins the running team, and its track has a gap); the "
                            "router on its endpoint; a simhub killed by a signal from the newest step estimated")
    swarm.add_argument("--insecure", action="store_true",
                       help="plain TCP with no certificates and no access control (default: every link is mutual "
                            "TLS with a CA made for this run, and each process may publish only its own keys)")
    swarm.add_argument("--quiet", action="store_true", help="no progress bar")
    swarm.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    swarm.add_argument("--tap", action="store_true",
                       help="also record every detection and inter-agent message: an independent count per step "
                            "(transport_per_step.csv) and end-to-end latency; costs some CPU")
    _add_source_flags(swarm)
    _add_scenario_flags(swarm, overrides=SWARM_DEFAULTS)

    agent = sub.add_parser(
        "agent",
        help="run the EKF agent of one robot (normally started by swarm)",
        description="One robot's DE-EKF agent. It subscribes only to its own odometry and detections, "
                    "exchanges beliefs with teammates only when a detection happens, and publishes its estimate.",
    )
    agent.add_argument("--id", required=True, help="this robot's id, e.g. r1")
    agent.add_argument("--seed", type=int, default=0, help="seed of the stationary schedule (default: 0)")
    agent.add_argument("--team", default=DEFAULT_TEAM, help=f"team name (default: {DEFAULT_TEAM})")
    agent.add_argument("--reply-timeout-s", type=_finite_float, metavar="S",
                       help="skip a partner's reply after this long (real time); default: wait (lockstep)")
    agent.add_argument("--report", type=Path, metavar="FILE.json", help="write the counters here on exit")
    agent.add_argument("--status", type=Path, metavar="FILE.json",
                       help="rewrite CPU, memory and queue lengths here every 2 s while running")
    agent.add_argument("--persist", type=Path, metavar="FILE.json",
                       help="write the belief here (durably, once a second), for --resume after a crash")
    agent.add_argument("--resume", type=Path, metavar="FILE.json",
                       help="start from the belief a --persist file holds, and rejoin the running team (a file "
                            "that cannot be read as one is said, and the agent waits for a prior instead)")
    timed = agent.add_argument_group(
        "time-stamped inputs (a live robot or a replayed log; docs/protocol.md, \"Time-stamped inputs\")")
    timed.add_argument("--anchors", choices=ANCHOR_POLICIES,
                       help="take Motion and Frame inputs on the robot's own clock, with this anchor policy "
                            "(default: the simulator's steps and the paper's schedule)")
    timed.add_argument("--landmark-file", type=Path, metavar="FILE",
                       help="known landmarks: an MRCLAM Landmark_Groundtruth.dat, or JSON {\"id\": [x, y, x_std, y_std]}")
    _add_filter_config_flag(timed)
    timed.add_argument("--lockstep", action="store_true",
                       help="answer teammates only once a lockstep replay says the inputs are complete (Through); "
                            "without it, the agent runs in real time with --reply-timeout-s (default: 0.5 s)")
    _add_fault_flags(agent)
    _add_child_flags(agent)
    _add_scenario_flags(agent, only=ScenarioConfig.AGENT_SETTINGS)
    add_zenoh_args(agent)

    simhub = sub.add_parser(
        "simhub",
        help="publish the simulated world over Zenoh (normally started by swarm)",
        description="Publishes odometry, detections and truth of the scenario, step by step.",
    )
    _add_run_mode_flags(simhub)
    simhub.add_argument("--seed", type=int, default=0, help="seed of the world (default: 0)")
    simhub.add_argument("--team", default=DEFAULT_TEAM, help=f"team name (default: {DEFAULT_TEAM})")
    simhub.add_argument("--startup-timeout-s", type=_finite_float, default=DEFAULT_STARTUP_TIMEOUT_S, metavar="S",
                        help=f"give up if the agents are not all up after this long (default: {DEFAULT_STARTUP_TIMEOUT_S:g})")
    simhub.add_argument("--barrier-timeout-s", type=_finite_float, default=DEFAULT_BARRIER_TIMEOUT_S, metavar="S",
                        help=f"lockstep: drop an agent that is silent for this long (default: {DEFAULT_BARRIER_TIMEOUT_S:g})")
    simhub.add_argument("--report", type=Path, metavar="FILE.json", help="write the run's statistics here")
    simhub.add_argument("--resume-after-step", type=int, metavar="K",
                        help="take over a running team whose simhub died after publishing step K: no start-up; "
                             "each agent gets the odometry of the steps it missed, then step K+1 on "
                             "(swarm --restart uses this)")
    _add_source_flags(simhub)
    _add_child_flags(simhub)
    _add_scenario_flags(simhub)
    add_zenoh_args(simhub)

    certs = sub.add_parser(
        "certs",
        help="make a team's CA, certificates and Zenoh config files, for processes started by hand or by compose",
        description="Write a new certificate authority, one certificate per process and one Zenoh config file "
                    "per process (router.json5, simhub.json5, viewer.json5, launcher.json5, <robot>.json5) into "
                    "--out. Every link is mutual TLS, and each process may publish only its own keys. Start each "
                    "process with --zenoh-config <its file>. See docs/deployment.md, also for a CA of your own.",
    )
    certs.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write (made 0700)")
    certs.add_argument("--robot-ids", required=True, metavar="NAME,...", help="the team's robots, e.g. r1,r2,r3")
    certs.add_argument("--router", default="tls/127.0.0.1:7447", metavar="ENDPOINT",
                       help="where the router listens and the others connect (default: tls/127.0.0.1:7447)")
    certs.add_argument("--host", action="append", default=[], metavar="NAME",
                       help="another name or address the router is reached by, put in every certificate "
                            "(repeatable; the --router host and loopback are always in)")
    certs.add_argument("--team", default=DEFAULT_TEAM, help=f"team name (default: {DEFAULT_TEAM})")
    certs.add_argument("--allow-remote", action="store_true",
                       help="the router listens on every interface (as in a container), not loopback only")
    certs.add_argument("--force", action="store_true", help="overwrite a folder that already holds a CA")

    collect = sub.add_parser(
        "collect",
        help="record a team started elsewhere (compose, other hosts) and write its run folder",
        description="Join a running team as its launcher would (role launcher), record every estimate and truth "
                    "from the first step (start the simhub with --observers launcher), and when the simhub has "
                    "ended the run, write the run folder of `swarmloc swarm`: summary.json, summary.md, the "
                    "CSVs; the agents' and the viewer's reports are read from it if they write there. Give it "
                    "the scenario flags and seed the simhub has. Exit code 0, or 1 if the run failed. With "
                    "--live, a team of time-stamped agents fed by the robots themselves (no simhub, no truth): "
                    "every estimate from when it joins until Ctrl-C or until every agent has left, written as "
                    "estimates/<id>.csv, tum/<id>.txt, plots/tracks.png and a summary per robot; exit code 0, "
                    "or 1 if no estimate came.",
    )
    collect.add_argument("--out", type=Path, required=True, metavar="DIR", help="the run folder")
    collect.add_argument("--live", action="store_true",
                         help="record a live team (agent --anchors ..., fed by the robots' own processes) until "
                              "Ctrl-C; name its robots with --robot-ids")
    collect.add_argument("--seed", type=int, default=0, help="the simhub's seed (default: 0)")
    collect.add_argument("--team", default=DEFAULT_TEAM, help=f"team name (default: {DEFAULT_TEAM})")
    collect.add_argument("--startup-timeout-s", type=_finite_float, default=120.0, metavar="S",
                         help="fail if no simhub (with --live: no agent) comes within this long (default: 120)")
    collect.add_argument("--quiet", action="store_true", help="no progress bar (with --live: no status lines)")
    collect.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    collect.add_argument("--force", action="store_true", help="overwrite a run folder that already holds a summary")
    _add_run_mode_flags(collect)
    _add_scenario_flags(collect)
    add_zenoh_args(collect)

    calibrate = sub.add_parser(
        "calibrate",
        help="measure how much later than its odometry's stamps a log's robots move, against ground truth",
        description="Compare each robot's odometry, held between samples as the filter holds it, with the motion "
                    "its ground truth shows, for delays from 0 to --max-delay-s, and print the delay that matches "
                    "best over the team, with each robot's own. Calibrate on a span the evaluation does not score "
                    "(--from-s), then give the written file to sim, swarm or simhub as --filter-config. "
                    "docs/design.md gives the method.",
    )
    calibrate.add_argument("--source", required=True, metavar="mrclam:DIR", help="a log with ground truth")
    calibrate.add_argument("--from-s", type=_finite_float, default=0.0, metavar="S",
                           help="the span's start, in seconds of log time (default: 0)")
    calibrate.add_argument("--until-s", type=_finite_float, metavar="S",
                           help="the span's end (default: the end of the log's odometry)")
    calibrate.add_argument("--max-delay-s", type=_finite_float, default=1.0, metavar="S",
                           help="the largest delay tried, in steps of 0.01 s (default: 1)")
    calibrate.add_argument("--filter-config", type=Path, metavar="FILE.json",
                           help="settings to keep in the written file; its odometry_delay_s is replaced")
    calibrate.add_argument("--out", type=Path, metavar="FILE.json",
                           help="write the settings here, as a --filter-config file (default: print only)")
    calibrate.add_argument("--plot", type=Path, metavar="FILE.png",
                           help="also draw each robot's match against the delay")
    calibrate.add_argument("--force", action="store_true", help="overwrite an --out file that exists")

    health = sub.add_parser(
        "health",
        help="exit 0 if a robot's agent is up: its liveliness token is seen (a container's health check)",
        description="Open a Zenoh session, look for the agent's liveliness token (alive/agent/<id>), and exit 0 "
                    "if it is there, 1 if not within --timeout-s.",
    )
    health.add_argument("--id", required=True, help="the robot whose agent to look for")
    health.add_argument("--team", default=DEFAULT_TEAM, help=f"team name (default: {DEFAULT_TEAM})")
    health.add_argument("--timeout-s", type=_finite_float, default=3.0, metavar="S",
                        help="how long to look (default: 3)")
    add_zenoh_args(health, default_mode="client")

    router = sub.add_parser(
        "router",
        help="run a Zenoh router (a Python session in router mode)",
        description="A Zenoh router for many agents or several hosts. A team's processes reach it through "
                    "the config files `swarmloc certs` writes (--zenoh-config FILE, router.json5 for this one); "
                    "without TLS, with --mode client --connect tcp/<host>:<port>.",
    )
    add_zenoh_args(router, default_mode="router")
    router.add_argument("--config", dest="zenoh_config_alias", type=Path, metavar="FILE.json5",
                        help="same as --zenoh-config")
    router.add_argument("--exit-with-parent", action="store_true",
                        help="exit when the process that started this one goes away (set by swarm)")

    viewer = sub.add_parser(
        "viewer",
        help="subscribe to a running team and log it to Rerun (normally started by swarm --rerun save)",
        description="Logs every estimate (position, heading, 95 % ellipse, trace of the covariance), "
                    "truth and the errors to a Rerun recording. The only process that imports rerun.",
    )
    viewer.add_argument("--save", type=Path, metavar="FILE.rrd", help="write the recording here")
    viewer.add_argument("--serve", action="store_true",
                        help="also serve the stream live in a web viewer on 127.0.0.1, and print its URL")
    viewer.add_argument("--serve-ports", metavar="WEB,GRPC",
                        help="with --serve: the web viewer's port and its stream's (default: free ones); with "
                             "--allow-remote it listens on every interface, as in a container")
    viewer.add_argument("--serve-info", type=Path, metavar="FILE.json",
                        help="with --serve: write the web viewer's URL and pid here, once it is up (set by swarm)")
    viewer.add_argument("--rerun-connect", dest="rerun_connect", metavar="URL", nargs="?", const=DEFAULT_RERUN_URL,
                        help=f"stream live to a Rerun viewer at URL (default: {DEFAULT_RERUN_URL}, a native `rerun`)")
    viewer.add_argument("--status", type=Path, metavar="FILE.json",
                        help="rewrite this file every second with what has been logged (the launcher watches it)")
    viewer.add_argument("--keep-chunks", action="store_true",
                        help="leave the --save file as written instead of compacting its chunks at the end")
    viewer.add_argument("--team", default=DEFAULT_TEAM, help=f"team name (default: {DEFAULT_TEAM})")
    viewer.add_argument("--recording-id", default=None, help="Rerun recording id (default: a new one)")
    viewer.add_argument("--landmark-file", type=Path, metavar="FILE",
                        help="draw these landmarks instead of the scenario's: an MRCLAM Landmark_Groundtruth.dat, "
                             "or JSON {\"id\": [x, y, x_std, y_std]}")
    viewer.add_argument("--report", type=Path, metavar="FILE.json", help="write lag, backlog and CPU here on exit")
    _add_scenario_flags(viewer, only=("robots", "robot_ids", "landmarks", "area_width_m", "area_height_m"))
    viewer.add_argument("--exit-with-parent", action="store_true",
                        help="exit when the process that started this one goes away (set by swarm)")
    add_zenoh_args(viewer)

    view = sub.add_parser(
        "view",
        help="open a finished run's recording in the Rerun web viewer, served on 127.0.0.1",
        description="Serves RUN_DIR/recording.rrd with the Rerun web viewer on 127.0.0.1 and prints the URL.",
    )
    view.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder (or a .rrd file)")
    view.add_argument("--web-port", type=int, default=0, help="HTTP port of the web viewer (default: a free one)")

    sim = sub.add_parser(
        "sim",
        help="run a simulated scenario for the chosen methods over many seeds, in one process per seed",
        description=(
            "Simulate a scenario and compare localization methods on the same event stream: "
            "dr (dead reckoning), l-ekf (4 known landmarks), de-ekf (the paper's decentralized EKF) "
            "and c-ekf (a centralized joint EKF, the accuracy reference). Writes a run folder with "
            "config.json, summary.json, summary.md, truth.csv, estimates/<method>.csv, "
            "errors/<method>.csv and plots/*.png (with --sweep-p: the sweep's summary and its plot of error "
            "against p; with --no-csv: no .csv). With --source, a log's run folder holds config.json, summary.json, summary.md, "
            "tum/<method>/<robot>.txt (and tum/truth/, for evo) and plots/ (trajectories, errors and NEES over "
            "time)."
        ),
    )
    sim.add_argument("--seeds", help="seeds: N, START:STOP (STOP excluded) or N,M,... (default: 0:20)")
    sim.add_argument("--methods", default="all",
                     help="comma-separated subset of " + "; ".join(f"{n} ({m.summary})" for n, m in METHODS.items())
                          + "; or all (default: all)")
    sim.add_argument("--out", type=Path, metavar="DIR", help="run folder to write (default: runs/sim-<time>)")
    sim.add_argument("--force", action="store_true", help="overwrite a run folder that already holds a summary")
    sim.add_argument("--jobs", type=int, default=0, help="worker processes, one seed each (default: 0 = one per core)")
    sim.add_argument("--sweep-p", metavar="START:STOP:STEP", help="run every p in this range (stop included) and plot error against p")
    sim.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    sim.add_argument("--no-csv", action="store_true", help="skip truth.csv, estimates/ and errors/ (for runs over many seeds)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar and no table on stdout")
    sim.add_argument("--write-mrclam", type=Path, metavar="DIR",
                     help="also write the first seed's simulated run as an MRCLAM log in DIR, for --source mrclam:DIR")
    _add_source_flags(sim)
    _add_scenario_flags(sim)
    return parser


def _add_source_flags(parser: argparse.ArgumentParser) -> None:
    """Flags of a real log as the source, in place of the simulated scenario."""
    g = parser.add_argument_group("real log (replaces the simulated scenario, whose flags it then refuses)")
    g.add_argument("--source", metavar="mrclam:DIR",
                   help="replay an MRCLAM log folder (odometry, detections, truth at their own stamps)")
    g.add_argument("--anchors", choices=ANCHOR_POLICIES,
                   help="what holds the estimates to the world: landmarks (known positions), stationary (robots "
                        "truly standing still), none (robot-robot detections only; the less certain robot is "
                        "corrected), schedule (the paper's standing duties) (default: landmarks)")
    g.add_argument("--until-s", type=_finite_float, metavar="S", help="replay only the first S seconds of the log")
    g.add_argument("--blind", default="", metavar="ROBOT,...",
                   help="withhold landmark detections from these robots (they must be localized by teammates)")
    _add_filter_config_flag(g)


def _add_filter_config_flag(group: argparse._ArgumentGroup) -> None:
    from simhub.replay import FILTER_SETTINGS

    group.add_argument("--filter-config", type=Path, metavar="FILE.json",
                       help="JSON object of the time-stamped filter's noise, prior and odometry delay (swarmloc calibrate "
                            "measures the delay): " + ", ".join(FILTER_SETTINGS)
                            + " (default: the settings docs/design.md gives for MRCLAM's robots)")


def _add_child_flags(parser: argparse.ArgumentParser) -> None:
    """Flags that swarm sets on the processes it starts."""
    parser.add_argument("--observers", default="", metavar="NAME,...",
                        help="observers (e.g. launcher,viewer) whose liveliness tokens must be seen before step 0")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="exit when the process that started this one goes away (set by swarm)")


def _add_run_mode_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--lockstep", dest="run_mode", action="store_const", const=LOCKSTEP,
                   help="advance a step only when every live agent has published its estimate (default; deterministic)")
    g.add_argument("--realtime", dest="run_mode", action="store_const", const=REALTIME,
                   help="run on the wall clock at speed / dt_s steps per second")
    parser.set_defaults(run_mode=LOCKSTEP)
    parser.add_argument("--speed", type=_finite_float, default=1.0,
                        help="real time: how many times faster than the wall clock (default: 1)")


def _scenario_config(args: argparse.Namespace) -> ScenarioConfig:
    """The named scenario, then this command's own defaults, then the --config
    file, then the flags. An error names the flag, or the file, at fault."""
    from_file = read_config_file(args.config) if args.config is not None else {}
    flags = {
        f.name: getattr(args, "cfg_" + f.name)
        for f in dataclasses.fields(ScenarioConfig)
        if getattr(args, "cfg_" + f.name, None) is not None
    }
    check_settings(flags, "the command line")
    if flags.get("robot_ids") and "robots" not in flags:
        flags["robots"] = len(flags["robot_ids"].split(","))  # the names set the number, over a file's
    try:
        return config_from_mapping(SCENARIOS[args.scenario], {**args.scenario_overrides, **from_file, **flags})
    except ConfigError as exc:
        if exc.setting in flags:
            raise ConfigError(f"{_flag(exc.setting)} {exc.text}") from None
        if exc.setting is not None and exc.setting in from_file:
            raise ConfigError(f"{args.config}: {exc}") from None
        where = "the command line" + (f" and {args.config}" if from_file else "")
        raise ConfigError(f"{where}: {exc}") from None


def _check_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} exists and is not a folder")
    if (out / "summary.json").exists() and not force:
        raise CliError(f"{out} already holds a run (summary.json); pick another --out or add --force")


def _zenoh_options(args: argparse.Namespace, default_mode: str = "peer", holder: str | None = None) -> ZenohOptions:
    """The session of this command; ``holder``: who it is (a config file written for another is refused)."""
    mode = args.mode if args.mode is not None or args.zenoh_config is not None else default_mode
    try:
        return ZenohOptions(mode=mode, listen=tuple(args.listen), connect=tuple(args.connect),
                            config_file=args.zenoh_config, allow_remote=args.allow_remote, holder=holder,
                            team=getattr(args, "team", None))
    except NetError as exc:
        raise CliError(str(exc)) from None


def _session_opener(args: argparse.Namespace, default_mode: str = "peer", holder: str | None = None):
    from protocol.session import open_session

    opts = _zenoh_options(args, default_mode, holder)
    return lambda: open_session(opts)


def _keys(args: argparse.Namespace):
    from protocol.keys import Keys

    try:
        return Keys(args.team)
    except IdError as exc:
        raise CliError(f"--team: {exc}") from None


def _observers(args: argparse.Namespace) -> tuple[str, ...]:
    return tuple(o for o in args.observers.split(",") if o)


def _serve_ports(args: argparse.Namespace) -> tuple[int, int] | None:
    if args.serve_ports is None:
        return None
    if not args.serve:
        raise CliError("--serve-ports goes with --serve")
    try:
        web, grpc = (int(p) for p in args.serve_ports.split(","))
    except ValueError:
        raise CliError(f"--serve-ports must be two port numbers, WEB,GRPC; got {args.serve_ports!r}") from None
    if not (0 < web < 65536 and 0 < grpc < 65536) or web == grpc:
        raise CliError(f"--serve-ports must be two different ports in 1..65535; got {args.serve_ports!r}")
    return web, grpc


def _need_rerun(what: str) -> None:
    """Rerun comes with the ``viewer`` extra, which agents and the simhub do without."""
    import importlib.util

    if importlib.util.find_spec("rerun") is None:
        raise CliError(f"{what} needs Rerun, which is not installed: pip install 'swarmloc[viewer]'")


def _positive(args: argparse.Namespace, *names: str) -> None:
    for name in names:
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise CliError(f"{_flag(name)} must be > 0, got {value:g}")


def _non_negative_seed(args: argparse.Namespace) -> None:
    if args.seed < 0:
        raise CliError(f"--seed must be >= 0, got {args.seed}")


def read_landmark_file(path: Path) -> dict[str, tuple[float, float, float, float]]:
    """Landmarks from an MRCLAM ``.dat`` file or a JSON object; a bad file is a CliError."""
    import json

    from simhub.mrclam import ReadReport, read_landmarks

    if not path.is_file():
        raise CliError(f"--landmark-file: {path} is not a file")
    if path.suffix == ".dat":
        report = ReadReport()
        found = read_landmarks(path, report)
        if report.total() or not found:
            raise CliError(f"--landmark-file: {path} has no valid landmark rows (subject x y x_std y_std)")
        return {k: tuple(v) for k, v in found.items()}
    try:
        data = json.loads(path.read_text())
        out = {}
        for name, value in data.items():
            validate_robot_id(name)
            x, y, sx, sy = (float(v) for v in value)
            if not all(math.isfinite(v) for v in (x, y, sx, sy)) or sx < 0 or sy < 0:
                raise ValueError(f"{name}: positions must be finite and stds >= 0")
            out[name] = (x, y, sx, sy)
        return out
    except (ValueError, TypeError, AttributeError, IdError) as exc:
        raise CliError(f"--landmark-file: {path} is not a JSON object of id: [x, y, x_std, y_std] ({exc})") from None


def _timed_settings(args: argparse.Namespace, config: ScenarioConfig) -> TimedSettings:
    from agent.timed import LandmarkPosition, TimedSettings
    from simhub.replay import ReplayConfig, ReplayError

    fusion = args.cfg_fusion or "ekf"  # every rule runs on time-stamped agents
    given = [f"--{name.replace('_', '-')}" for name in ScenarioConfig.AGENT_SETTINGS
             if name not in ("robots", "robot_ids", "fusion") and getattr(args, "cfg_" + name) is not None]
    if given:
        raise CliError(f"{', '.join(given)} set the simulator's agents; with --anchors, give the filter's "
                       "settings in --filter-config FILE.json")
    try:
        log = ReplayConfig(anchors=args.anchors, **_filter_config(args))
    except ReplayError as exc:
        raise CliError(f"--filter-config: {exc}") from None
    if log.odometry_delay_s:
        print(f"swarmloc agent: note: --filter-config's odometry_delay_s ({log.odometry_delay_s:g} s) is applied "
              "where odometry is stamped (the simhub, for a log; a robot's own bridge, live), not here",
              file=sys.stderr)
    landmarks = read_landmark_file(args.landmark_file) if args.landmark_file is not None else {}
    if args.anchors == "landmarks" and not landmarks:
        raise CliError("--anchors landmarks needs --landmark-file FILE")
    timeout = None if args.lockstep else (args.reply_timeout_s or 0.5)
    try:
        return TimedSettings(args.id, config.team, args.anchors, log.control_noise(), log.measurement_noise(),
                             log.gate_nis, {k: LandmarkPosition(*v) for k, v in landmarks.items()},
                             reply_timeout_s=timeout, clocked_by_through=args.lockstep, observers=_observers(args),
                             fusion=fusion)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _stepped_fusion(config: ScenarioConfig) -> None:
    """The simulated swarm's agents share one step, and their rules correct the observer only."""
    if config.fusion in TIMESTAMPED_ONLY:
        what = ("corrects both robots of a detection" if config.fusion == PAIRWISE
                else "moves a detection's pair's inputs, which the stepped agents do not keep")
        raise CliError(f"--fusion {config.fusion} {what}: it runs on time-stamped agents "
                       "(swarm, which then runs the scenario on them; agent --anchors) and in process (sim), "
                       "not on the simulated swarm's stepped agents")


def _cmd_agent(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from agent.process import run_agent

    config = _scenario_config(args)
    keys = _keys(args)
    if args.id not in config.team:
        raise CliError(f"--id {args.id!r} is not in the team {', '.join(config.team)}")
    _positive(args, "reply_timeout_s")
    _non_negative_seed(args)
    if args.resume is not None and not args.resume.is_file():
        raise CliError(f"--resume: there is no belief file at {args.resume}")
    if args.anchors is not None:
        settings = _timed_settings(args, config)
    elif args.lockstep or args.landmark_file is not None or args.filter_config is not None:
        raise CliError("--lockstep, --landmark-file and --filter-config go with --anchors (time-stamped inputs)")
    else:
        _stepped_fusion(config)
        settings = config.agent_settings(args.id, args.seed, args.reply_timeout_s, _observers(args))
    realtime = settings.reply_timeout_s is not None
    faults = _faults(args, realtime, args.seed * 1000 + config.team.index(args.id))
    report = run_agent(settings, _session_opener(args, holder=args.id), keys, args.report,
                       exit_with_parent=args.exit_with_parent, faults=faults, status_path=args.status,
                       persist_path=args.persist, resume_path=args.resume)
    return 1 if report["gave_up"] else 0


def _cmd_simhub_log(args: argparse.Namespace) -> int:
    from simhub.hub import SimhubError, SimhubOptions
    from simhub.logplay import run_log_player
    from simhub.mrclam import MrclamError, read_log
    from simhub.replay import ReplayError, parse_source, replay_inputs

    keys = _keys(args)
    _positive(args, "startup_timeout_s", "barrier_timeout_s", "speed")
    config = _replay_config(args)
    try:
        log = read_log(Path(parse_source(args.source)))
        inputs = replay_inputs(log, config)
    except (MrclamError, ReplayError) as exc:
        raise CliError(f"--source: {exc}") from None
    options = SimhubOptions(args.run_mode, args.speed, args.startup_timeout_s, args.barrier_timeout_s,
                            args.exit_with_parent, _observers(args))
    try:
        run_log_player(_session_opener(args, holder=SIMHUB), keys, log, inputs, config, options, args.report)
    except SimhubError as exc:
        raise CliError(str(exc)) from None
    return 0


def _cmd_simhub(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from simhub.hub import SimhubError, SimhubOptions
    from simhub.process import run_simhub

    if args.source:
        if args.resume_after_step is not None:
            raise CliError("--resume-after-step goes with the simulated world, not with --source")
        return _cmd_simhub_log(args)
    config = _scenario_config(args)
    keys = _keys(args)
    _positive(args, "startup_timeout_s", "barrier_timeout_s", "speed")
    _non_negative_seed(args)
    if args.resume_after_step is not None and not 0 <= args.resume_after_step < config.steps:
        raise CliError(f"--resume-after-step must be in 0..{config.steps - 1} (the run has {config.steps} steps)")
    options = SimhubOptions(args.run_mode, args.speed, args.startup_timeout_s, args.barrier_timeout_s,
                            args.exit_with_parent, _observers(args), args.resume_after_step)
    try:
        run_simhub(_session_opener(args, holder=SIMHUB), keys, config, args.seed, options, args.report)
    except SimhubError as exc:
        raise CliError(str(exc)) from None
    return 0


def _cmd_collect(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from swarmloc.launch.attach import CollectRequest, LiveCollectRequest, run_collect, run_live_collect

    config = _scenario_config(args)
    if args.live:
        keys = _keys(args)
        _positive(args, "startup_timeout_s")
        _check_out(args.out, args.force)
        return run_live_collect(LiveCollectRequest(config.team, args.out, _zenoh_options(args, holder="launcher"),
                                                   keys.team, args.startup_timeout_s, not args.quiet,
                                                   ("swarmloc", *argv), plots=not args.no_plots))
    _stepped_fusion(config)
    keys = _keys(args)
    _positive(args, "startup_timeout_s", "speed")
    _non_negative_seed(args)
    _check_out(args.out, args.force)
    req = CollectRequest(config, args.seed, args.out, _zenoh_options(args, holder="launcher"), keys.team, args.run_mode, args.speed,
                         args.scenario, args.startup_timeout_s, not args.quiet, ("swarmloc", *argv),
                         plots=not args.no_plots)
    return run_collect(req)


def _cmd_calibrate(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from simhub.mrclam import MrclamError, read_log
    from simhub.replay import MAX_ODOMETRY_DELAY_S, ReplayConfig, ReplayError, parse_source
    from swarmloc.eval.calibrate import DELAY_STEP_S, CalibrationError, calibrate_delay, calibration_table
    from swarmloc.eval.plots import PLOT_SUFFIXES, can_plot, plot_delay_match
    from swarmloc.eval.report import write_json

    if args.from_s < 0:
        raise CliError(f"--from-s must be >= 0, got {args.from_s:g}")
    if args.until_s is not None and not args.until_s > args.from_s:
        raise CliError(f"--until-s must be after --from-s ({args.from_s:g}), got {args.until_s:g}")
    if not DELAY_STEP_S <= args.max_delay_s <= MAX_ODOMETRY_DELAY_S:
        raise CliError(f"--max-delay-s must be from {DELAY_STEP_S:g} (the step) to {MAX_ODOMETRY_DELAY_S:g}, "
                       f"got {args.max_delay_s:g}")
    for flag, path in (("--out", args.out), ("--plot", args.plot)):
        if path is not None and not path.resolve().parent.is_dir():
            raise CliError(f"{flag}: there is no folder {path.resolve().parent} to write {path.name} in")
    if args.out is not None and args.out.exists() and not args.force:
        raise CliError(f"--out: {args.out} exists (add --force to overwrite it)")
    if args.plot is not None and args.plot.suffix.lower() not in PLOT_SUFFIXES:
        raise CliError(f"--plot: a plot is one of {', '.join(PLOT_SUFFIXES)}, got {args.plot.name!r}")
    settings = _filter_config(args)
    try:
        ReplayConfig(**settings)  # the settings kept must be ones sim and swarm take
    except ReplayError as exc:
        raise CliError(f"--filter-config: {exc}") from None
    try:
        log = read_log(Path(parse_source(args.source)))
        cal = calibrate_delay(log, args.from_s, args.until_s, args.max_delay_s)
    except (MrclamError, ReplayError, CalibrationError) as exc:
        raise CliError(f"--source: {exc}") from None
    print(calibration_table(cal))
    settings["odometry_delay_s"] = cal.delay_s
    if args.out is not None:
        write_json(args.out, settings)
        print(f"settings written to {args.out}: give it as --filter-config")
    if args.plot is not None:
        if can_plot("swarmloc calibrate"):
            plot_delay_match(args.plot, cal)
            print(f"plot: {args.plot}")
    return 0


def _cmd_health(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from swarmloc.launch.supervisor import wait_for_token

    keys = _keys(args)
    _positive(args, "timeout_s")
    try:
        robot = validate_robot_id(args.id)
    except IdError as exc:
        raise CliError(f"--id: {exc}") from None
    with _session_opener(args, default_mode="client")() as session:
        if wait_for_token(session, keys.alive_agent(robot), args.timeout_s):
            return 0
    print(f"swarmloc health: agent {robot} of team {keys.team} is not up (no liveliness token within "
          f"{args.timeout_s:g} s)", file=sys.stderr)
    return 1


def _cmd_certs(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from swarmloc.launch.secure import deployment_configs

    keys = _keys(args)
    try:
        robots = validate_team(r.strip() for r in args.robot_ids.split(",") if r.strip())
    except IdError as exc:
        raise CliError(f"--robot-ids: {exc}") from None
    if (args.out / "ca.pem").exists() and not args.force:
        raise CliError(f"{args.out} already holds a CA (ca.pem); pick another --out or add --force")
    files = deployment_configs(args.out, keys, robots, args.router, tuple(args.host), args.allow_remote)
    print(f"certs: a new CA and {len(files)} certificates and config files in {args.out}: "
          f"{', '.join(p.name for p in files.values())}")
    print(f"certs: start each process with --zenoh-config {args.out}/<name>.json5; private keys are 0600")
    return 0


def _cmd_router(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from protocol.session import DEFAULT_ROUTER_PORT, loopback
    from swarmloc.launch.router import run_router

    config_file = args.zenoh_config or args.zenoh_config_alias
    try:
        opts = ZenohOptions(
            mode=args.mode or ("router" if config_file is None else None),
            listen=tuple(args.listen) or (() if config_file else (loopback(DEFAULT_ROUTER_PORT),)),
            connect=tuple(args.connect),
            config_file=config_file,
            allow_remote=args.allow_remote,
            holder=ROUTER,
        )
        run_router(opts, exit_with_parent=args.exit_with_parent)
    except NetError as exc:
        raise CliError(str(exc)) from None
    return 0


def _cmd_viewer(args: argparse.Namespace, argv: Sequence[str]) -> int:
    import uuid

    from simhub.scenario import landmark_positions
    from swarmloc.viz.viewer import NothingToLog, run_viewer_process
    from swarmloc.viz.web import ViewError

    _need_rerun("the viewer")
    keys = _keys(args)
    config = _scenario_config(args)
    if args.save is None and args.rerun_connect is None and not args.serve:
        raise CliError("give --save FILE.rrd, --serve, --rerun-connect [URL], or several")
    if args.serve and args.rerun_connect:
        raise CliError("--serve and --rerun-connect are two live sinks: pick one")
    landmarks = ({k: (v[0], v[1]) for k, v in read_landmark_file(args.landmark_file).items()}
                 if args.landmark_file is not None else landmark_positions(config))
    try:
        run_viewer_process(_session_opener(args, holder="viewer"), keys, args.save, args.recording_id or str(uuid.uuid4()),
                           serve=args.serve, connect_url=args.rerun_connect, exit_with_parent=args.exit_with_parent,
                           team=config.team, landmarks=landmarks, report_path=args.report, serve_info=args.serve_info,
                           optimize=not args.keep_chunks, status_path=args.status,
                           serve_ports=_serve_ports(args), allow_remote=args.allow_remote,
                           last_step=config.steps - 1 if args.config is not None else None)
    except (ViewError, NothingToLog) as exc:
        raise CliError(str(exc)) from None
    return 0


def _cmd_view(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from swarmloc.viz.web import ViewError, run_view

    _need_rerun("swarmloc view")
    try:
        return run_view(args.run_dir, args.web_port)
    except ViewError as exc:
        raise CliError(str(exc)) from None


def _no_scenario_flags(args: argparse.Namespace, seed_flag: str) -> None:
    """The simulated scenario's flags, refused with --source, whose log replaces the scenario
    (``seed_flag``: the command's flag of seeds; --fusion is a flag of both)."""
    given = [f"--{f.name.replace('_', '-')}" for f in dataclasses.fields(ScenarioConfig)
             if f.name != "fusion" and getattr(args, "cfg_" + f.name, None) is not None]
    given += [flag for flag, value in (("--config", args.config), (seed_flag, getattr(args, seed_flag[2:], None)))
              if value is not None]
    if given or args.scenario != "paper":
        raise CliError(f"{', '.join(given or ['--scenario'])} set the simulated scenario, which --source replaces "
                       "with a log")


def _no_log_flags(args: argparse.Namespace, where: str, why: str = "") -> None:
    """The real log's flags, refused where no log is replayed (``where``)."""
    if args.until_s is not None or args.blind or args.filter_config is not None or args.anchors is not None:
        raise CliError(f"--anchors, --until-s, --blind and --filter-config go with --source, not with {where}{why}")


def _speed_in_real_time(args: argparse.Namespace) -> None:
    if args.speed != 1.0 and args.run_mode != "realtime":
        raise CliError("--speed goes with --realtime: a lockstep run goes as fast as its agents do")


def _time_stamped_swarm(args: argparse.Namespace, where: str) -> None:
    """The flags a swarm of time-stamped agents does not take (``where`` names what made it one)."""
    if args.tap:
        raise CliError(f"--tap counts the simulator's steps; it does not combine with {where}")
    if args.inject_loss or args.inject_delay_ms or args.inject_reorder or args.restart:
        raise CliError(f"--inject-* and --restart go with the simulated swarm's agents, not with {where}")
    if args.rerun_keep_chunks:
        raise CliError(f"--rerun-keep-chunks goes with the simulated swarm's agents, not with {where}")


def _run_log_swarm(req: LogSwarmRequest, where: str) -> int:
    """Run it; an error of the log's names ``where`` it came from."""
    from simhub.mrclam import MrclamError
    from simhub.replay import ReplayError
    from swarmloc.launch.logswarm import run_log_swarm
    from swarmloc.launch.team import LaunchError

    try:
        return run_log_swarm(req)
    except LaunchError as exc:
        raise CliError(str(exc)) from None
    except (MrclamError, ReplayError) as exc:
        raise CliError(f"{where}: {exc}") from None


def _log_swarm_request(args: argparse.Namespace, argv: Sequence[str], folder: Path, config: ReplayConfig,
                       out: Path, filter_config: Path | None, fusion: str,
                       simulated_seed: int | None = None) -> LogSwarmRequest:
    """The run of a log through time-stamped agents, with the swarm's own flags."""
    from swarmloc.launch.logswarm import LogSwarmRequest

    return LogSwarmRequest(folder, config, out, args.run_mode, args.speed, args.router, args.team, args.rerun,
                           args.reply_timeout_s, args.startup_timeout_s, args.barrier_timeout_s, not args.quiet,
                           ("swarmloc", *argv), DEFAULT_RERUN_URL, filter_config, args.insecure, fusion,
                           simulated_seed, plots=not args.no_plots)


def _cmd_swarm_log(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from simhub.replay import ReplayError, parse_source

    _time_stamped_swarm(args, "--source")
    _no_scenario_flags(args, "--seed")
    fusion = getattr(args, "cfg_fusion", None) or "ekf"  # every rule runs on time-stamped agents
    config = _replay_config(args)
    refused = anchors_refused(fusion, config.anchors)
    if refused:
        raise CliError(f"--fusion {fusion}: {refused}")
    try:
        folder = Path(parse_source(args.source))
    except ReplayError as exc:
        raise CliError(f"--source: {exc}") from None
    out = args.out or Path("runs") / time.strftime("swarm-log-%Y%m%d-%H%M%S")
    _check_out(out, args.force)
    req = _log_swarm_request(args, argv, folder, config, out,
                             args.filter_config.resolve() if args.filter_config else None, fusion)
    return _run_log_swarm(req, "--source")


def _cmd_swarm_timestamped(args: argparse.Namespace, argv: Sequence[str], config: ScenarioConfig, out: Path) -> int:
    """The simulated scenario on time-stamped agents: the runtime of the pairwise and relay rules."""
    from swarmloc.launch.logswarm import write_simulated_source

    where = f"--fusion {config.fusion}, which runs the scenario on time-stamped agents"
    _time_stamped_swarm(args, where)
    _no_log_flags(args, where, " (anchors: none; the filter assumes the scenario's noise)")
    if config.robot_ids:
        raise CliError(f"--robot-ids does not combine with {where}: a log names its robots robot1..robotN")
    if not (config.sigma_v_mps > 0 and config.sigma_omega_radps > 0):
        raise CliError(f"--sigma-v-mps and --sigma-omega-radps must be > 0 with {where}: the time-stamped "
                       "filter's odometry noise is a density that never vanishes")
    folder, filter_path, replay = write_simulated_source(config, args.seed, out)
    req = _log_swarm_request(args, argv, folder, replay, out, filter_path.resolve(), config.fusion, args.seed)
    return _run_log_swarm(req, "the scenario as a log")


def _cmd_swarm(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from swarmloc.launch.swarm import SwarmRequest, run_swarm
    from swarmloc.launch.team import LaunchError

    if args.rerun != "none":
        _need_rerun(f"--rerun {args.rerun}")
    _keys(args)
    _positive(args, "speed", "reply_timeout_s", "startup_timeout_s", "barrier_timeout_s")
    _speed_in_real_time(args)
    if args.rerun_keep_chunks and args.rerun == "none":
        raise CliError("--rerun-keep-chunks goes with a recording (--rerun save, serve or connect)")
    if args.source:
        return _cmd_swarm_log(args, argv)
    config = _scenario_config(args)
    args.seed = 0 if args.seed is None else args.seed  # left unset to tell it from --source's refusal
    _non_negative_seed(args)
    out = args.out or Path("runs") / time.strftime("swarm-%Y%m%d-%H%M%S")
    _check_out(out, args.force)
    if config.fusion in TIMESTAMPED_ONLY:
        return _cmd_swarm_timestamped(args, argv, config, out)
    _no_log_flags(args, "the simulated scenario")
    req = SwarmRequest(
        config=config, seed=args.seed, out_dir=out, scenario_name=args.scenario, mode=args.run_mode,
        speed=args.speed, router=args.router, team_name=args.team, rerun=args.rerun,
        reply_timeout_s=args.reply_timeout_s, startup_timeout_s=args.startup_timeout_s,
        barrier_timeout_s=args.barrier_timeout_s, progress=not args.quiet, tap=args.tap,
        command=("swarmloc", *argv), rerun_connect_url=DEFAULT_RERUN_URL, insecure=args.insecure,
        faults=_faults(args, args.run_mode == "realtime", args.seed), restart=args.restart,
        rerun_keep_chunks=args.rerun_keep_chunks, plots=not args.no_plots,
    )
    try:
        return run_swarm(req)
    except LaunchError as exc:
        raise CliError(str(exc)) from None


def _filter_config(args: argparse.Namespace) -> dict[str, float]:
    """The --filter-config file's settings ({} without one); a bad file is one CliError."""
    from simhub.replay import ReplayError, read_filter_settings

    if args.filter_config is None:
        return {}
    try:
        return read_filter_settings(args.filter_config)
    except ReplayError as exc:
        raise CliError(f"--filter-config: {exc}") from None


def _replay_config(args: argparse.Namespace) -> ReplayConfig:
    from simhub.replay import ReplayConfig, ReplayError

    blind = tuple(r.strip() for r in args.blind.split(",") if r.strip())
    try:
        return ReplayConfig(anchors=args.anchors or "landmarks", until_s=args.until_s, blind=blind,
                            **_filter_config(args))
    except ReplayError as exc:
        raise CliError(str(exc).replace("until_s", "--until-s")) from None


def _cmd_sim_log(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from simhub.mrclam import MrclamError
    from simhub.replay import ReplayError, parse_source
    from swarmloc.eval.logrun import LogRequest, print_log_summary, run_log

    if args.sweep_p or args.write_mrclam:
        raise CliError("--sweep-p and --write-mrclam run the simulated scenario; they do not combine with --source")
    _no_scenario_flags(args, "--seeds")
    try:
        folder = Path(parse_source(args.source))
        methods = parse_methods(args.methods, args.cfg_fusion or "ekf")
    except (ReplayError, ValueError) as exc:
        raise CliError(f"--source/--methods: {exc}") from None
    out = args.out or Path("runs") / time.strftime("log-%Y%m%d-%H%M%S")
    _check_out(out, args.force)
    req = LogRequest(folder, _replay_config(args), methods, out, plots=not args.no_plots,
                     progress=not args.quiet, command=("swarmloc", *argv))
    try:
        summary = run_log(req)
    except (MrclamError, ReplayError) as exc:
        raise CliError(f"--source: {exc}") from None
    if not args.quiet:
        print_log_summary(summary)
        print(f"run folder: {out}")
    return 0


def _cmd_sim(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from swarmloc.eval.simrun import SimRequest, print_summary, run_sim

    if args.source:
        return _cmd_sim_log(args, argv)
    _no_log_flags(args, "the simulated scenario")
    config = _scenario_config(args)
    try:
        methods = parse_methods(args.methods, config.fusion)
    except ValueError as exc:
        raise CliError(f"--methods: {exc}") from None
    if args.jobs < 0:
        raise CliError("--jobs must be >= 0")
    out = args.out or Path("runs") / time.strftime("sim-%Y%m%d-%H%M%S")
    _check_out(out, args.force)
    req = SimRequest(
        scenario_name=args.scenario,
        config=config,
        seeds=parse_seeds(args.seeds or "0:20"),
        methods=methods,
        out_dir=out,
        jobs=args.jobs,
        sweep_p=parse_sweep(args.sweep_p) if args.sweep_p else (),
        plots=not args.no_plots,
        csv=not args.no_csv,
        progress=not args.quiet,
        command=("swarmloc", *argv),
    )
    if args.write_mrclam is not None:
        from simhub.export import write_mrclam
        from simhub.scenario import simulate

        write_mrclam(simulate(config, req.seeds[0]), args.write_mrclam)
    summary = run_sim(req)
    if not args.quiet:
        print_summary(summary)
        print(f"run folder: {out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # said in the name of the command, if there is one
        prog = f"swarmloc {args.command}" if args.command else "swarmloc"
        parser.exit(EXIT_USAGE, f"{prog}: error: unrecognized arguments: {' '.join(extra)} (see {prog} --help)\n")
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    commands = {"sim": _cmd_sim, "swarm": _cmd_swarm, "agent": _cmd_agent, "simhub": _cmd_simhub,
                "router": _cmd_router, "certs": _cmd_certs, "collect": _cmd_collect, "calibrate": _cmd_calibrate,
                "health": _cmd_health, "viewer": _cmd_viewer, "view": _cmd_view}
    try:
        return commands[args.command](args, argv)
    except (CliError, ConfigError, NetError, IdError, SecurityError) as exc:
        print(f"swarmloc {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        where = f" {exc.filename}" if exc.filename else ""
        print(f"swarmloc {args.command}: error:{where}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"swarmloc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
