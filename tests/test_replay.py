"""Real logs in one process: time-stamped filters, anchor policies, the replay
of every method, the hard inputs a log can hold, and a simulated run written
as a log and read back."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.anchors import Corrected, StillnessDetector, corrected_side
from agent.ekf import Outcome, predict, update_as_target
from agent.filter import ControlNoise, RobotFilter
from agent.models import Pose, cov3_of, rowmajor_of
from agent.timeline import TimedFilter, TooOld
from simhub.config import ScenarioConfig
from simhub.mrclam import read_log
from simhub.replay import FRAME, ODOMETRY, ReplayConfig, ReplayError, replay_inputs
from simhub.export import write_mrclam
from simhub.scenario import simulate
from swarmloc.cli import main
from agent import joint
from swarmloc.eval.logrun import truth_on_grid
from swarmloc.eval.methods import run_method, truth_array
from swarmloc.eval.metrics import errors, summarize
from swarmloc.eval.replay import run_replay
from tests.test_mrclam import DATASET6, T0, small_log, write

DENSITY = ControlNoise("density", density_v_m2ps=1e-4, density_omega_rad2ps=1e-3)
COV0 = (0.01, 0.001, 0.0, 0.02, 0.0, 0.005)


def timed(history_s: float = 0.0) -> TimedFilter:
    return TimedFilter(RobotFilter("a", Pose(1.0, 2.0, 0.3), COV0, DENSITY), 10.0, history_s)


# --- one robot on its own clock ----------------------------------------------------------


def test_a_timed_filter_holds_each_control_until_the_next_sample_and_scales_noise_with_dt():
    tf = timed()
    tf.odometry(10.0, 0.2, 0.1)
    tf.odometry(10.013, 0.25, -0.2)  # irregular dt
    tf.odometry(10.013, 0.3, 0.0)  # a duplicate stamp predicts nothing, and its control wins
    tf.predict_to(10.5)  # a measurement's stamp, between samples
    pose, cov = Pose(1.0, 2.0, 0.3), COV0
    for v, w, dt in ((0.2, 0.1, 0.013), (0.3, 0.0, 0.487)):
        m_v, m_w = DENSITY.covariance(v, w, dt)
        pose, cov = predict(pose, cov, v, w, dt, m_v, m_w)
    assert tf.stamp_s == 10.5
    assert np.allclose(tf.pose, pose, atol=1e-12) and np.allclose(tf.cov, cov, atol=1e-15)
    # Zero odometry still adds process noise: a standing robot is not known to stand.
    before = tf.cov
    tf.odometry(10.6, 0.0, 0.0)
    tf.predict_to(11.6)
    assert tf.cov[0] > before[0] and tf.cov[5] > before[5]
    with pytest.raises(TooOld):
        tf.predict_to(11.0)


def test_belief_at_a_stamp_ahead_is_the_prediction_and_leaves_the_filter_alone():
    tf = timed(history_s=1.0)
    tf.odometry(10.0, 0.2, 0.1)
    pose, cov = tf.belief_at(10.4)
    assert tf.stamp_s == 10.0
    tf.predict_to(10.4)
    assert np.allclose(pose, tf.pose, atol=1e-12) and np.allclose(cov, tf.cov, atol=1e-15)


def test_belief_at_a_past_stamp_comes_from_the_history_and_ends_where_the_history_does():
    tf = timed(history_s=1.0)
    for k in range(30):
        tf.odometry(10.0 + 0.1 * k, 0.2, 0.05 * k)
    # At 12.05 the filter held the control of its 12.0 sample.
    past = tf.belief_at(12.05)
    again = timed()
    for k in range(21):
        again.odometry(10.0 + 0.1 * k, 0.2, 0.05 * k)
    again.predict_to(12.05)
    assert np.allclose(past[0], again.pose, atol=1e-9) and np.allclose(past[1], again.cov, atol=1e-12)
    assert tf.belief_at(11.5) is None  # 1.4 s behind the newest input: beyond a 1 s history
    assert len(tf._history) <= 12  # bounded by the input rate times the history


# --- the robot seen is corrected -----------------------------------------------------------


def test_correcting_the_robot_seen_matches_the_joint_update_of_both():
    observer, obs_cov = Pose(0.0, 0.0, 0.4), (0.02, 0.003, 0.001, 0.03, -0.002, 0.01)
    target, tgt_cov = Pose(2.0, 1.5, -1.0), (0.05, -0.01, 0.004, 0.04, 0.002, 0.02)
    r, b, var_r, var_b = 2.6, 0.25, 0.01, 0.0004
    c = update_as_target(target, tgt_cov, observer, obs_cov, r, b, var_r, var_b, gate_nis=1e9)
    assert c.outcome is Outcome.FUSED
    x = np.array([*observer, *target])
    p = np.zeros((6, 6))
    p[:3, :3] = joint.cov3_to_matrix(obs_cov)
    p[3:, 3:] = joint.cov3_to_matrix(tgt_cov)
    assert joint.update_detection(x, p, 0, 1, r, b, var_r, var_b, 1e9) is Outcome.FUSED
    assert np.allclose(c.pose, x[3:], atol=1e-12)
    assert np.allclose(c.cov, cov3_of(p[3:, 3:].ravel()), atol=1e-12)
    gated = update_as_target(target, tgt_cov, observer, obs_cov, r + 5.0, b, var_r, var_b)
    assert gated.outcome is Outcome.GATED and gated.pose == target


def test_the_less_certain_robot_is_corrected_and_a_standing_one_never_by_a_moving_one():
    small, big = (0.01, 0.0, 0.0, 0.01, 0.0, 0.01), (0.2, 0.0, 0.0, 0.2, 0.0, 0.01)
    assert corrected_side(small, big) is Corrected.TARGET
    assert corrected_side(big, small) is Corrected.OBSERVER
    assert corrected_side(small, small) is Corrected.OBSERVER
    assert corrected_side(big, small, observer_still=True) is Corrected.TARGET
    assert corrected_side(small, big, target_still=True) is Corrected.OBSERVER


def test_zero_odometry_for_a_sample_or_two_is_no_standstill():
    still = StillnessDetector(still_after_s=1.0)
    t = 0.0
    for k in range(300):  # 67 Hz, a dropout of two zero samples every 50
        t = k * 0.015
        zero = k % 50 in (10, 11)
        still.odometry(t, 0.0 if zero else 0.1, 0.0)
        assert not still.still_at(t)
    for k in range(1, 100):
        still.odometry(t + 0.015 * k, 0.0, 0.0)
    assert still.still_at(t + 0.015 * 99)
    still.odometry(t + 2.0, 0.05, 0.0)
    assert not still.still_at(t + 2.0)


# --- the replay's inputs --------------------------------------------------------------------


def test_inputs_come_in_stamp_order_odometry_first_each_robot_from_its_start(tmp_path):
    folder = small_log(tmp_path / "log")
    # robot1 sees robot2 and the landmark at the same stamp as an odometry sample of both.
    write(folder, "Robot1_Measurement.dat", [f"{T0 + 0.75:.3f} \t 14 \t 2.5 \t 0.3",
                                             f"{T0 + 0.75:.3f} \t 27 \t 4.0 \t -0.1",
                                             f"{T0 + 0.1:.3f} \t 27 \t 4.0 \t -0.1"])
    log = read_log(folder)
    inputs = replay_inputs(log, ReplayConfig())
    keys = [(i.stamp_s, i.kind, i.robot_index) for i in inputs.inputs]
    assert keys == sorted(keys)
    at = [i for i in inputs.inputs if abs(i.stamp_s - 0.75) < 1e-9]
    assert [i.kind for i in at] == [ODOMETRY, ODOMETRY, FRAME]
    assert at[-1].sightings == (("robot2", 2.5, 0.3), ("lm6", 4.0, -0.1))  # one camera frame
    # robot2's truth starts at 0 but its odometry at 0.5: it starts there, from truth.
    assert inputs.starts["robot2"].stamp_s == 0.5 and inputs.starts["robot2"].pose.yaw_rad == 1.0
    blind = replay_inputs(log, ReplayConfig(blind=("robot1",)))
    assert blind.withheld == {"robot1": 2, "robot2": 0}
    assert all(t != "lm6" for i in blind.inputs for t, _, _ in i.sightings)
    with pytest.raises(ReplayError, match="not in the log's team"):
        replay_inputs(log, ReplayConfig(blind=("robot9",)))


# --- the hard inputs, end to end through the command line --------------------------------------


def sim_log(folder: Path, out: Path, *extra: str) -> dict:
    code = main(["sim", "--source", f"mrclam:{folder}", "--out", str(out), "--quiet", "--no-plots", *extra])
    assert code == 0
    return json.loads((out / "summary.json").read_text())


def test_every_hard_input_is_counted_in_the_summary_and_nothing_crashes(tmp_path):
    folder = small_log(tmp_path / "log")
    write(folder, "Barcodes.dat", ["  1 \t 5", "  2 \t 14", "  3 \t 15", "  6 \t 27"])  # robot3 has no odometry
    write(folder, "Robot3_Measurement.dat", [f"{T0 + 0.2:.3f} \t 5 \t 1.0 \t 0.0"])
    rows = [f"{T0 + 0.015 * k:.3f} \t 0.1 \t 0.0" for k in range(100)]
    rows[3], rows[4] = rows[4], rows[3]  # out of order
    rows[20] = "12 broken"  # malformed
    write(folder, "Robot1_Odometry.dat", rows)
    write(folder, "Robot1_Measurement.dat", [f"{T0 + 0.2:.3f} \t 99 \t 2.5 \t 0.3",  # unknown barcode
                                             f"{T0 + 0.3:.3f} \t 14 \t 2.5 \t 0.3",  # robot2 not started yet
                                             f"{T0 + 0.6:.3f} \t 27 \t 4.0 \t -0.1"])
    # robot1's truth: a gap of 0.5 s and more, then it ends 0.6 s before its odometry does.
    truth = [f"{T0 - 1 + 0.01 * k:.3f} \t {0.001 * k} \t 0.0 \t 0.0" for k in range(130)]  # to 0.29 s
    truth += [f"{T0 + 0.8 + 0.01 * k:.3f} \t 0.3 \t 0.0 \t 0.0" for k in range(10)]  # 0.8 to 0.89 s
    write(folder, "Robot1_Groundtruth.dat", truth)
    summary = sim_log(folder, tmp_path / "out")
    hard = summary["hard_inputs"]
    assert hard["unknown_barcodes"] == {"robot1": 1}
    assert hard["malformed_lines"] == {"Robot1_Odometry.dat": 1}
    assert hard["out_of_order_rows"] == {"Robot1_Odometry.dat": 1}
    assert set(hard["missing_files"]) == {"Robot3_Odometry.dat", "Robot3_Groundtruth.dat"}
    assert hard["robots_without_odometry"] == ["robot3"]
    assert hard["truth_gaps"]["robot1"] == 1
    assert hard["truth_ends_early_s"]["robot1"] == pytest.approx(1.485 - 0.89, abs=1e-6)
    assert "robot2" in hard["low_rate_odometry"] and hard["odometry_rate_hz"]["robot2"] == pytest.approx(8.0)
    assert summary["team"] == ["robot1", "robot2"]
    de = summary["methods"]["de-ekf"]
    assert de["n_skipped"] == 1  # the detection of robot2 before it started
    # Samples (every 0.1 s) only where truth is known: never across the gap, never after its end.
    assert de["per_robot"]["robot1"]["n_samples"] == 4  # 0.0, 0.1, 0.2 and 0.8 s
    tum = np.loadtxt(tmp_path / "out" / "tum" / "truth" / "robot1.txt", ndmin=2)
    assert len(tum) == 4 and not np.any((tum[:, 0] > 0.295) & (tum[:, 0] < 0.795))
    assert len(np.loadtxt(tmp_path / "out" / "tum" / "de-ekf" / "robot1.txt", ndmin=2)) == 17  # 0.0 to 1.6 s


def test_a_folder_that_is_no_log_is_one_line_and_exit_1(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    for source in (f"mrclam:{tmp_path / 'empty'}", f"mrclam:{tmp_path / 'nowhere'}", "somewhere"):
        assert main(["sim", "--source", source, "--out", str(tmp_path / "o"), "--quiet"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("swarmloc sim: error:"), err
    assert main(["sim", "--source", f"mrclam:{DATASET6}", "--until-s", "-1", "--out", str(tmp_path / "o")]) == 1
    assert "--until-s" in capsys.readouterr().err
    bad = tmp_path / "filter.json"
    for text, why in (('{"range_std_m": 0.03, "bogus": 1}', "unknown settings ['bogus']"),
                      ('{"gate_nis": "high"}', "gate_nis must be a finite number"), ("[1", "cannot read")):
        bad.write_text(text)
        assert main(["sim", "--source", f"mrclam:{DATASET6}", "--filter-config", str(bad), "--out",
                     str(tmp_path / "o"), "--quiet"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], err
    # A simulator's agent setting is not silently ignored by a time-stamped agent.
    assert main(["agent", "--id", "a", "--robot-ids", "a,b", "--anchors", "none", "--range-std-m", "0.05"]) == 1
    assert "--filter-config" in capsys.readouterr().err


def test_a_filter_config_sets_the_replays_noise(tmp_path):
    settings = tmp_path / "filter.json"
    settings.write_text('{"range_std_m": 0.05, "range_std_per_m": 0.0, "gate_nis": 9.21}')
    summary = sim_log(DATASET6, tmp_path / "a", "--until-s", "30", "--methods", "de-ekf", "--filter-config",
                      str(settings))
    config = json.loads((tmp_path / "a" / "config.json").read_text())["config"]
    assert (config["range_std_m"], config["range_std_per_m"], config["gate_nis"]) == (0.05, 0.0, 9.21)
    default = sim_log(DATASET6, tmp_path / "b", "--until-s", "30", "--methods", "de-ekf")
    assert summary["methods"]["de-ekf"]["pos_mean_err_m"] != default["methods"]["de-ekf"]["pos_mean_err_m"]


# --- evo agrees with our figures -------------------------------------------------------------


def evo_rmse(ref: Path, est: Path) -> float:
    from evo.core import metrics, sync
    from evo.tools import file_interface

    traj_ref, traj_est = sync.associate_trajectories(file_interface.read_tum_trajectory_file(ref),
                                                     file_interface.read_tum_trajectory_file(est))
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


def evo_ape_rmse(ref: Path, est: Path) -> float:
    """The RMSE that ``evo_ape tum REF EST`` prints."""
    import shutil
    import subprocess
    import sys

    evo_ape = shutil.which("evo_ape") or str(Path(sys.executable).parent / "evo_ape")
    assert Path(evo_ape).exists(), "evo_ape is installed with the dev extra"
    run = subprocess.run([evo_ape, "tum", str(ref), str(est)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return float(next(ln for ln in run.stdout.splitlines() if ln.strip().startswith("rmse")).split()[-1])


def test_evo_ape_on_our_tum_files_gives_our_position_rmse_on_a_replay(tmp_path):
    summary = sim_log(DATASET6, tmp_path / "out", "--until-s", "60", "--methods", "dr,de-ekf")
    for m in ("dr", "de-ekf"):
        for rid in summary["team"]:
            ours = summary["methods"][m]["per_robot"][rid]["pos_rmse_m"]
            ref, est = tmp_path / "out" / "tum" / "truth" / f"{rid}.txt", tmp_path / "out" / "tum" / m / f"{rid}.txt"
            assert abs(ours - evo_rmse(ref, est)) < 1e-6, (m, rid)
            if m == "de-ekf":
                assert abs(ours - evo_ape_rmse(ref, est)) < 1e-6, (m, rid)


def test_the_paper_figures_command_on_dataset_6(tmp_path):
    """The README's command, as it stands: DE-EKF with landmarks within 0.13 m
    over the first 600 s, far below dead reckoning."""
    out = tmp_path / "out"
    assert main(["sim", "--source", f"mrclam:{DATASET6}", "--anchors", "landmarks", "--until-s", "600",
                 "--methods", "dr,de-ekf,c-ekf", "--out", str(out), "--quiet", "--no-plots"]) == 0
    m = json.loads((out / "summary.json").read_text())["methods"]
    assert m["de-ekf"]["pos_mean_err_m"] <= 0.13
    assert m["dr"]["pos_mean_err_m"] > 10 * m["de-ekf"]["pos_mean_err_m"]
    assert m["c-ekf"]["pos_mean_err_m"] <= 0.13
    assert (out / "summary.md").read_text().count("| DE-EKF |") == 2  # the methods' table and the per-robot one


def test_evo_ape_command_line_on_a_simulated_run(tmp_path):
    out = tmp_path / "sim"
    assert main(["sim", "--seeds", "1", "--steps", "300", "--methods", "dr,de-ekf", "--out", str(out), "--quiet",
                 "--no-plots"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for rid in ("r1", "r4"):
        ours = summary["methods"]["de-ekf"]["per_robot"][rid]["pos_rmse_m"]
        theirs = evo_ape_rmse(out / "tum" / "truth" / f"{rid}.txt", out / "tum" / "de-ekf" / f"{rid}.txt")
        assert abs(theirs - ours) < 1e-6, (rid, theirs, ours)


# --- a simulated run, written as a log and replayed ---------------------------------------------


def test_a_simulated_run_written_as_a_log_replays_to_the_accuracy_of_the_simulation(tmp_path):
    """The reader, the time-stamped filters and the replay know nothing of the
    simulator, yet on its run written as a log they reach the accuracy that
    the simulation's own methods reach, seed by seed, for DR and L-EKF."""
    # A prior almost exactly true, as the log's initial estimates give it.
    config = ScenarioConfig(steps=600, p=0.2, init_err_pos_std_m=1e-6, init_err_yaw_std_rad=1e-6)
    # The simulation's noise, as densities over its constant dt; its prior's spread.
    replay_config = ReplayConfig(
        density_v_m2ps=config.sigma_v_mps ** 2 * config.dt_s,
        density_omega_rad2ps=config.sigma_omega_radps ** 2 * config.dt_s,
        range_std_m=config.range_std_m, range_std_per_m=0.0, bearing_std_rad=config.bearing_std_rad,
        gate_nis=config.gate_nis, initial_std_m=config.init_err_pos_std_m,
        initial_yaw_std_rad=config.init_err_yaw_std_rad, sample_period_s=config.dt_s)
    ratios: dict[str, list[float]] = {"dr": [], "l-ekf": []}
    for seed in range(4):
        scenario = simulate(config, seed)
        folder = tmp_path / f"seed{seed}"
        write_mrclam(scenario, folder)
        log = read_log(folder)
        assert log.report.total() == 0 and set(log.landmarks) == {"lm6", "lm7", "lm8", "lm9"}
        inputs = replay_inputs(log, replay_config)
        truth_sim = truth_array(scenario)
        for m in ratios:
            run = run_replay(m, inputs, log.landmarks, replay_config)
            replayed = summarize(errors(run.states, truth_on_grid(log, run.team, run.stamps_s)))
            simulated = summarize(errors(run_method(m, scenario).states, truth_sim))
            ratios[m].append(replayed["pos_mean_err_m"] / simulated["pos_mean_err_m"])
    # Dead reckoning moves the same poses: equal up to the stamps' rounding.
    assert all(abs(r - 1.0) < 0.01 for r in ratios["dr"]), ratios["dr"]
    # L-EKF differs only where the standing robot predicts (with process noise) here
    # and not there: the errors agree within a few percent.
    assert all(abs(r - 1.0) < 0.1 for r in ratios["l-ekf"]), ratios["l-ekf"]


