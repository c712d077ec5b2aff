"""Calibration of the odometry delay: on logs made with a known delay, and on Dataset 6."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from simhub.mrclam import OdometrySample, read_log
from simhub.replay import ODOMETRY, ReplayConfig, ReplayError, filter_settings, replay_inputs
from swarmloc.cli import _scenario_config, _timed_settings, build_parser, main
from swarmloc.eval.calibrate import calibrate_delay, held_controls, odometry_table
from tests.test_mrclam import DATASET6, T0, write

ODOMETRY_HZ = 50.0
TRUTH_HZ = 100.0


def _commands(seed: int, duration_s: float) -> np.ndarray:
    """(n, 3): a robot's piecewise-constant commands: start [s], v [m/s], omega [rad/s], each held 0.5 to 2 s."""
    rng = np.random.default_rng(seed)
    rows, t = [], 0.0
    while t < duration_s:
        rows.append((t, rng.uniform(0.0, 0.2), rng.uniform(-0.6, 0.6)))
        t += rng.uniform(0.5, 2.0)
    return np.array(rows)


def _command_at(commands: np.ndarray, t_s: float) -> tuple[float, float]:
    k = max(0, int(np.searchsorted(commands[:, 0], t_s, side="right")) - 1)
    return float(commands[k, 1]), float(commands[k, 2])


def delayed_log(folder: Path, delay_s: float, duration_s: float = 120.0) -> Path:
    """Two robots whose truth follows their odometry ``delay_s`` later; no landmark, no detection."""
    folder.mkdir(parents=True, exist_ok=True)
    write(folder, "Barcodes.dat", ["  1 \t 5", "  2 \t 14"])
    for subject in (1, 2):
        commands = _commands(subject, duration_s)
        odometry = [f"{T0 + k / ODOMETRY_HZ:.3f} \t {v:.5f} \t {w:.5f}"
                    for k in range(int(duration_s * ODOMETRY_HZ))
                    for v, w in [_command_at(commands, k / ODOMETRY_HZ)]]
        x, y, yaw, dt = 0.0, 0.0, 0.0, 1.0 / TRUTH_HZ
        truth = []
        for k in range(int(duration_s * TRUTH_HZ)):
            truth.append(f"{T0 + k * dt:.3f} \t {x:.6f} \t {y:.6f} \t {math.remainder(yaw, math.tau):.6f}")
            v, w = _command_at(commands, k * dt - delay_s) if k * dt >= delay_s else (0.0, 0.0)
            x, y, yaw = x + v * dt * math.cos(yaw), y + v * dt * math.sin(yaw), yaw + w * dt
        write(folder, f"Robot{subject}_Odometry.dat", odometry)
        write(folder, f"Robot{subject}_Groundtruth.dat", truth)
    return folder


@pytest.mark.parametrize("delay_s", [0.0, 0.3])
def test_the_delay_a_log_was_made_with_is_found_for_the_team_and_each_robot(tmp_path, delay_s):
    cal = calibrate_delay(read_log(delayed_log(tmp_path / "log", delay_s)), from_s=5.0)
    assert cal.delay_s == pytest.approx(delay_s, abs=0.02)
    assert [r.delay_s == pytest.approx(delay_s, abs=0.02) for r in cal.robots] == [True, True]
    for r in cal.robots:
        assert r.match_at_team_delay == pytest.approx(2.0, abs=0.1)  # speed and yaw rate both match
        if delay_s:  # applied at their stamps, the samples match the motion they command far less
            assert r.match_at_zero < r.match_at_team_delay - 0.2
        assert r.n_samples > 0.9 * (120 - 5 - 1) / 0.05


def test_the_log_moved_by_its_calibrated_delay_shows_none_left():
    log = read_log(DATASET6)
    delay_s = calibrate_delay(log, from_s=600.0).delay_s
    assert delay_s > 0.1
    assert calibrate_delay(log.odometry_later(delay_s), from_s=600.0).delay_s <= 0.02


def test_odometry_is_held_from_its_sample_to_the_next_and_unknown_before_the_first():
    assert odometry_table([]).shape == (0, 3)
    table = odometry_table([OdometrySample(1.0, 0.1, 0.2), OdometrySample(2.0, 0.3, 0.4)])
    held = held_controls(table, np.array([0.5, 1.0, 1.5, 2.0, 9.0]))
    assert np.isnan(held[0]).all()
    assert held[1:].tolist() == [[0.1, 0.2], [0.1, 0.2], [0.3, 0.4], [0.3, 0.4]]


def test_a_delay_moves_every_odometry_input_later_and_leaves_the_frames_where_they_are():
    log = read_log(DATASET6)
    plain = replay_inputs(log, ReplayConfig(until_s=20.0))
    late = replay_inputs(log, ReplayConfig(until_s=20.0, odometry_delay_s=0.25))
    odometry = sorted((i.robot_index, i.stamp_s, i.v_mps) for i in plain.inputs if i.kind == ODOMETRY)
    odometry_late = sorted((i.robot_index, i.stamp_s - 0.25, i.v_mps) for i in late.inputs if i.kind == ODOMETRY)
    # Each robot's samples, 0.25 s later, but for its last 0.25 s: they now fall after until_s.
    for r in range(len(log.team)):
        mine, mine_late = [o for o in odometry if o[0] == r], [o for o in odometry_late if o[0] == r]
        assert len(mine) - 30 < len(mine_late) < len(mine)
        assert np.allclose(np.array(mine_late), np.array(mine[:len(mine_late)]), rtol=0.0, atol=1e-9)
    start_s = {log.team.index(r): s.stamp_s for r, s in late.starts.items()}
    assert [i for i in late.inputs if i.kind != ODOMETRY] == [
        i for i in plain.inputs if i.kind != ODOMETRY and i.stamp_s >= start_s[i.robot_index]]
    assert all(late.starts[r].stamp_s == pytest.approx(plain.starts[r].stamp_s + 0.25) for r in plain.starts)


