"""A real log through real processes, and a live robot's bridge with no simhub.

Every process here is a real OS process on localhost Zenoh, and every one
is stopped by its process group, even when a test fails.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agent.models import rowmajor_of
from protocol.session import free_ports, loopback
from simhub.mrclam import read_log
from simhub.replay import FRAME, ReplayConfig, replay_inputs
from swarmloc.eval.logrun import truth_on_grid
from swarmloc.eval.plots import color_of, plot_log_run
from swarmloc.eval.replay import run_replay
from tests.conftest import SWARMLOC
from tests.test_mrclam import DATASET6

HERE = Path(__file__).resolve().parent


def read_grid(path: Path, stamps_s) -> list[tuple[float, ...] | None]:
    """A robot's estimates at the grid's stamps, the last one at each (None: none came)."""
    index = {t: g for g, t in enumerate(stamps_s.tolist())}
    out: list[tuple[float, ...] | None] = [None] * len(stamps_s)
    for row in csv.DictReader(path.open()):
        g = index.get(float(row["stamp_s"]))
        if g is not None:
            out[g] = tuple(float(row[k]) for k in ("x_m", "y_m", "yaw_rad", "cxx", "cxy", "cxt", "cyy", "cyt", "ctt"))
    return out


def colour_pixels(png: Path, colour: str) -> int:
    """How many pixels of the image are this matplotlib colour (within 2 of 255 per channel)."""
    from matplotlib.colors import to_rgb
    from matplotlib.image import imread

    rgb = imread(png)[..., :3]
    return int((np.abs(rgb - np.array(to_rgb(colour))) <= 2 / 255).all(axis=-1).sum())


def worst_on_grid(out: Path, ref) -> float:
    """The largest difference between the run's estimates and the in-process replay's
    on its grid; a sample must come exactly where the reference has one."""
    worst = 0.0
    for i, rid in enumerate(ref.team):
        got = read_grid(out / "estimates" / f"{rid}.csv", ref.stamps_s)
        for g, row in enumerate(got):
            want = ref.states[g, i]
            assert (row is None) == bool(np.isnan(want).any()), (rid, g)
            if row is not None:
                worst = max(worst, float(np.max(np.abs(np.array(row) - want))))
    return worst


def test_a_lockstep_replay_through_the_processes_equals_the_in_process_replay(runs, tmp_path):
    out = tmp_path / "run"
    r = runs.run(out, "--source", f"mrclam:{DATASET6}", "--anchors", "landmarks", "--until-s", "60.05", "--lockstep",
                 timeout=300)
    assert r.returncode == 0, r.stderr
    log = read_log(DATASET6)
    config = ReplayConfig(anchors="landmarks", until_s=60.05)  # ends between two grid stamps
    ref = run_replay("de-ekf", replay_inputs(log, config), log.landmarks, config)
    assert worst_on_grid(out, ref) <= 1e-9
    assert not (out / "plots").exists()  # --no-plots, which tests.conftest.Runs passes
    summary = json.loads((out / "summary.json").read_text())
    assert summary["agents"]["fused"] == sum(ref.counts.fused.values())
    assert summary["agents"]["gated"] == sum(ref.counts.gated.values())
    assert summary["agents"]["too_old"] == 0 and summary["agents"]["rejected"] == 0
    assert summary["hard_inputs"]["unknown_barcodes"] == {"robot1": 1, "robot3": 2, "robot4": 3}  # the whole log's
    # Scored on the grid, the distributed run's figures are the in-process run's.
    from swarmloc.eval.metrics import errors, summarize

    inproc = summarize(errors(ref.states, truth_on_grid(log, ref.team, ref.stamps_s)))
    assert summary["methods"]["de-ekf"]["pos_mean_err_m"] == pytest.approx(inproc["pos_mean_err_m"], abs=1e-9)
    for rid in log.team:
        assert (out / "tum" / "de-ekf" / f"{rid}.txt").stat().st_size > 0


@pytest.mark.parametrize("fusion, odometry_delay_s", [("pairwise", 0.0), ("split-ci", 0.21), ("relay", 0.0)])
def test_on_another_fusion_rule_a_lockstep_replay_through_the_processes_equals_the_in_process_one(
        runs, tmp_path, fusion, odometry_delay_s):
    """With a calibrated odometry delay too: the simhub moves the odometry, the agents run it."""
    out = tmp_path / "run"
    settings = tmp_path / "filter.json"
    settings.write_text(json.dumps({"odometry_delay_s": odometry_delay_s}))
    r = runs.run(out, "--source", f"mrclam:{DATASET6}", "--anchors", "landmarks", "--until-s", "40.05", "--lockstep",
                 "--fusion", fusion, "--filter-config", str(settings), timeout=300)
    assert r.returncode == 0, r.stderr
    method = f"de-{fusion}"
    log = read_log(DATASET6)
    config = ReplayConfig(anchors="landmarks", until_s=40.05, odometry_delay_s=odometry_delay_s)
    inputs = replay_inputs(log, config)
    ref = run_replay(method, inputs, log.landmarks, config)
    assert worst_on_grid(out, ref) <= 1e-9
    summary = json.loads((out / "summary.json").read_text())
    assert summary["fusion"] == fusion and set(summary["methods"]) == {method}
    agents = summary["agents"]
    assert agents["fused"] == sum(ref.counts.fused.values()) and agents["rejected"] == 0
    assert agents["skipped_rule"] == 0
    # Two messages per robot-robot detection at most: the Seen and its Answer (the relay rule's,
    # each in parts when too large for one message).
    sightings = sum(1 for item in inputs.inputs if item.kind == FRAME
                    for target, _, _ in item.sightings if target in log.team)
    assert 0 < agents["inter_agent_messages_out"] - agents["relay_parts_out"] <= 2 * sightings
    assert (agents["relay_parts_out"] > 0) == (fusion == "relay")  # in 40 s some robots first meet
    assert all((out / "tum" / method / f"{rid}.txt").stat().st_size > 0 for rid in log.team)


def test_a_log_swarm_whose_every_agent_dies_stops_the_replay_and_says_so(runs, tmp_path):
    """In real time the simhub would go on for the whole log with nobody to
    replay to; the launcher stops it, names each death and exits 1."""
    out = tmp_path / "run"
    p = runs.start(out, "--source", f"mrclam:{DATASET6}", "--anchors", "landmarks", "--until-s", "600",
                   "--realtime", "--speed", "1")
    agents: dict[str, int] = {}
    for _ in range(1200):  # the processes are written down once they are all started
        try:
            procs = json.loads((out / "run.json").read_text())["processes"]
            agents = {name: pid for name, pid in procs.items() if name.startswith("agent-")}
        except (OSError, ValueError, KeyError):
            pass
        if agents or p.poll() is not None:
            break
        time.sleep(0.05)
    assert len(agents) == 5, p.poll()
    for pid in agents.values():
        os.killpg(pid, signal.SIGKILL)
    _, stderr = p.communicate(timeout=180)  # a hang guard: the log lasts 600 s
    assert p.returncode == 1, stderr
    assert "every agent died, so the replay was stopped" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert {name.removeprefix("agent-") for name in agents} == \
        {f.split()[1] for f in summary["failures"] if f.startswith("agent ") and "died (SIGKILL)" in f}
    assert summary["failures"][-1] == "every agent died, so the replay was stopped"
    assert not summary["interrupted"]


class Group:
    """Processes started in their own groups, all killed at the end."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, argv: list[str], **kw) -> subprocess.Popen:
        p = subprocess.Popen(argv, start_new_session=True, text=True, **kw)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 20) -> None:
        if p.poll() is None:
            os.killpg(p.pid, sig)
        p.wait(timeout=timeout)

    def cleanup(self) -> None:
        for p in self.procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            p.wait()