def test_a_log_with_initial_estimates_starts_its_robots_there_and_counts_a_row_of_no_robot(tmp_path):
    folder = small_log(tmp_path / "log")
    without = replay_inputs(read_log(folder), ReplayConfig())
    write(folder, "Initial_Estimates.dat", ["2 1.5 -0.5 4.0", "9 0 0 0", "1 not a row", "2 0 0 0"])
    log = read_log(folder)
    assert log.initial_estimates == {"robot2": Pose(1.5, -0.5, 4.0 - 2 * math.pi)}
    # Subject 9 is no robot, one line is no row, robot2 is given twice (the first counts).
    assert log.report.malformed_lines == {"Initial_Estimates.dat": 3}
    assert log.report.robots_without_initial_estimate == ["robot1"]  # it starts from its truth
    starts = replay_inputs(log, ReplayConfig()).starts
    assert starts["robot1"] == without.starts["robot1"]  # truth, as before
    assert starts["robot2"].stamp_s == without.starts["robot2"].stamp_s
    assert starts["robot2"].pose == Pose(1.5, -0.5, 4.0 - 2 * math.pi) != without.starts["robot2"].pose


def test_a_simulated_run_written_as_a_log_stamps_a_steps_odometry_and_its_detections_at_one_instant(tmp_path):
    """A step's control is held from the stamp of the step before, where that
    step's detections and truth are: the very same number, so a frame and the
    odometry that follows it are never a rounding apart (Unix stamps near 1.7e9
    keep 7 digits after the point)."""
    scenario = simulate(ScenarioConfig(steps=300, p=0.5, dt_s=0.1), 1)
    write_mrclam(scenario, tmp_path / "log")
    log = read_log(tmp_path / "log")
    for rid in log.team:
        odometry = [o.stamp_s for o in log.odometry[rid]]
        truth = log.truth[rid].stamps_s
        assert odometry == truth[:-1]  # truth at 0 and at every step's end; odometry from 0 to the last start
        assert {d.stamp_s for d in log.detections[rid]} <= set(truth)


