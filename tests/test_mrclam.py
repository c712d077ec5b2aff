"""The MRCLAM reader: hand-made logs with every hard input, and the real Dataset 6."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from protocol.messages import MAX_COORDINATE_M, MAX_TURN_RATE_RADPS
from simhub.mrclam import MAX_TRUTH_GAP_S, MrclamError, longest_run_without_gap, read_log

HEADER = "# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n# produced by a test\n# Format:\n# columns\n"
T0 = 1248444187.0
DATASET6 = Path(__file__).resolve().parents[2] / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"


def write(folder: Path, name: str, rows: list[str]) -> None:
    (folder / name).write_text(HEADER + "".join(r + "\n" for r in rows))


def small_log(folder: Path) -> Path:
    """Two robots (subjects 1, 2, barcodes 5, 14) and one landmark (subject 6, barcode 27)."""
    folder.mkdir(parents=True, exist_ok=True)
    write(folder, "Barcodes.dat", ["  1 \t 5", "  2 \t 14", "  6 \t 27"])
    write(folder, "Landmark_Groundtruth.dat", ["  6 \t 0.5 \t -4.0 \t 0.0001 \t 0.0003"])
    write(folder, "Robot1_Odometry.dat", [f"{T0 + 0.015 * k:.3f} \t 0.1 \t 0.0" for k in range(100)])
    write(folder, "Robot2_Odometry.dat", [f"{T0 + 0.5 + 0.125 * k:.3f} \t 0.0 \t 0.2" for k in range(10)])  # 8 Hz
    write(folder, "Robot1_Measurement.dat", [f"{T0 + 0.2:.3f} \t 14 \t 2.5 \t 0.3", f"{T0 + 0.2:.3f} \t 27 \t 4.0 \t -0.1"])
    write(folder, "Robot2_Measurement.dat", [f"{T0 + 0.9:.3f} \t 5 \t 2.4 \t 3.0"])
    write(folder, "Robot1_Groundtruth.dat", [f"{T0 - 1 + 0.01 * k:.3f} \t {0.001 * k} \t 0.0 \t 0.0" for k in range(300)])
    write(folder, "Robot2_Groundtruth.dat", [f"{T0 + 0.1 * k:.3f} \t 1.0 \t {0.01 * k} \t 1.0" for k in range(20)])
    return folder


def test_a_clean_log_reads_into_stamps_from_the_first_odometry(tmp_path):
    log = read_log(small_log(tmp_path / "log"))
    assert log.team == ("robot1", "robot2")
    assert log.landmarks["lm6"].x_m == 0.5 and log.landmarks["lm6"].y_std_m == 0.0003
    assert log.start_unix_s == T0
    assert log.odometry["robot1"][0].stamp_s == 0.0 and len(log.odometry["robot1"]) == 100
    assert len(log.odometry["robot2"]) == 10  # odometry at 8 Hz is read like any other
    assert [s.target for s in log.detections["robot1"]] == ["robot2", "lm6"]  # several rows of one camera frame
    assert log.detections["robot2"][0].target == "robot1"
    assert log.report.total() == 0


def test_unknown_barcodes_and_self_detections_are_counted_and_dropped(tmp_path):
    folder = small_log(tmp_path / "log")
    write(folder, "Robot1_Measurement.dat", [f"{T0 + 0.2:.3f} \t 99 \t 2.5 \t 0.3", f"{T0 + 0.3:.3f} \t 5 \t 1.0 \t 0.0",
                                             f"{T0 + 0.4:.3f} \t 14 \t 2.5 \t 0.3"])
    log = read_log(folder)
    assert [s.target for s in log.detections["robot1"]] == ["robot2"]
    assert log.report.unknown_barcodes == {"robot1": 1}
    assert log.report.self_detections == {"robot1": 1}


def test_malformed_lines_are_counted_and_dropped(tmp_path):
    folder = small_log(tmp_path / "log")
    rows = [f"{T0 + 0.015 * k:.3f} \t 0.1 \t 0.0" for k in range(10)]
    rows[3] = "garbage here"
    rows[5] = f"{T0 + 0.075:.3f} \t nan \t 0.0"
    rows[7] = f"{T0 + 0.105:.3f} \t 0.1"
    write(folder, "Robot1_Odometry.dat", rows)
    log = read_log(folder)
    assert len(log.odometry["robot1"]) == 7
    assert log.report.malformed_lines == {"Robot1_Odometry.dat": 3}


def test_rows_out_of_time_order_are_sorted_back_and_counted(tmp_path):
    folder = small_log(tmp_path / "log")
    stamps = [0.0, 0.1, 0.05, 0.2, 0.15, 0.3]
    write(folder, "Robot1_Odometry.dat", [f"{T0 + t:.3f} \t {t} \t 0.0" for t in stamps])
    log = read_log(folder)
    assert [round(s.stamp_s, 3) for s in log.odometry["robot1"]] == sorted(stamps)
    assert [s.v_mps for s in log.odometry["robot1"]] == sorted(stamps)  # each row kept whole
    assert log.report.out_of_order_rows == {"Robot1_Odometry.dat": 2}


def test_a_row_stamped_far_from_the_log_is_dropped_and_counted(tmp_path):
    """A stamp of 0 (a clock not yet set) would start the log in 1970, and a lost digit
    end it years later: either would stretch the replay and its grid over the gap."""
    folder = small_log(tmp_path / "log")
    stamps = [T0 + 0.05 * k for k in range(8)]
    rows = [f"{t:.3f} \t 0.1 \t 0.0" for t in stamps]
    rows[2] = "0.000 \t 0.1 \t 0.0"
    rows[6] = f"{T0 + 1e7:.3f} \t 0.1 \t 0.0"
    write(folder, "Robot1_Odometry.dat", rows)
    measured = [f"{T0 + 0.1:.3f} \t 14 \t 2.0 \t 0.1", f"{T0 + 5e6:.3f} \t 14 \t 2.0 \t 0.1"]
    write(folder, "Robot1_Measurement.dat", measured)
    log = read_log(folder)
    assert len(log.odometry["robot1"]) == 6 and log.start_unix_s == T0
    assert log.odometry["robot1"][-1].stamp_s < 1.0
    assert log.report.stray_stamps == {"Robot1_Odometry.dat": 2, "Robot1_Measurement.dat": 1}
    assert len(log.detections["robot1"]) == 1


def test_a_long_gap_inside_the_logs_span_is_no_stray_stamp(tmp_path):
    """Measurements are sparse: a camera may see nothing for many minutes while the robots drive."""
    folder = small_log(tmp_path / "log")
    write(folder, "Robot1_Odometry.dat", [f"{T0 + 300.0 * k:.3f} \t 0.1 \t 0.0" for k in range(5)])
    write(folder, "Robot1_Measurement.dat", [f"{T0 + 100.0:.3f} \t 14 \t 2.0 \t 0.1",
                                             f"{T0 + 900.0:.3f} \t 14 \t 2.0 \t 0.1"])
    log = read_log(folder)
    assert [round(d.stamp_s) for d in log.detections["robot1"]] == [100, 900]
    assert log.report.stray_stamps == {}


def test_a_fraction_where_a_barcode_or_a_subject_is_written_is_a_malformed_line(tmp_path):
    """int() would take barcode 14.5 for 14: another robot's detection."""
    folder = small_log(tmp_path / "log")
    write(folder, "Robot1_Measurement.dat", [f"{T0 + 0.1:.3f} \t 14.5 \t 2.0 \t 0.1",
                                             f"{T0 + 0.2:.3f} \t 14 \t 2.0 \t 0.1"])
    log = read_log(folder)
    assert [round(d.stamp_s, 3) for d in log.detections["robot1"]] == [0.2]
    assert log.report.malformed_lines == {"Robot1_Measurement.dat": 1}


