"""The distributed runtime with real processes over localhost Zenoh.

Every test runs the real `swarmloc swarm` command. A fixture kills, by PID,
every process a run started, even when the test fails.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import STATE_COLUMNS, run_de_ekf
from swarmloc.launch.topology import plan_topology

from tests.conftest import SWARMLOC



@pytest.mark.parametrize("viewer", [True, False])
def test_peer_mesh_connects_every_process_to_every_other_that_runs(viewer):
    team = ("r1", "r2", "r3")
    topo = plan_topology(team, router=False, viewer=viewer)
    procs = [topo.launcher, topo.simhub, *([topo.viewer] if viewer else []), *topo.agents.values()]
    assert (topo.viewer is not None) == viewer
    listening = [ep for p in procs for ep in p.listen]
    assert len(set(listening)) == len(procs) == len(listening)  # one port each
    for p in procs:
        assert p.mode == "peer"
        assert sorted(p.connect) == sorted(ep for ep in listening if ep not in p.listen)  # nobody absent


def read_states(path: Path, steps: int, robots: int) -> np.ndarray:
    rows = list(csv.DictReader(path.open()))
    assert len(rows) == steps * robots
    return np.array([[float(r[c]) for c in STATE_COLUMNS] for r in rows]).reshape(steps, robots, 9)


@pytest.mark.parametrize("p", [0.2, 0.5, 1.0])
def test_lockstep_swarm_equals_the_in_process_reference(runs, tmp_path, p):
    out = tmp_path / "run"
    r = runs.run(out, "--robots", "5", "--steps", "1000", "--seed", "3", "--p", str(p), "--lockstep", "--rerun", "none",
                 plots=True)
    assert r.returncode == 0, r.stderr
    got = read_states(out / "estimates" / "de-ekf.csv", 1000, 5)
    ref = run_de_ekf(simulate(ScenarioConfig(p=p), 3))
    assert np.max(np.abs(got - ref.states)) <= 1e-9
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"]["de-ekf"]["n_fused"] == sum(ref.fused.values())
    assert summary["methods"]["de-ekf"]["n_skipped"] == sum(ref.skipped.values())
    by_sight = summary["methods"]["de-ekf"]["n_skipped_by_sight"]
    assert by_sight == sum(ref.skipped_by_sight.values()) > 0  # the agents skip what the reference skips by sight
    assert {r: v["n_skipped_by_sight"] for r, v in summary["methods"]["de-ekf"]["per_robot"].items()} == \
        ref.skipped_by_sight
    t = summary["transport"]
    assert t["missing_estimates"] == 0
    assert t["inter_agent_messages"] <= 2 * t["detections"] + 1000 // 100
    run = json.loads((out / "run.json").read_text())
    assert run["key_prefix"] == "swarmloc/team" and run["zenoh"]["connect_endpoints_for_clients"]
    for plot in ("trajectory", "errors_over_time", "nees_over_time"):
        assert (out / "plots" / f"{plot}.png").stat().st_size > 0, plot
    # No tap, so no clock seen: the stationary robot of each step comes from the schedule.
    rows = list(csv.DictReader((out / "transport_per_step.csv").open()))
    stood = [step.tick.stationary for step in simulate(ScenarioConfig(p=p), 3).steps]
    assert [r["stationary"] for r in rows] == stood and len(set(stood)) > 1
    counted = ("detections_by_moving_robots", "anchors", "requests", "replies")
    assert {r[c] for r in rows for c in counted} == {""}  # nothing counted on the wire: empty, not 0
    assert t["inter_agent_messages_tapped"] is None and t["inter_agent_messages_per_kind_tapped"] is None


def test_messages_only_on_detections(runs, tmp_path):
    """With the tap, count every inter-agent message per step on the wire."""
    out = tmp_path / "run"
    r = runs.run(out, "--robots", "5", "--steps", "300", "--seed", "1", "--p", "0.05", "--tap")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "transport_per_step.csv").open()))
    assert len(rows) == 300
    quiet = 0
    unasked = 0
    for row in rows:
        k, det = int(row["step"]), int(row["detections_by_moving_robots"])
        anchors, req, rep = int(row["anchors"]), int(row["requests"]), int(row["replies"])
        assert anchors == (1 if k % 100 == 0 else 0), row
        # One request and one reply per detection, but for a detection of the
        # anchor whose belief the observer already has for this period, and one
        # that places the target clearly after the observer (it would refuse).
        assert req == rep <= det, row
        unasked += det - req
        if det == 0 and k % 100:
            quiet += 1
            assert anchors + req + rep == 0
    assert quiet > 100  # most steps at p = 0.05 have no detection
    t = json.loads((out / "summary.json").read_text())["transport"]
    assert t["anchor_reused"] + t["skipped_by_sight"] == unasked
    assert t["skipped_by_sight"] > 0
    assert t["inter_agent_messages"] == t["inter_agent_messages_tapped"]
    assert t["inter_agent_messages"] <= 2 * t["detections"] + 3


@pytest.mark.parametrize("fusion", ["ci", "split-ci"])
def test_a_lockstep_swarm_on_each_fusion_rule_equals_the_in_process_reference(runs, tmp_path, fusion):
    """Real processes over Zenoh: the rule's shared part crosses the wire, and
    still two messages at most per detection."""
    out = tmp_path / "run"
    r = runs.run(out, "--robots", "4", "--steps", "300", "--seed", "2", "--p", "0.5", "--lockstep", "--rerun", "none",
                 "--fusion", fusion)
    assert r.returncode == 0, r.stderr
    got = read_states(out / "estimates" / f"de-{fusion}.csv", 300, 4)
    sc = simulate(ScenarioConfig(robots=4, steps=300, p=0.5, fusion=fusion), 2)
    ref = run_de_ekf(sc, fusion=fusion)
    assert np.max(np.abs(got - ref.states)) <= 1e-9
    assert np.max(np.abs(got - run_de_ekf(sc).states)) > 1e-4
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"][f"de-{fusion}"]["n_fused"] == sum(ref.fused.values()) > 0
    t = summary["transport"]
    assert t["inter_agent_messages"] <= 2 * t["detections"] + 300 // 100
    assert t["rejections"]["agents"] == 0  # every belief carried what the rule needs


def test_router_mode_gives_the_same_estimates(runs, tmp_path):
    out = tmp_path / "run"
    r = runs.run(out, "--robots", "4", "--steps", "200", "--seed", "8", "--p", "0.5", "--router")
    assert r.returncode == 0, r.stderr
    got = read_states(out / "estimates" / "de-ekf.csv", 200, 4)
    ref = run_de_ekf(simulate(ScenarioConfig(robots=4, steps=200, p=0.5), 8))
    assert np.max(np.abs(got - ref.states)) <= 1e-9
    assert json.loads((out / "run.json").read_text())["zenoh"]["topology"] == "router"
    assert not (out / "plots").exists()  # --no-plots, which tests.conftest.Runs passes
    # status.json is fresh at the end, not a second old.
    assert json.loads((out / "status.json").read_text()) == {"step": 199, "dead": [], "done": True, "interrupted": False}


def test_killed_agent_is_reported_and_the_others_finish(runs, tmp_path):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", "5", "--steps", "3000", "--seed", "2", "--p", "0.3")
    deadline = time.monotonic() + 60
    victim = None
    while time.monotonic() < deadline:
        try:
            status = json.loads((out / "status.json").read_text())
            victim = json.loads((out / "run.json").read_text())["processes"]["agent-r3"]
        except (OSError, ValueError, KeyError):
            status = {"step": -1}
        if status["step"] > 300 and victim:
            break
        time.sleep(0.05)
    assert victim, "the run never got going"
    os.kill(victim, signal.SIGKILL)
    _, stderr = p.communicate(timeout=120)
    assert p.returncode != 0
    assert "agent r3 died (SIGKILL)" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert any("r3" in f for f in summary["failures"])
    states = read_states(out / "estimates" / "de-ekf.csv", 3000, 5)
    others = [0, 1, 3, 4]
    assert np.all(np.isfinite(states[:, others]))  # everyone else finished every step
    assert np.isnan(states[-1, 2, 0])  # r3 did not
    lost = sum(summary["agents"][r]["skipped_lost"] for r in ("r1", "r2", "r4", "r5"))
    assert lost > 0


def test_realtime_run_accounts_for_every_detection_and_times_every_detection_step(runs, tmp_path):
    """Real time at 20 Hz (20 s). A late reply is skipped, so how many are fused
    depends on the machine's speed; that every detection gets exactly one
    outcome, and that every step is timed, does not."""
    out = tmp_path / "real"
    r = runs.run(out, "--robots", "5", "--steps", "400", "--seed", "3", "--p", "0.5", "--realtime", "--tap")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    t = s["transport"]
    assert s["mode"] == "realtime" and isinstance(t["late_steps"], int)
    assert t["missing_estimates"] == 0
    for a in s["agents"].values():
        assert a["done_step"] == 399
        assert a["fused"] + a["gated"] + a["degenerate"] + a["skipped"] == a["robot_detections"] > 0
    assert t["detections"] == t["detections_tapped"]
    # Every step with detections of a teammate is timed end to end, inside the agents, and by the tap.
    assert t["latency_all_detection_steps_ms"]["n"] == t["in_agent_latency_ms"]["n"] > 0
    assert 0 < t["latency_ms"]["n"] <= t["latency_all_detection_steps_ms"]["n"]
    assert t["observed_latency_ms"]["n"] > 0


def test_ctrl_c_stops_every_process(runs, tmp_path):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", "3", "--steps", "100000", "--seed", "0", "--p", "0.3")
    deadline = time.monotonic() + 60
    pids: list[int] = []
    while time.monotonic() < deadline:
        try:
            if json.loads((out / "status.json").read_text())["step"] > 50:
                pids = list(json.loads((out / "run.json").read_text())["processes"].values())
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    assert pids
    p.send_signal(signal.SIGINT)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr
    assert "SIGINT: stopping every process" in stderr
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert json.loads((out / "summary.json").read_text())["interrupted"] is True


@pytest.mark.parametrize(
    "args",
    [
        ["agent", "--id", "bad/id"],
        ["agent", "--id", "r9"],
        ["agent", "--id", "r1", "--listen", "tcp/0.0.0.0:7447"],
        ["agent", "--id", "r1", "--connect", "nonsense"],
        ["router", "--listen", "tcp/10.1.2.3:7447"],
        ["swarm", "--robots", "0"],
        ["swarm", "--speed", "0"],
        ["swarm", "--team", "a/b"],
        ["swarm", "--lockstep", "--realtime"],
        ["swarm", "--barrier-timeout-s", "0"],
        ["swarm", "--reply-timeout-s", "-1"],
        ["swarm", "--robot-ids", "a,a"],
        ["agent", "--id", "r1", "--robot-ids", "a,b"],
        ["agent", "--id", "r1", "--fusion", "nonsense"],
        ["swarm", "--source", "mrclam:/nonexistent", "--fusion", "split-ci"],
        ["swarm", "--source", "mrclam:/nonexistent", "--fusion", "nonsense"],
        ["agent", "--id", "r1", "--resume", "nofile.json"],
    ],
)
def test_bad_runtime_arguments_print_one_line_and_exit_1(args):
    r = subprocess.run([*SWARMLOC, *args], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], r.stderr


@pytest.mark.parametrize("fusion", ["pairwise", "relay"])
@pytest.mark.parametrize("args", [["agent", "--id", "r1"], ["collect", "--out", "runs/not-written"]])
def test_the_simulated_swarms_stepped_agents_refuse_the_time_stamped_rules_in_one_line(args, fusion):
    """The pairwise and relay rules run on time-stamped agents (swarm, --source, --anchors) and in process."""
    r = subprocess.run([*SWARMLOC, *args, "--fusion", fusion], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--fusion {fusion}" in lines[0] and "time-stamped agents" in lines[0], r.stderr


@pytest.mark.parametrize("args", [["agent", "--id", "r1", "--anchors", "stationary"],
                                  ["swarm", "--source", "mrclam:logs/none", "--anchors", "schedule"]])
def test_the_relay_rule_under_a_standing_anchor_policy_is_refused_in_one_line(args, tmp_path):
    """The centralized filter the relay rule runs has no standing anchors: landmarks, or none."""
    r = subprocess.run([*SWARMLOC, *args, "--fusion", "relay", "--out", str(tmp_path / "run")] if args[0] == "swarm"
                       else [*SWARMLOC, *args, "--fusion", "relay"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "no standing anchors" in lines[0] and args[-1] in lines[0], r.stderr


@pytest.mark.parametrize("flag, named", [(["--tap"], "--tap"), (["--restart"], "--restart"),
                                         (["--inject-loss", "0.1"], "--inject-"),
                                         (["--anchors", "stationary"], "--anchors"), (["--until-s", "5"], "--until-s"),
                                         (["--robot-ids", "a,b"], "--robot-ids")])
def test_a_pairwise_swarm_refuses_the_stepped_agents_and_the_real_logs_flags_in_one_line(tmp_path, flag, named):
    """`swarm --fusion pairwise` runs the scenario on time-stamped agents; what they cannot take, it names."""
    out = tmp_path / "run"
    r = subprocess.run([*SWARMLOC, "swarm", "--fusion", "pairwise", "--out", str(out), *flag], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0] and "--fusion pairwise" in lines[0], r.stderr
    assert not out.exists()  # refused before anything is written


@pytest.mark.parametrize("args, named", [
    (["sim", "--until-s", "-5"], "go with --source"), (["sim", "--blind", "robot9"], "go with --source"),
    (["sim", "--filter-config", "nofile.json"], "go with --source"), (["swarm", "--anchors", "stationary"],
                                                                      "go with --source"),
    (["swarm", "--speed", "5"], "--speed goes with --realtime"),
    (["swarm", "--source", "mrclam:/nonexistent", "--lockstep", "--speed", "5"], "--speed goes with --realtime"),
    (["swarm", "--rerun-keep-chunks"], "--rerun-keep-chunks goes with a recording"),
    (["sim", "--source", "mrclam:/nonexistent", "--seeds", "0:5"], "--seeds set the simulated scenario"),
    (["swarm", "--source", "mrclam:/nonexistent", "--robots", "3", "--seed", "2"],
     "--robots, --seed set the simulated scenario")])
def test_a_flag_the_run_would_ignore_is_refused_in_one_line_and_nothing_is_written(tmp_path, args, named):
    out = tmp_path / "run"
    r = subprocess.run([*SWARMLOC, *args, "--out", str(out)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], r.stderr
    assert not out.exists()


def test_a_running_agent_logs_counts_and_survives_bad_messages(runs, tmp_path):
    """A stranger joins an insecure mesh (`--insecure`) and sends garbage to r2's keys mid-run."""
    import msgpack

    from protocol.session import ZenohOptions, open_session

    out = tmp_path / "run"
    p = runs.start(out, "--robots", "5", "--steps", "1500", "--seed", "6", "--p", "0.5", "--insecure")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if json.loads((out / "status.json").read_text())["step"] > 100:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    endpoints = json.loads((out / "run.json").read_text())["zenoh"]["connect_endpoints_for_clients"]
    bad = [
        b"\xc1not msgpack",
        msgpack.packb({"kind": "odom", "v": [1, 0], "sender": "r2", "stamp_s": float("nan"), "step": 5,
                       "v_mps": 0.1, "omega_radps": 0.0, "dt_s": 0.05, "n_detections": 0}),
        msgpack.packb({"kind": "belief", "v": [9, 0]}),
    ]
    with open_session(ZenohOptions("peer", (), tuple(endpoints))) as s:
        pubs = [s.declare_publisher(f"swarmloc/team/robot/r2/{leaf}") for leaf in ("odom", "belief/reply/r1")]
        until = time.monotonic() + 20
        while not all(p.matching_status.matching for p in pubs) and time.monotonic() < until:
            time.sleep(0.02)  # the links to r2 are up once its subscribers match
        assert all(p.matching_status.matching for p in pubs)
        for raw in bad:
            for pub in pubs:
                pub.put(raw)
        time.sleep(0.3)
    _, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    report = json.loads((out / "agents" / "r2.json").read_text())
    assert report["rejected"] == 2 * len(bad) and report["refused_by_kind"] == {"undecodable": 2 * len(bad)}
    rejections = json.loads((out / "summary.json").read_text())["transport"]["rejections"]
    assert rejections["agents"] == 2 * len(bad) and rejections["total"] >= 2 * len(bad)
    assert rejections["per_agent"]["r2"] == 2 * len(bad) and rejections["by_kind"]["undecodable"] == 2 * len(bad)
    log = (out / "logs" / "agent-r2.log").read_text()
    assert log.count("refused (undecodable)") == 1  # one line per kind per interval
    assert f"refused in all: undecodable {2 * len(bad)}" in log
    got = read_states(out / "estimates" / "de-ekf.csv", 1500, 5)
    ref = run_de_ekf(simulate(ScenarioConfig(steps=1500, p=0.5), 6))
    assert np.max(np.abs(got - ref.states)) <= 1e-9


def test_a_zenoh_config_file_cannot_open_the_node_to_the_network(tmp_path):
    """A file that sets no listen endpoints falls back to zenoh's default,
    which listens on every interface: refused without --allow-remote."""
    conf = tmp_path / "z.json5"
    conf.write_text('{mode: "router"}\n')
    r = subprocess.run([*SWARMLOC, "router", "--config", str(conf)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "not loopback" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
