"""The command lines of the launcher's children, built from typed values.

Each builder writes the flags of one ``swarmloc`` command. The tests parse
what they build with the real parser (``swarmloc.cli``), so the two cannot
drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from agent.faults import FaultSettings
from protocol.session import ZenohOptions


def zenoh_argv(opts: ZenohOptions) -> list[str]:
    """The Zenoh flags that give a child these options."""
    argv = ["--mode", opts.mode] if opts.mode else []
    for ep in opts.listen:
        argv += ["--listen", ep]
    for ep in opts.connect:
        argv += ["--connect", ep]
    if opts.config_file:
        argv += ["--zenoh-config", str(opts.config_file)]
    if opts.allow_remote:
        argv.append("--allow-remote")
    return argv


@dataclass(frozen=True)
class RunArgs:
    """What the simhub and every agent of one run share."""

    scenario_path: Path  # the run's scenario.json: the settings every process reads
    seed: int
    team_name: str
    observers: tuple[str, ...]  # tokens to see before step 0

    def argv(self) -> list[str]:
        return ["--config", str(self.scenario_path), "--seed", str(self.seed), "--team", self.team_name,
                "--observers", ",".join(self.observers), "--exit-with-parent"]


def agent_argv(run: RunArgs, robot_id: str, report: Path, zenoh: ZenohOptions,
               reply_timeout_s: float | None, faults: FaultSettings | None = None) -> list[str]:
    argv = ["agent", "--id", robot_id, *run.argv(), "--report", str(report),
            "--status", str(report.with_suffix(".status.json")), *zenoh_argv(zenoh)]
    if reply_timeout_s is not None:
        argv += ["--reply-timeout-s", repr(reply_timeout_s)]
    if faults is not None:  # each agent seeds its own from --seed and its place in the team
        argv += ["--inject-loss", repr(faults.loss), "--inject-delay-ms", repr(faults.delay_s * 1000.0),
                 "--inject-reorder", repr(faults.reorder)]
    return argv


def simhub_argv(run: RunArgs, mode: str, speed: float, startup_timeout_s: float, barrier_timeout_s: float,
                report: Path, zenoh: ZenohOptions) -> list[str]:
    return ["simhub", *run.argv(), f"--{mode}", "--speed", repr(speed),
            "--startup-timeout-s", repr(startup_timeout_s), "--barrier-timeout-s", repr(barrier_timeout_s),
            "--report", str(report), *zenoh_argv(zenoh)]


def live_argv(connect_url: str | None, serve_info: Path | None) -> list[str]:
    """Also stream live: to this Rerun gRPC URL, or to a web viewer of the viewer's own (its URL in ``serve_info``)."""
    return ([*(["--rerun-connect", connect_url] if connect_url else []),
             *(["--serve", "--serve-info", str(serve_info)] if serve_info else [])])


def viewer_argv(run: RunArgs, recording: Path, recording_id: str, report: Path, zenoh: ZenohOptions,
                connect_url: str | None, serve_info: Path | None = None, keep_chunks: bool = False) -> list[str]:
    return ["viewer", "--save", str(recording), *live_argv(connect_url, serve_info),
            *(["--keep-chunks"] if keep_chunks else []),
            "--team", run.team_name, "--config", str(run.scenario_path), "--recording-id", recording_id,
            "--report", str(report), "--exit-with-parent", *zenoh_argv(zenoh)]


def router_argv(zenoh: ZenohOptions) -> list[str]:
    return ["router", "--exit-with-parent", *zenoh_argv(zenoh)]


@dataclass(frozen=True)
class ReplayArgs:
    """What the simhub and every agent of a replayed log share."""

    folder: Path
    anchors: str
    until_s: float | None
    blind: tuple[str, ...]
    team_name: str
    observers: tuple[str, ...]
    filter_config: Path | None = None  # the time-stamped filter's settings, as the user gave them
    fusion: str = "ekf"  # the agents' rule (agent.timed.TIMED_FUSION_RULES)

    def common(self) -> list[str]:
        return ["--team", self.team_name, "--observers", ",".join(self.observers), "--exit-with-parent",
                *(["--filter-config", str(self.filter_config)] if self.filter_config else [])]


def log_simhub_argv(run: ReplayArgs, mode: str, speed: float, startup_timeout_s: float, barrier_timeout_s: float,
                    report: Path, zenoh: ZenohOptions) -> list[str]:
    argv = ["simhub", "--source", f"mrclam:{run.folder}", "--anchors", run.anchors, *run.common(), f"--{mode}",
            "--speed", repr(speed), "--startup-timeout-s", repr(startup_timeout_s),
            "--barrier-timeout-s", repr(barrier_timeout_s), "--report", str(report), *zenoh_argv(zenoh)]
    if run.until_s is not None:
        argv += ["--until-s", repr(run.until_s)]
    if run.blind:
        argv += ["--blind", ",".join(run.blind)]
    return argv


def _landmark_argv(landmarks: Path | None) -> list[str]:
    return [] if landmarks is None else ["--landmark-file", str(landmarks)]


def timed_agent_argv(run: ReplayArgs, robot_id: str, team: tuple[str, ...], landmarks: Path | None, report: Path,
                     zenoh: ZenohOptions, reply_timeout_s: float | None) -> list[str]:
    """A time-stamped agent: lockstep (it waits for the replay's Through) when ``reply_timeout_s`` is None.
    ``landmarks``: the log's landmark file, None if it has no landmark."""
    argv = ["agent", "--id", robot_id, "--robot-ids", ",".join(team), "--anchors", run.anchors,
            *_landmark_argv(landmarks), "--fusion", run.fusion, *run.common(), "--report", str(report),
            *zenoh_argv(zenoh)]
    return argv + (["--lockstep"] if reply_timeout_s is None else ["--reply-timeout-s", repr(reply_timeout_s)])


def log_viewer_argv(team: tuple[str, ...], landmarks: Path | None, team_name: str, recording: Path, recording_id: str,
                    report: Path, zenoh: ZenohOptions, connect_url: str | None,
                    serve_info: Path | None = None) -> list[str]:
    return ["viewer", "--save", str(recording), *live_argv(connect_url, serve_info),
            "--team", team_name, "--robot-ids", ",".join(team), *_landmark_argv(landmarks),
            "--recording-id", recording_id, "--report", str(report), "--exit-with-parent", *zenoh_argv(zenoh)]
