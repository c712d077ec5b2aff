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
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["viewer"]
    (rerun,) = [d for d in deps if d.startswith("rerun-sdk")]
    floor = tuple(int(x) for x in rerun.split(">=")[1].split(",")[0].split("."))
    assert floor >= (0, 23)  # rr.Scalars came in 0.23


def test_an_agents_settings_come_from_the_scenario_settings_it_names_and_no_others():
    """``ScenarioConfig.AGENT_SETTINGS`` (what `swarmloc agent` takes as flags)
    lists exactly what ``agent_settings`` reads."""
    import dataclasses

    base = ScenarioConfig()
    probe = {"robots": 6, "robot_ids": "a,b,c,d,e", "period_steps": 7, "sigma_v_mps": 0.3, "sigma_omega_radps": 0.2,
             "range_std_m": 0.05, "bearing_std_rad": 0.02, "gate_nis": 13.8, "sight_margin_sigma": 2.0,
                 "fusion": "ci"}
    assert set(probe) == set(ScenarioConfig.AGENT_SETTINGS)
    names_robots = {"robots": 5}
    for f in dataclasses.fields(ScenarioConfig):
        if f.name in ("robots", "robot_ids", "landmarks"):
            continue
        value = probe.get(f.name)
        if value is None:  # any other setting: the agent must not depend on it
            default = getattr(base, f.name)
            value = (default * 0.5 + 0.01) if isinstance(default, float) else default
        changed = dataclasses.replace(base, **{f.name: value})
        same = changed.agent_settings("r1", 3) == base.agent_settings("r1", 3)
        assert same == (f.name not in ScenarioConfig.AGENT_SETTINGS), f.name
    named = dataclasses.replace(base, **names_robots, robot_ids="a,b,c,d,e")
    assert named.agent_settings("a", 3).team == ("a", "b", "c", "d", "e")


def test_robot_names_may_not_be_landmark_ids(tmp_path):
    r = subprocess.run([SWARMLOC, "sim", "--robot-ids", "L1,L2,r3", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert r.stderr.strip() == "swarmloc sim: error: --robot-ids names L1, L2, which is also a landmark's id"
    ok = subprocess.run([SWARMLOC, "sim", "--robot-ids", "L1,L2,r3", "--landmarks", "none", "--steps", "20",
                         "--seeds", "0", "--no-plots", "--quiet", "--out", str(tmp_path / "y")],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr


def test_robot_names_set_the_team_size_over_a_config_file(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text('{"robots": 5}')
    r = subprocess.run([SWARMLOC, "sim", "--config", str(cfg), "--robot-ids", "a,b,c", "--steps", "20", "--seeds", "0",
                        "--no-plots", "--quiet", "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    import json
    assert json.loads((tmp_path / "x" / "summary.json").read_text())["n_robots"] == 3


def test_the_readme_is_a_users_guide_of_at_most_15000_characters():
    from pathlib import Path

    raw = (Path(__file__).resolve().parents[1] / "README.md").read_bytes()
    assert len(raw) <= 15_000  # bytes, so characters too


def test_a_reused_swarm_folder_loses_every_kind_of_runs_outputs_but_the_inputs_it_holds(tmp_path):
    """A stepped run after a pairwise one, or a replay after either, leaves
    nothing of the other behind; a log or filter config kept in the folder
    that the new run reads is not removed, nor is a file of the user's."""
    from swarmloc.launch.outputs import clear_swarm_folder

    out = tmp_path / "run"
    for name in ("log", "tum", "estimates", "plots", "agents"):
        (out / name).mkdir(parents=True)
        (out / name / "x.txt").write_text("old")
    for name in ("filter.json", "scenario.json", "truth.csv", "transport_per_step.csv", "status.json",
                 "summary.json", "notes.txt"):
        (out / name).write_text("old")
    clear_swarm_folder(out, (out / "log", out / "filter.json", None))
    assert sorted(p.name for p in out.iterdir()) == ["filter.json", "log", "notes.txt"]
    clear_swarm_folder(out)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_a_log_runs_plots_are_drawn_for_a_method_with_no_estimate_beside_one_with_estimates(tmp_path):
    """A method with no estimate (NaN) leaves its line out; a run with no
    estimate at all still gets both figures (matplotlib cannot draw a log
    axis with nothing positive on it)."""
    from swarmloc.eval.plots import plot_log_run

    stamps = np.arange(50) * 0.1
    truth = np.zeros((50, 2, 3))
    truth[..., 0] = stamps[:, None]
    good = np.zeros((50, 2, 9))
    good[..., :3] = truth + 0.01
    good[..., 3] = good[..., 6] = good[..., 8] = 1e-4
    none = np.full((50, 2, 9), np.nan)
    for name, states in (("both", {"de-ekf": good, "de-pairwise": none}), ("empty", {"de-pairwise": none})):
        plot_log_run(tmp_path / name, ("a", "b"), stamps, states, truth)
        assert sorted(p.name for p in (tmp_path / name).iterdir()) == ["errors_over_time.png", "trajectories.png"]


def test_a_swarms_figure_that_fails_is_said_in_one_line_and_the_run_goes_on(capsys):
    from swarmloc.launch.outputs import draw_plots

    def broken():
        raise ValueError("no room")

    for who in ("swarm", "collect"):
        draw_plots(who, broken)
        assert capsys.readouterr().err.splitlines() == [f"{who}: the plots could not be drawn (ValueError: no room)"]


def test_a_swarm_stopped_before_its_first_step_writes_its_folder_and_no_plots(tmp_path):
    """Ctrl-C while the processes start: nothing to plot, and run.json is still written."""
    from protocol.keys import Keys
    from swarmloc.launch.collector import Collector
    from swarmloc.launch.outputs import summarize_run

    col = Collector(Keys(), ("r1", "r2"), 0)
    record = {"scenario": "paper", "mode": "lockstep", "speed": None, "config": {"p": 0.2, "fusion": "ekf"}}
    summary = summarize_run(tmp_path, col, np.zeros(0), 3, record, [], True, False)
    assert summary["interrupted"] and summary["n_steps"] == 0
    assert (tmp_path / "run.json").is_file() and (tmp_path / "summary.json").is_file()
    assert not (tmp_path / "plots").exists()


def test_the_nees_band_of_a_log_run_widens_where_fewer_robots_are_scored():
    from swarmloc.eval.metrics import anees_bounds
    from swarmloc.eval.plots import band_of_means

    lo, hi = band_of_means(np.array([0, 1, 5, 5, 2]))
    assert np.isnan(lo[0]) and np.isnan(hi[0])
    assert (lo[1], hi[1]) == anees_bounds(1) and (lo[2], hi[2]) == (lo[3], hi[3]) == anees_bounds(5)
    assert (lo[4], hi[4]) == anees_bounds(2) and hi[1] > hi[4] > hi[2] and lo[1] < lo[4] < lo[2]
