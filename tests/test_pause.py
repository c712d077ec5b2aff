"""A paused agent (SIGSTOP for 15 s, as in a radio blackout, then SIGCONT) rejoins.

Zenoh's 10 s lease ends its links meanwhile: the others go on without it.
On SIGCONT it finds the simhub gone without an End, so it waits for it
instead of leaving; its links come back, the simhub sends it the odometry of
the steps it missed, it dead-reckons through them and takes the next ones.
Its track has a gap (no estimate for those steps), counted in summary.json,
and no failure.
"""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import run_de_ekf
from tests.conftest import wait_for_step
from tests.test_swarm import read_states

ROBOTS, SEED, P = 3, 4, 0.5


# Lockstep outruns the wall clock once the paused agent is dropped: how far
# depends on the machine (4300 to 6200 steps here), and so does how far off
# r2 comes back. Real time runs at twice the wall clock (the pause is 600
# steps long): r2 comes back some 800 steps in. Each run is made long enough
# to go on well after the agent comes back, and r2 is judged over the run's
# last 200 steps.
@pytest.mark.parametrize("mode, steps", [(("--realtime", "--speed", "2"), 1800), (("--lockstep",), 9000)],
                         ids=["realtime", "lockstep"])
def test_an_agent_paused_for_15_s_rejoins_and_recovers(runs, tmp_path, mode, steps):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", str(ROBOTS), "--steps", str(steps), "--seed", str(SEED), "--p", str(P), *mode)
    wait_for_step(out, 200)
    pid = json.loads((out / "run.json").read_text())["processes"]["agent-r2"]
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(15.0)
    finally:
        os.kill(pid, signal.SIGCONT)
    _, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr
    log = (out / "logs" / "agent-r2.log").read_text()
    assert "without ending the run" in log and "is back: rejoining" in log
    report = json.loads((out / "agents" / "r2.json").read_text())
    simhub = json.loads((out / "simhub.json").read_text())
    assert "r2" in simhub["rejoined"] and simhub["missed_steps_sent"] >= report["missed_steps"] > 0
    assert report["done_step"] == steps - 1
    summary = json.loads((out / "summary.json").read_text())
    # The gap: the steps it dead-reckoned from the odometry sent to it, any it lost outright,
    # and the estimates it published as it woke, before its links were back.
    assert summary["failures"] == [] and report["missed_steps"] + report["lost_steps"] <= summary["gaps"]["r2"] < steps - 200

    got = read_states(out / "estimates" / "de-ekf.csv", steps, ROBOTS)
    sc = simulate(ScenarioConfig(steps=steps, robots=ROBOTS, p=P), SEED)
    ref = run_de_ekf(sc).states
    truth = np.array([[[t.x_m, t.y_m] for t in step.truth] for step in sc.steps])
    back = int(np.flatnonzero(np.isnan(got[:, 1, 0]))[-1]) + 1  # after its last gap
    assert back + 500 <= steps, f"r2 came back at step {back} of {steps}: the run is too short to judge it"
    tail = slice(steps - 200, steps)  # well after it came back
    came_back = slice(back, back + 20)

    def position_variance_m2(states: np.ndarray, rows: slice) -> float:
        return float(np.mean(states[rows, 1, 3] + states[rows, 1, 6]))  # cxx + cyy

    def error_m(states: np.ndarray, rows: slice) -> float:
        return float(np.mean(np.linalg.norm(states[rows, 1, :2] - truth[rows, 1], axis=1)))

    var_back, var_tail, var_ref = (position_variance_m2(got, came_back), position_variance_m2(got, tail),
                                   position_variance_m2(ref, tail))
    err_back, err_tail, err_ref = error_m(got, came_back), error_m(got, tail), error_m(ref, tail)
    print(f"{' '.join(mode)}: gap {summary['gaps']['r2']} steps, back at step {back}: r2 {err_back:.3f} m off, position "
          f"variance {var_back:.2e} m^2; over the last 200 steps {err_tail:.3f} m and {var_tail:.2e} m^2, "
          f"uninterrupted {err_ref:.3f} m and {var_ref:.2e} m^2")
    # It takes part again: its teammates' detections bring its uncertainty, grown over the
    # dead-reckoned gap, back to an uninterrupted run's.
    assert var_tail <= 1.5 * var_ref and var_tail < var_back / 4, (var_back, var_tail, var_ref)
    # Its error stays bounded. The paper's filter is overconfident: after a long gap it may
    # keep an offset of some centimetres (0.134 m against 0.070 m uninterrupted, once), so
    # this is no closer comparison than that; a team that lost it would be far off.
    assert np.isfinite(err_tail) and err_tail < 0.3, err_tail
