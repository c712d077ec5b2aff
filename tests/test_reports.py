"""What runs report: summary fields, latency percentiles, pooled metrics, and
the help and error texts a user reads."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np

from agent.histogram import MAX_S, LatencyHistogram
from simhub.config import ScenarioConfig
from swarmloc.eval.evaluate import SeedResult, aggregate, method_seed_result
from swarmloc.eval.methods import MethodResult
from swarmloc.launch.swarm import SwarmRequest, SwarmRun

ROOT = Path(__file__).resolve().parents[1]
SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))


def test_a_latency_beyond_the_histogram_is_not_reported_as_its_last_edge():
    h = LatencyHistogram()
    for _ in range(98):
        h.add(0.002)
    h.add(2 * MAX_S)
    h.add(3 * MAX_S)
    s = h.summary_ms()
    assert s["n"] == 100 and s["n_beyond_max"] == 2
    assert s["p50"] is not None and s["p50"] < 2.1
    assert s["p99"] is None  # beyond the last edge: unknown, not 10 s
    assert math.isinf(h.percentile_s(99))


def _result(states: np.ndarray) -> MethodResult:
    zeros = {"r1": 0}
    return MethodResult("de-ekf", states, zeros, zeros, zeros, zeros, zeros)


def test_position_rmse_over_seeds_is_pooled_not_a_mean_of_rmses():
    steps = 10
    truth = np.zeros((steps, 1, 3))
    unit = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 1.0])
    seeds = []
    for seed, err_m in ((0, 0.1), (1, 0.5)):
        states = np.zeros((steps, 1, 9))
        states[:, 0, 0] = err_m
        states[:, 0, 3:] = unit
        res = method_seed_result(_result(states), truth, ("r1",), keep_states=False)
        seeds.append(SeedResult(seed, ("r1",), np.arange(steps) * 0.05, None, {"de-ekf": res}))
    m = aggregate(seeds, ["de-ekf"])["de-ekf"]
    assert math.isclose(m["pos_rmse_m"], math.sqrt((0.1**2 + 0.5**2) / 2))  # not (0.1 + 0.5) / 2
    assert math.isclose(m["pos_mean_err_m"], 0.3)
    assert math.isclose(m["per_robot"]["r1"]["pos_rmse_m"], m["pos_rmse_m"])


def test_a_swarm_records_the_scenario_it_ran(tmp_path):
    run = SwarmRun(SwarmRequest(ScenarioConfig(robots=2), seed=1, out_dir=tmp_path, scenario_name="lab-trial"))
    assert run.record["scenario"] == "lab-trial"


def test_swarm_help_gives_the_swarms_own_landmark_default():
    out = subprocess.run([SWARMLOC, "swarm", "--help"], capture_output=True, text=True, timeout=60).stdout
    text = " ".join(out.split())
    entry = text.split("--landmarks {corners,none} known landmarks", 1)[1].split("--landmark-p", 1)[0]
    assert "(default: none)" in entry


def test_help_texts_print_no_doubled_percent_signs():
    for command in ("swarm", "sim", "agent", "simhub", "viewer", "router", "view"):
        out = subprocess.run([SWARMLOC, command, "--help"], capture_output=True, text=True, timeout=60).stdout
        assert "%%" not in out, command
        assert "95 % ellipse" in out or command != "viewer"


def test_a_bad_setting_on_the_command_line_names_its_flag(tmp_path):
    r = subprocess.run([SWARMLOC, "sim", "--robots", "0", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert r.stderr.strip() == "swarmloc sim: error: --robots must be >= 1"


def test_a_bad_setting_in_a_config_file_names_the_file(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text('{"p": 1.5}')
    r = subprocess.run([SWARMLOC, "sim", "--config", str(cfg), "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert r.stderr.strip() == f"swarmloc sim: error: {cfg}: p must be in [0, 1]"


def test_the_rerun_sdk_floor_has_the_scalars_archetype():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (rerun,) = [d for d in deps if d.startswith("rerun-sdk")]
    floor = tuple(int(x) for x in rerun.split(">=")[1].split(",")[0].split("."))
    assert floor >= (0, 23)  # rr.Scalars came in 0.23
