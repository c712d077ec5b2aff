"""``swarmloc swarm --restart``: an agent killed mid-run starts again from its persisted belief and rejoins."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

from agent.node import AgentNode
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import run_de_ekf
from tests.conftest import wait_for_step
from tests.fakebus import run_lockstep, settings_for
from tests.test_swarm import read_states

ROBOTS, SEED, P, STEPS = 3, 4, 0.5, 1000


def test_a_snapshot_resumes_the_same_belief_and_a_bad_one_is_refused():
    sc = simulate(ScenarioConfig(steps=50, robots=ROBOTS, p=P), SEED)
    bus, _ = run_lockstep(sc)
    snap = bus.nodes["r2"].snapshot()
    assert snap is not None and snap["done_step"] == 49
    fresh = AgentNode(settings_for(sc, "r2"))
    fresh.resume(json.loads(json.dumps(snap)))
    assert fresh.snapshot() == snap
    for bad in ({**snap, "robot": "r3"}, {**snap, "cov": [1.0]}, {**snap, "pose": [float("nan"), 0, 0]}, {}):
        with pytest.raises(ValueError):
            AgentNode(settings_for(sc, "r2")).resume(bad)


def test_a_split_ci_snapshot_keeps_the_independent_part_and_a_broken_one_is_refused():
    sc = simulate(ScenarioConfig(steps=50, robots=ROBOTS, p=P, fusion="split-ci"), SEED)
    bus, _ = run_lockstep(sc)
    snap = bus.nodes["r2"].snapshot()
    assert snap["fusion"] == "split-ci" and len(snap["shared"]) == 6
    fresh = AgentNode(settings_for(sc, "r2"))
    fresh.resume(json.loads(json.dumps(snap)))
    assert fresh.snapshot() == snap and fresh.filter.fusion.shared() == tuple(snap["shared"])
    too_big = [10 * v for v in snap["cov"]]  # an independent part larger than the whole
    for bad in ({k: v for k, v in snap.items() if k != "shared"}, {**snap, "shared": too_big},
                {**snap, "fusion": "ekf"}):
        with pytest.raises(ValueError):
            AgentNode(settings_for(sc, "r2")).resume(bad)


def test_a_killed_agent_is_restarted_and_rejoins(runs, tmp_path):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", str(ROBOTS), "--steps", str(STEPS), "--seed", str(SEED), "--p", str(P),
                   "--realtime", "--speed", "2", "--restart")
    wait_for_step(out, 300)
    belief = out / "agents" / "r2.belief.json"
    assert json.loads(belief.read_text())["done_step"] > 200  # persisted while it ran
    os.kill(json.loads((out / "run.json").read_text())["processes"]["agent-r2"], signal.SIGKILL)
    _, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr
    assert "agent r2 died (SIGKILL)" in stderr and "restarting it from its last belief (1)" in stderr
    assert json.loads((out / "run.json").read_text())["restarts"] == {"r2": 1}
    log = (out / "logs" / "agent-r2.restart1.log").read_text()
    assert "resumed from its belief after step" in log
    report = json.loads((out / "agents" / "r2.json").read_text())
    assert report["done_step"] == STEPS - 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failures"] == [] and summary["gaps"]["r2"] > 0
    got = read_states(out / "estimates" / "de-ekf.csv", STEPS, ROBOTS)
    sc = simulate(ScenarioConfig(steps=STEPS, robots=ROBOTS, p=P), SEED)
    truth = np.array([[[t.x_m, t.y_m] for t in step.truth] for step in sc.steps])
    tail = slice(STEPS - 200, STEPS)
    err = np.mean(np.linalg.norm(got[tail, 1, :2] - truth[tail, 1], axis=1))
    err_ref = np.mean(np.linalg.norm(run_de_ekf(sc).states[tail, 1, :2] - truth[tail, 1], axis=1))
    print(f"restarted r2's mean error over the last 200 steps {err:.3f} m, uninterrupted {err_ref:.3f} m, "
          f"gap {summary['gaps']['r2']} steps")
    assert err < err_ref + 0.05


def test_a_dead_router_is_restarted_and_the_team_goes_on(runs, tmp_path):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", str(ROBOTS), "--steps", str(STEPS), "--seed", str(SEED), "--p", str(P),
                   "--realtime", "--speed", "2", "--router", "--restart")
    wait_for_step(out, 300)
    os.kill(json.loads((out / "run.json").read_text())["processes"]["router"], signal.SIGKILL)
    _, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr
    assert "the router died (SIGKILL); restarting it (1)" in stderr
    assert json.loads((out / "run.json").read_text())["restarts"] == {"router": 1}
    for rid in ("r1", "r2", "r3"):
        assert json.loads((out / "agents" / f"{rid}.json").read_text())["done_step"] == STEPS - 1
    assert json.loads((out / "summary.json").read_text())["failures"] == []


# Lockstep goes as fast as the machine (1000 steps took 1.4 s on an idle host, and
# once the run was over before the kill came; the kill, sent once step 300 is seen,
# has landed between steps 470 and 800): it runs 6 times longer, so that the kill lands well
# inside it and 700 steps after the restart are still to come.
@pytest.mark.parametrize("mode, steps", [("--lockstep", 6 * STEPS), ("--realtime", STEPS)])
def test_a_killed_simhub_is_restarted_and_the_team_goes_on(runs, tmp_path, mode, steps):
    """The new simhub computes the world again up to the newest step estimated,
    sends each agent the odometry it missed (each keeps what it has), and goes
    on. The agents never stop: at most the step in flight is lost to each."""
    out = tmp_path / "run"
    p = runs.start(out, "--robots", str(ROBOTS), "--steps", str(steps), "--seed", str(SEED), "--p", str(P),
                   mode, *(("--speed", "2") if mode == "--realtime" else ()), "--restart")
    wait_for_step(out, 300)
    os.kill(json.loads((out / "run.json").read_text())["processes"]["simhub"], signal.SIGKILL)
    _, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr
    assert "the simhub died (SIGKILL) after step" in stderr and "restarting it (1)" in stderr
    assert json.loads((out / "run.json").read_text())["restarts"] == {"simhub": 1}
    simhub = json.loads((out / "simhub.json").read_text())
    assert simhub["resumed_after_step"] >= 300 and simhub["steps"] == steps
    assert "resumed after step" in (out / "logs" / "simhub.restart1.log").read_text()
    reports = [json.loads((out / "agents" / f"r{i}.json").read_text()) for i in (1, 2, 3)]
    assert all(r["done_step"] == steps - 1 for r in reports)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failures"] == []
    assert sum(r["missed_steps"] + r["lost_steps"] for r in reports) <= sum(summary["gaps"].values()) <= 30
    got = read_states(out / "estimates" / "de-ekf.csv", steps, ROBOTS)
    sc = simulate(ScenarioConfig(steps=steps, robots=ROBOTS, p=P), SEED)
    ref = run_de_ekf(sc).states
    truth = np.array([[[t.x_m, t.y_m] for t in step.truth] for step in sc.steps])
    # 200 steps from 500 after the restart (or the last 200): far enough for the gap to
    # be corrected, near enough that the two runs have not drifted apart (an overconfident
    # filter's error wanders, and a long run's end would compare two draws of it).
    start = min(simhub["resumed_after_step"] + 500, steps - 200)
    judged = slice(start, start + 200)
    err = np.mean(np.linalg.norm(got[judged, :, :2] - truth[judged], axis=2))
    err_ref = np.mean(np.linalg.norm(ref[judged, :, :2] - truth[judged], axis=2))
    print(f"{mode}: after a simhub restart at step {simhub['resumed_after_step']}, mean error over steps "
          f"{start} to {start + 199} {err:.3f} m, uninterrupted {err_ref:.3f} m; gaps {summary['gaps']}")
    assert err < err_ref + 0.05