def test_the_filter_settings_of_a_scenario_are_its_noise_and_its_prior():
    """What `swarm --fusion pairwise` gives the time-stamped agents: per step of
    dt, the odometry noise the simulator's filters assume; the same range and
    bearing noise at every range; the same gate and initial covariance."""
    from simhub.export import filter_settings_of

    config = ScenarioConfig(dt_s=0.08, sigma_v_mps=0.02, sigma_omega_radps=0.07, range_std_m=0.03,
                            bearing_std_rad=0.02, gate_nis=11.0, init_err_pos_std_m=0.05, init_err_yaw_std_rad=0.04)
    replay = ReplayConfig(**filter_settings_of(config))
    for v, w in ((0.2, 0.0), (0.0, 0.0), (0.5, -1.2)):
        assert replay.control_noise().covariance(v, w, config.dt_s) == pytest.approx(
            config.control_noise().covariance(v, w, config.dt_s), rel=1e-12)
    for range_m in (0.5, 3.0, 9.0):
        assert replay.measurement_noise().variances(range_m) == pytest.approx(
            config.measurement_noise().variances(range_m), rel=1e-12)
    assert replay.gate_nis == config.gate_nis
    prior = simulate(config, 0).priors[0]
    assert replay.initial_cov() == pytest.approx(cov3_of(prior.cov), rel=1e-12)