@pytest.fixture
def group():
    g = Group()
    yield g
    g.cleanup()


def test_a_third_party_bridge_feeds_two_agents_and_gets_their_estimates(group, tmp_path):
    """The bridge (tests/third_party_robot.py) imports only zenoh and msgpack,
    and follows docs/protocol.md: Prior until Ready, then Motion and Frame
    with its own stamps. Two agents localize its two robots in real time,
    with no simhub, and the less certain one gains from seeing the other."""
    source = (HERE / "third_party_robot.py").read_text()
    imports = {line.split()[1].split(".")[0] for line in source.splitlines()
               if line.startswith(("import ", "from ")) and not line.startswith("from __future__")}
    assert imports <= {"argparse", "json", "math", "sys", "threading", "time", "msgpack", "zenoh"}, imports
    team = "thirdparty"
    p_bridge, p_a, p_b = (loopback(p) for p in free_ports(3))
    agents = {}
    for rid, mine, others in (("a", p_a, (p_b, p_bridge)), ("b", p_b, (p_a, p_bridge))):
        argv = [*SWARMLOC, "agent", "--id", rid, "--robot-ids", "a,b", "--anchors", "none", "--team", team,
                "--reply-timeout-s", "1.0", "--report", str(tmp_path / f"{rid}.json"), "--listen", mine]
        for ep in others:
            argv += ["--connect", ep]
        agents[rid] = group.start(argv, stdout=subprocess.DEVNULL, stderr=(tmp_path / f"{rid}.log").open("w"))
    bridge = group.start([sys.executable, str(HERE / "third_party_robot.py"), "--listen", p_bridge,
                          "--connect", p_a, "--connect", p_b, "--team", team],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stdout, stderr = bridge.communicate(timeout=180)
    assert bridge.returncode == 0, stderr
    report = json.loads(stdout.strip().splitlines()[-1])
    for rid, p in agents.items():
        group.stop(p)
        assert p.returncode in (0, -signal.SIGTERM), (tmp_path / f"{rid}.log").read_text()
    assert report["last_step"] == report["sent"], report  # every input taken, in order
    counters = {rid: json.loads((tmp_path / f"{rid}.json").read_text()) for rid in agents}
    assert all(c["too_old"] == 0 and c["rejected"] == 0 for c in counters.values())
    # b started 0.3 m off and unsure; seeing a, and seen by it, it is corrected.
    assert counters["a"]["corrected_target"] + counters["b"]["fused"] > 10
    assert report["last_var_b"] < report["first_var_b"] / 4
    err_b = math.dist(report["last"]["b"], report["truth"]["b"])
    assert err_b < 0.1, report
    assert math.dist(report["last"]["a"], report["truth"]["a"]) < 0.1, report


def test_collect_live_records_a_team_fed_by_its_robots_until_every_agent_has_left(group, tmp_path):
    """A live team (time-stamped agents, a robot bridge, no simhub, no truth) recorded by
    `collect --live`: every estimate the bridge got back, in the run folder, and the
    recording ends by itself once the agents have left."""
    team = "livecollect"
    p_bridge, p_a, p_b, p_c, p_d = (loopback(p) for p in free_ports(5))
    agents = {}
    for rid, mine, others in (("a", p_a, (p_b, p_bridge)), ("b", p_b, (p_a, p_bridge))):
        argv = [*SWARMLOC, "agent", "--id", rid, "--robot-ids", "a,b", "--anchors", "none", "--team", team,
                "--reply-timeout-s", "1.0", "--listen", mine]
        for ep in others:
            argv += ["--connect", ep]
        agents[rid] = group.start(argv, stdout=subprocess.DEVNULL, stderr=(tmp_path / f"{rid}.log").open("w"))
    # Two recordings of the same team: one ends by itself, the other by Ctrl-C.
    collects = {}
    for name, listen in (("live", p_c), ("stopped", p_d)):
        said = tmp_path / f"{name}.err"
        collects[name] = group.start([*SWARMLOC, "collect", "--live", "--robot-ids", "a,b", "--team", team, "--out",
                                      str(tmp_path / name), "--listen", listen, "--connect", p_a, "--connect", p_b],
                                     stdout=subprocess.PIPE, stderr=said.open("w"))
        deadline = time.monotonic() + 120
        while "the agents of all 2 robots are up" not in said.read_text():  # its links are up: it misses nothing
            assert collects[name].poll() is None and time.monotonic() < deadline, said.read_text()
            time.sleep(0.1)
    bridge = group.start([sys.executable, str(HERE / "third_party_robot.py"), "--listen", p_bridge,
                          "--connect", p_a, "--connect", p_b, "--team", team, "--seconds", "4"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stdout, stderr = bridge.communicate(timeout=180)
    assert bridge.returncode == 0, stderr
    report = json.loads(stdout.strip().splitlines()[-1])
    printed = {}
    group.stop(collects["stopped"], signal.SIGINT)
    printed["stopped"], _ = collects["stopped"].communicate(timeout=60)
    for p in agents.values():
        group.stop(p)
    printed["live"], _ = collects["live"].communicate(timeout=60)
    for name, ended in (("live", "every agent left"), ("stopped", "a signal")):
        out = tmp_path / name
        assert collects[name].returncode == 0, (tmp_path / f"{name}.err").read_text()
        summary = json.loads((out / "summary.json").read_text())
        assert summary["source"] == "live" and summary["ended"] == ended and summary["failures"] == []
        for rid in ("a", "b"):
            with (out / "estimates" / f"{rid}.csv").open() as f:
                rows = list(csv.DictReader(f))
            assert len(rows) == report["estimates"][rid] == summary["robots"][rid]["estimates"]
            assert int(rows[-1]["step"]) == report["last_step"][rid]
            assert [float(rows[-1]["x_m"]), float(rows[-1]["y_m"])] == report["last"][rid]
            assert summary["robots"][rid]["last_pose"][:2] == report["last"][rid]
            assert len((out / "tum" / f"{rid}.txt").read_text().splitlines()) == len(rows)
        # b began unsure (a position std of 0.42 m) and was corrected by a.
        assert summary["robots"]["b"]["last_position_std_m"] < math.sqrt(2 * 0.09) / 2
        assert "| a |" in printed[name] and f"run folder: {out}" in printed[name]
        assert (out / "plots" / "tracks.png").stat().st_size > 10_000


def test_a_bridge_that_sends_inputs_out_of_order_loses_nothing_else(tmp_path):
    """An agent given an input older than one it took drops it, counts it, and goes on."""
    from agent.timed import TimedAgentNode, TimedSettings
    from protocol.messages import Motion, Prior

    node = TimedAgentNode(TimedSettings("a", ("a",), "none"))
    node.handle(Prior("a", 0.0, 0, 0.0, 0.0, 0.0, rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))), 0.0)
    node.handle(Motion("a", 1.0, 0.1, 0.0), 0.0)
    node.handle(Motion("a", 0.5, 0.1, 0.0), 0.0)
    out = node.handle(Motion("a", 1.5, 0.1, 0.0), 0.0)
    assert node.counters.too_old == 1 and node.counters.inputs == 2 and node.filter.stamp_s == 1.5
    assert len(node.log) == 1 and node.log[0][0] == "too-old" and "older" in node.log[0][1]
    for k in range(30):  # every one counted; the transport says them at most once per interval
        node.handle(Motion("a", 1.0, 0.1, 0.0), 0.0)
    assert node.counters.too_old == 31 and len(node.log) == 31
    # The beliefs at 1.0 to 1.4 s go out before the sample at 1.5 s is taken: nothing was lost.
    assert [round(s.msg.stamp_s, 6) for s in out] == [1.0, 1.1, 1.2, 1.3, 1.4]


def test_a_replay_in_real_time_records_the_landmarks_and_the_logs_own_seconds(runs, tmp_path):
    import rerun.chunk as rc

    from swarmloc.viz import entities as ent

    out = tmp_path / "run"
    r = runs.run(out, "--source", f"mrclam:{DATASET6}", "--anchors", "landmarks", "--until-s", "12", "--realtime",
                 "--speed", "4", "--rerun", "save", timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "realtime" and summary["methods"]["de-ekf"]["pos_mean_err_m"] < 0.3
    landmarks, seconds, errors_of = None, [], set()
    for chunk in rc.RrdReader(out / "recording.rrd").stream():
        if chunk.num_rows == 0:
            continue
        rb = chunk.to_record_batch()
        if chunk.entity_path == "/" + ent.LANDMARKS and "Points2D:positions" in rb.schema.names:
            landmarks = rb.column(rb.schema.get_field_index("Points2D:positions")).to_pylist()[0]
        if not chunk.is_static and ent.SIM_TIME in rb.schema.names:
            seconds += [getattr(v, "total_seconds", lambda v=v: v)() for v in
                        rb.column(rb.schema.get_field_index(ent.SIM_TIME)).to_pylist()]
        if chunk.entity_path.endswith("/pos_err_m"):
            errors_of.add(chunk.entity_path.split("/")[2])
    log = read_log(DATASET6)
    assert landmarks is not None and len(landmarks) == len(log.landmarks) == 15
    assert sorted(tuple(round(c, 4) for c in p) for p in landmarks) == \
        sorted((round(lm.x_m, 4), round(lm.y_m, 4)) for lm in log.landmarks.values())
    assert 0.0 <= min(seconds) and 11.0 < max(seconds) <= 12.1  # the log's seconds, not steps or wall time
    said = (out / "logs" / "viewer.log").read_text()  # a lag of None ms, before: a replay has no clock ticks
    assert "no lag measured (it is measured from the simulated world's clock ticks, which this run has not)" in said
    assert "None" not in said
    assert errors_of == set(log.team)  # estimates and truth paired by their stamps


def test_a_replay_served_live_in_real_time_is_on_loopback(runs, tmp_path):
    out = tmp_path / "run"
    r = runs.run(out, "--source", f"mrclam:{DATASET6}", "--anchors", "landmarks", "--until-s", "8", "--realtime",
                 "--rerun", "serve", timeout=300)
    assert r.returncode == 0, r.stderr
    url = json.loads((out / "run.json").read_text())["rerun_web_viewer"]
    assert url.startswith("http://127.0.0.1:") and "live web viewer on 127.0.0.1 only" in r.stderr
    assert (out / "recording.rrd").stat().st_size > 0


def test_a_simulated_run_exported_as_a_log_runs_through_the_agents_as_in_process(runs, tmp_path):
    """The simulator as one source among others: its run, written as a log by
    `swarmloc sim --write-mrclam`, read back and replayed through the agent
    processes, gives the in-process replay of that log."""
    from swarmloc.cli import main

    folder = tmp_path / "log"
    assert main(["sim", "--seeds", "2", "--steps", "400", "--landmarks", "corners", "--methods", "dr",
                 "--write-mrclam", str(folder), "--out", str(tmp_path / "sim"), "--quiet", "--no-plots"]) == 0
    out = tmp_path / "run"
    r = runs.run(out, "--source", f"mrclam:{folder}", "--anchors", "landmarks", "--lockstep", timeout=300)
    assert r.returncode == 0, r.stderr
    log = read_log(folder)
    assert log.team == ("robot1", "robot2", "robot3", "robot4", "robot5") and len(log.landmarks) == 4
    config = ReplayConfig(anchors="landmarks")
    ref = run_replay("de-ekf", replay_inputs(log, config), log.landmarks, config)
    for i, rid in enumerate(log.team):
        got = read_grid(out / "estimates" / f"{rid}.csv", ref.stamps_s)
        rows = [g for g, row in enumerate(got) if row is not None]
        assert len(rows) == int(np.isfinite(ref.states[:, i, 0]).sum())
        assert max(float(np.max(np.abs(np.array(got[g]) - ref.states[g, i]))) for g in rows) <= 1e-9
    sim = json.loads((tmp_path / "sim" / "summary.json").read_text())["methods"]["dr"]["pos_mean_err_m"]
    swarm = json.loads((out / "summary.json").read_text())["methods"]["de-ekf"]["pos_mean_err_m"]
    assert swarm < sim  # the landmarks and the teammates help, as they do in the simulation


@pytest.mark.parametrize("fusion", ["pairwise", "relay"])
def test_the_simulated_swarm_on_a_time_stamped_rule_runs_its_scenario_on_time_stamped_agents(runs, tmp_path, fusion):
    """`swarm --fusion pairwise` (or relay) writes the scenario into the run folder as a
    log, with the filter settings of its noise, and replays it through the
    time-stamped agents: the estimates are the in-process replay's of that log,
    within 1e-9, with two inter-agent messages per robot-robot detection at most."""
    from simhub.config import ScenarioConfig
    from simhub.export import filter_settings_of

    out = tmp_path / "run"
    r = runs.run(out, "--fusion", fusion, "--robots", "3", "--steps", "300", "--p", "0.5", "--seed", "4",
                 "--lockstep", timeout=300, plots=True)
    assert r.returncode == 0, r.stderr
    config = ScenarioConfig(**json.loads((out / "scenario.json").read_text()))
    assert (config.robots, config.steps, config.p, config.fusion) == (3, 300, 0.5, fusion)
    settings = json.loads((out / "filter.json").read_text())
    assert settings == filter_settings_of(config)
    log = read_log(out / "log")
    assert log.team == ("robot1", "robot2", "robot3") and log.report.total() == 0
    replay = ReplayConfig(anchors="none", **settings)
    inputs = replay_inputs(log, replay)
    method = f"de-{fusion}"
    ref = run_replay(method, inputs, log.landmarks, replay)
    assert worst_on_grid(out, ref) <= 1e-9
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"] == "simulated:seed=4" and summary["fusion"] == fusion
    assert summary["anchors"] == "none" and summary["dataset_citation"] is None
    agents = summary["agents"]
    assert agents["fused"] == sum(ref.counts.fused.values()) > 0 and agents["rejected"] == 0
    sightings = sum(1 for item in inputs.inputs if item.kind == FRAME
                    for target, _, _ in item.sightings if target in log.team)
    assert 0 < agents["inter_agent_messages_out"] - agents["relay_parts_out"] <= 2 * sightings
    assert "simulated scenario (seed 4)" in (out / "summary.md").read_text()
    # The run's figures draw its estimates as the in-process replay's would: as many pixels of
    # the method's colour, well beyond what text and truth of that grey give with no estimate.
    truth = truth_on_grid(log, log.team, ref.stamps_s)
    plot_log_run(tmp_path / "ref", log.team, ref.stamps_s, {method: ref.states}, truth)
    plot_log_run(tmp_path / "none", log.team, ref.stamps_s, {method: np.full_like(ref.states, np.nan)}, truth)
    for plot in ("trajectories", "errors_over_time"):
        got, want, without = (colour_pixels(folder / f"{plot}.png", color_of(method))
                              for folder in (out / "plots", tmp_path / "ref", tmp_path / "none"))
        assert want > 2 * without and abs(got - want) <= 0.05 * want, (plot, got, want, without)


def test_a_log_without_landmarks_under_the_landmarks_policy_is_refused_in_one_line(tmp_path):
    """Before any process starts: every agent would stop on its empty landmark file."""
    from simhub.config import ScenarioConfig
    from simhub.export import write_mrclam
    from simhub.scenario import simulate

    write_mrclam(simulate(ScenarioConfig(robots=2, steps=20, landmarks="none"), 0), tmp_path / "log")
    out = tmp_path / "run"
    r = subprocess.run([*SWARMLOC, "swarm", "--source", f"mrclam:{tmp_path / 'log'}", "--anchors", "landmarks",
                        "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "no landmark" in lines[0] and "--anchors" in lines[0], r.stderr
    assert not (out / "run.json").exists()