@pytest.mark.parametrize("delay_s", [-0.1, 2.5, math.nan])
def test_a_delay_below_zero_or_beyond_two_seconds_is_refused(delay_s):
    with pytest.raises(ReplayError, match="odometry_delay_s"):
        ReplayConfig(odometry_delay_s=delay_s)
    assert filter_settings({"odometry_delay_s": 0.2}, "f.json") == {"odometry_delay_s": 0.2}


def test_calibrating_dataset_6_on_the_span_after_600_s_writes_a_filter_config_sim_takes(tmp_path, capsys):
    given = tmp_path / "given.json"
    given.write_text('{"range_std_m": 0.03}')
    out = tmp_path / "filter.json"
    assert main(["calibrate", "--source", f"mrclam:{DATASET6}", "--from-s", "600", "--filter-config", str(given),
                 "--out", str(out), "--plot", str(tmp_path / "delay.png")]) == 0
    printed = capsys.readouterr().out
    settings = json.loads(out.read_text())
    assert set(settings) == {"range_std_m", "odometry_delay_s"} and settings["range_std_m"] == 0.03
    # MRCLAM's robots answer their commands a fifth of a second late (0.16 to 0.22 s, robot by robot).
    assert 0.1 <= settings["odometry_delay_s"] <= 0.35
    assert f"odometry_delay_s = {settings['odometry_delay_s']:.2f}" in printed
    assert len(re.findall(r"^\| robot\d ", printed, re.MULTILINE)) == 5
    assert (tmp_path / "delay.png").stat().st_size > 10_000
    assert main(["sim", "--source", f"mrclam:{DATASET6}", "--until-s", "10", "--methods", "de-ekf", "--quiet",
                 "--no-plots", "--filter-config", str(out), "--out", str(tmp_path / "run")]) == 0
    config = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert config["odometry_delay_s"] == settings["odometry_delay_s"]
    assert main(["sim", "--source", f"mrclam:{DATASET6}", "--until-s", "10", "--methods", "de-ekf", "--quiet",
                 "--no-plots", "--filter-config", str(given), "--out", str(tmp_path / "undelayed")]) == 0
    figure = [json.loads((tmp_path / run / "summary.json").read_text())["methods"]["de-ekf"]["pos_mean_err_m"]
              for run in ("run", "undelayed")]
    assert figure[0] != figure[1]  # the delay was applied, not only recorded


@pytest.mark.parametrize("args, says", [
    (["--from-s", "880"], "no delay can be measured"),
    (["--from-s", "-1"], "--from-s must be >= 0"),
    (["--from-s", "100", "--until-s", "50"], "--until-s must be after --from-s"),
    (["--max-delay-s", "3"], "--max-delay-s must be from 0.01 (the step) to 2"),
    (["--max-delay-s", "0.004"], "--max-delay-s must be from 0.01 (the step) to 2"),
    (["--plot", "delay.xyz"], "--plot: a plot is one of .png, .svg, .pdf"),
    (["--out", "/nonexistent/folder/f.json"], "--out: there is no folder /nonexistent/folder"),
    (["--until-s", "0.5"], "too short"),
])
def test_a_span_no_delay_can_be_measured_on_is_one_line_and_exit_1(args, says, capsys):
    assert main(["calibrate", "--source", f"mrclam:{DATASET6}", *args]) == 1
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1 and "Traceback" not in err


def test_settings_to_keep_that_sim_would_refuse_are_refused_before_anything_is_written(tmp_path, capsys):
    given = tmp_path / "given.json"
    given.write_text('{"range_std_m": -1}')
    out = tmp_path / "filter.json"
    assert main(["calibrate", "--source", f"mrclam:{DATASET6}", "--filter-config", str(given),
                 "--out", str(out)]) == 1
    assert "range_std_m must be a number > 0" in capsys.readouterr().err and not out.exists()


def test_an_agent_given_a_delay_says_in_one_line_that_the_source_applies_it(tmp_path, capsys):
    settings = tmp_path / "filter.json"
    settings.write_text('{"odometry_delay_s": 0.2}')
    args = build_parser().parse_args(["agent", "--id", "r1", "--robot-ids", "r1,r2", "--anchors", "none",
                                      "--filter-config", str(settings)])
    _timed_settings(args, _scenario_config(args))
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "odometry_delay_s (0.2 s) is applied where odometry is stamped" in err


def test_an_out_file_that_exists_is_kept_unless_forced(tmp_path, capsys):
    out = tmp_path / "filter.json"
    out.write_text("{}")
    assert main(["calibrate", "--source", f"mrclam:{DATASET6}", "--out", str(out)]) == 1
    assert "--force" in capsys.readouterr().err and out.read_text() == "{}"