@pytest.mark.parametrize("fusion", ["pairwise", "relay"])
def test_a_simulated_run_written_as_a_log_replays_on_a_time_stamped_rule_as_the_simulation_does(tmp_path, fusion):
    """The log carries the simulation's priors, and the filter its noise: on
    the pairwise and relay rules (which `swarm` runs on time-stamped agents)
    the replay's error and ANEES come within a fifth of the simulation's own,
    seed by seed. (The replay predicts the standing robot, with its process
    noise; the simulation does not.)"""
    from simhub.export import filter_settings_of

    method = f"de-{fusion}"
    config = ScenarioConfig(landmarks="none", fusion=fusion, steps=600)
    replay = ReplayConfig(anchors="none", **filter_settings_of(config))
    for seed in range(4 if fusion == "pairwise" else 2):  # the relay rule's replay reruns its filter: 20 s a seed
        scenario = simulate(config, seed)
        write_mrclam(scenario, tmp_path / f"seed{seed}")
        log = read_log(tmp_path / f"seed{seed}")
        assert [log.initial_estimates[r] for r in log.team] == [Pose(p.x_m, p.y_m, p.yaw_rad) for p in scenario.priors]
        run = run_replay(method, replay_inputs(log, replay), log.landmarks, replay)
        replayed = summarize(errors(run.states, truth_on_grid(log, run.team, run.stamps_s)))
        simulated = summarize(errors(run_method(method, scenario).states, truth_array(scenario)))
        for figure in ("pos_mean_err_m", "anees"):
            assert 0.8 < replayed[figure] / simulated[figure] < 1.2, (seed, figure, replayed, simulated)