def test_a_measurement_row_given_twice_is_one_detection(tmp_path):
    folder = small_log(tmp_path / "log")
    row = f"{T0 + 0.1:.3f} \t 14 \t 2.0 \t 0.1"
    write(folder, "Robot1_Measurement.dat", [row, f"{T0 + 0.1:.3f} \t 14 \t 2.5 \t 0.1", row])
    log = read_log(folder)
    assert [d.range_m for d in log.detections["robot1"]] == [2.0, 2.5]  # two sightings of one stamp stay two
    assert log.report.repeated_rows == {"Robot1_Measurement.dat": 1}


def test_a_row_with_a_control_or_a_position_no_robot_has_is_dropped_and_counted(tmp_path):
    """Replayed, it would be refused by every agent, and stop the replay that sends it."""
    folder = small_log(tmp_path / "log")
    rows = [f"{T0 + 0.05 * k:.3f} \t 0.1 \t 0.0" for k in range(6)]
    rows[1] = f"{T0 + 0.05:.3f} \t 1e200 \t 0.0"
    rows[4] = f"{T0 + 0.2:.3f} \t 0.1 \t -{1.5 * MAX_TURN_RATE_RADPS}"
    write(folder, "Robot1_Odometry.dat", rows)
    truth = [f"{T0 + 0.05 * k:.3f} \t 1.0 \t 2.0 \t 0.0" for k in range(4)]
    truth[2] = f"{T0 + 0.1:.3f} \t 1.0 \t {2 * MAX_COORDINATE_M} \t 0.0"
    write(folder, "Robot1_Groundtruth.dat", truth)
    log = read_log(folder)
    assert [s.v_mps for s in log.odometry["robot1"]] == [0.1] * 4
    assert len(log.truth["robot1"].stamps_s) == 3
    assert log.report.implausible_rows == {"Robot1_Odometry.dat": 2, "Robot1_Groundtruth.dat": 1}