def test_the_c_ekf_on_a_log_equals_predicting_the_joint_state_at_every_sample():
    """C-EKF defers the cross-covariances' prediction until an update needs
    them; the result is the joint EKF predicted in full at every sample."""
    from agent.models import motion_step
    from simhub.replay import FRAME
    from swarmloc.eval.replay import sample_stamps_s

    log = read_log(DATASET6)
    config = ReplayConfig(until_s=20.0)
    inputs = replay_inputs(log, config)
    got = run_replay("c-ekf", inputs, log.landmarks, config)
    team = inputs.team
    n = len(team)
    x, p = np.zeros(3 * n), np.zeros((3 * n, 3 * n))
    stamp, held = {}, {}
    for i, rid in enumerate(team):
        s = inputs.starts[rid]
        x[3 * i: 3 * i + 3] = s.pose
        p[3 * i: 3 * i + 3, 3 * i: 3 * i + 3] = joint.cov3_to_matrix(config.initial_cov())
        stamp[rid], held[rid] = s.stamp_s, (0.0, 0.0)
    control, measurement = config.control_noise(), config.measurement_noise()

    def predict_to(rid, t):
        dt = t - stamp[rid]
        if dt > 0:
            i = team.index(rid)
            v, w = held[rid]
            m_v, m_w = control.covariance(v, w, dt)
            joint.predict_blocks(x, p, i, motion_step(joint.pose_of(x, i), v, w, dt), m_v, m_w)
            stamp[rid] = t

    grid = sample_stamps_s(inputs, config.sample_period_s).tolist()
    want = np.full_like(got.states, np.nan)
    g = 0
    for item in inputs.inputs + [None]:
        while g < len(grid) and (item is None or grid[g] < item.stamp_s):
            for i, rid in enumerate(team):
                if stamp[rid] <= grid[g] + 1e-12:
                    saved = stamp[rid]
                    x_keep, p_keep = x.copy(), p.copy()
                    predict_to(rid, grid[g])
                    want[g, i, :3] = x[3 * i: 3 * i + 3]
                    want[g, i, 3:] = cov3_of(p[3 * i: 3 * i + 3, 3 * i: 3 * i + 3].ravel())
                    x[:], p[:, :], stamp[rid] = x_keep, p_keep, saved
            g += 1
        if item is None:
            break
        rid = team[item.robot_index]
        predict_to(rid, item.stamp_s)
        if item.kind != FRAME:
            held[rid] = (item.v_mps, item.omega_radps)
            continue
        i = team.index(rid)
        for target, r, b in item.sightings:
            var_r, var_b = measurement.variances(r)
            lm = log.landmarks.get(target)
            if lm is not None:
                joint.update_landmark(x, p, i, lm.x_m, lm.y_m, (lm.x_std_m ** 2, 0.0, lm.y_std_m ** 2), r, b, var_r,
                                      var_b, config.gate_nis)
            elif stamp.get(target, math.inf) <= item.stamp_s:
                predict_to(target, item.stamp_s)
                joint.update_detection(x, p, i, team.index(target), r, b, var_r, var_b, config.gate_nis)
    assert np.array_equal(np.isnan(got.states), np.isnan(want))
    assert np.nanmax(np.abs(got.states - want)) <= 1e-9


def test_the_fusion_rules_run_on_a_log_and_differ_from_the_papers(tmp_path):
    summary = sim_log(DATASET6, tmp_path / "out", "--until-s", "60", "--anchors", "landmarks",
                      "--methods", "de-ekf,de-ci,de-split-ci,de-pairwise")
    m = summary["methods"]
    for name in ("de-ekf", "de-ci", "de-split-ci", "de-pairwise"):
        assert np.isfinite(m[name]["pos_mean_err_m"]) and np.isfinite(m[name]["anees"]), name
        assert m[name]["n_fused"] > 0, name
    anees = [m[name]["anees"] for name in ("de-ekf", "de-ci", "de-split-ci", "de-pairwise")]
    assert len(set(anees)) == 4
    assert (tmp_path / "out" / "tum" / "de-split-ci" / "robot1.txt").stat().st_size > 0