def test_longest_run_without_gap_takes_the_longest_and_the_earliest_of_equals():
    stamps = np.array([0.0, 1.0, 2.0, 100.0, 101.0, 200.0, 201.0, 202.0])
    assert longest_run_without_gap(stamps, 10.0) == (0, 3)
    assert longest_run_without_gap(stamps[3:7], 10.0) == (0, 2)  # two of two: the earlier
    assert longest_run_without_gap(stamps[3:], 10.0) == (2, 5)
    assert longest_run_without_gap(stamps, 1000.0) == (0, 8)
    assert longest_run_without_gap(np.array([]), 1.0) == (0, 0)


def test_truth_is_never_interpolated_across_a_gap_nor_beyond_its_end(tmp_path):
    folder = small_log(tmp_path / "log")
    rows = [f"{T0 + 0.1 * k:.3f} \t {k} \t 0.0 \t 0.0" for k in range(5)]
    rows += [f"{T0 + 2.0 + 0.1 * k:.3f} \t {10 + k} \t 0.0 \t 0.0" for k in range(5)]  # a 1.6 s gap
    write(folder, "Robot1_Groundtruth.dat", rows)
    truth = read_log(folder).truth["robot1"]
    assert truth.gaps() == 1
    assert math.isclose(truth.at(0.15).x_m, 1.5, abs_tol=1e-6)  # between samples 0.1 s apart: interpolated
    assert truth.at(1.0) is None  # inside the gap
    assert truth.at(-0.5) is None and truth.at(2.5) is None  # before it starts, after it ends early
    assert math.isclose(truth.at(2.0).x_m, 10.0, abs_tol=1e-6)
    assert MAX_TRUTH_GAP_S == 0.5


def test_truth_interpolates_yaw_the_short_way_round(tmp_path):
    folder = small_log(tmp_path / "log")
    write(folder, "Robot1_Groundtruth.dat", [f"{T0:.3f} \t 0 \t 0 \t 3.1", f"{T0 + 0.1:.3f} \t 0 \t 0 \t -3.1"])
    yaw = read_log(folder).truth["robot1"].at(0.05).yaw_rad
    assert abs(abs(yaw) - math.pi) < 1e-6  # not 0, the long way round


def test_missing_robot_files_are_counted_and_a_robot_without_odometry_leaves_the_team(tmp_path):
    folder = small_log(tmp_path / "log")
    (folder / "Robot2_Odometry.dat").unlink()
    (folder / "Robot1_Groundtruth.dat").unlink()
    (folder / "Landmark_Groundtruth.dat").unlink()
    log = read_log(folder)
    assert log.team == ("robot1",)
    assert log.report.robots_without_odometry == ["robot2"]
    assert set(log.report.missing_files) == {"Robot2_Odometry.dat", "Robot1_Groundtruth.dat",
                                            "Landmark_Groundtruth.dat"}
    assert log.truth["robot1"].at(0.5) is None
    # With no landmarks and robot2 gone, robot1's detections of both are of no known subject.
    assert log.detections["robot1"] == [] and log.report.unknown_barcodes == {"robot1": 2}


@pytest.mark.parametrize("make, why", [
    (lambda d: None, "is not a folder"),
    (lambda d: d.mkdir(), "no Barcodes.dat"),
    (lambda d: (d.mkdir(), write(d, "Barcodes.dat", ["1 5"])), r"no Robot<N>_\*.dat"),
    (lambda d: (d.mkdir(), write(d, "Barcodes.dat", ["1 5"]), write(d, "Robot1_Measurement.dat", [])), "no robot has any odometry"),
])
def test_a_folder_that_is_not_a_log_gives_one_clear_error(tmp_path, make, why):
    folder = tmp_path / "x"
    make(folder)
    with pytest.raises(MrclamError, match=why):
        read_log(folder)


def test_until_keeps_the_first_seconds(tmp_path):
    log = read_log(small_log(tmp_path / "log")).until(0.5)
    assert max(s.stamp_s for s in log.odometry["robot1"]) <= 0.5
    assert [s.stamp_s for s in log.odometry["robot2"]] == [0.5]
    assert log.detections["robot2"] == []


def test_dataset_6_reads_with_the_quirks_its_readme_measured():
    """The real log, as its README describes it: unknown barcodes, truth that
    ends early or has gaps, and the robot-to-robot detections per robot."""
    assert DATASET6.is_dir(), f"the MRCLAM log is expected at {DATASET6}"
    log = read_log(DATASET6)
    assert log.team == ("robot1", "robot2", "robot3", "robot4", "robot5")
    assert len(log.landmarks) == 15
    assert log.report.unknown_barcodes == {"robot1": 1, "robot3": 2, "robot4": 3}
    robot_sightings = {r: sum(1 for s in log.detections[r] if s.target in log.team) for r in log.team}
    assert robot_sightings == {"robot1": 407, "robot2": 792, "robot3": 1277, "robot4": 373, "robot5": 1139}
    assert log.truth["robot4"].gaps() == 2
    assert 755 < log.truth["robot1"].samples[-1].stamp_s < 765  # ends early, of about 888 s
    assert all(885 < log.odometry[r][-1].stamp_s < 890 for r in log.team)
    assert all(-17 < log.truth[r].samples[0].stamp_s < -11 for r in log.team)  # truth starts 12 to 16 s before
