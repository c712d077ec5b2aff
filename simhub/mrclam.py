"""Reading a UTIAS MRCLAM log: its subjects, odometry, detections and truth.

A log is a folder of ``.dat`` text files (Leung et al., "The UTIAS
Multi-Robot Cooperative Localization and Mapping Dataset", IJRR 2011):

- ``Barcodes.dat``: subject number, barcode number;
- ``Landmark_Groundtruth.dat``: subject, x, y, x std, y std (metres);
- ``Robot<N>_Odometry.dat``: time, v [m/s], omega [rad/s];
- ``Robot<N>_Measurement.dat``: time, barcode, range [m], bearing [rad];
- ``Robot<N>_Groundtruth.dat``: time, x, y, yaw (truth, for evaluation only);
- ``Initial_Estimates.dat`` (optional; swarmloc writes it for a simulated
  run): subject, x, y, yaw, the belief a robot starts from where the replay
  would otherwise take its truth.

Times are Unix seconds; the reader makes them relative to the first
odometry stamp of any robot. Robots are named ``robot<N>`` and landmarks
``lm<subject>``. Nothing here is tuned to one log. Every kind of bad input
is counted in ``ReadReport`` and dropped, never raised: a malformed line,
a barcode of no subject, a detection of oneself, rows out of time order
(sorted back, stably), rows stamped far from the rest of their file, a
row with a control or a position no robot has, a missing robot file. Only a folder that is not a
log at all (no ``Barcodes.dat``, no robot) raises ``MrclamError``.
"""

from __future__ import annotations

import bisect
import math
import re
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from agent.models import Pose, wrap_angle_rad
from protocol.messages import MAX_COORDINATE_M, MAX_INPUT_GAP_S, MAX_SPEED_MPS, MAX_TURN_RATE_RADPS

# Truth is never interpolated across a gap longer than this.
MAX_TRUTH_GAP_S = 0.5
INITIAL_ESTIMATES = "Initial_Estimates.dat"
_ROBOT_FILE = re.compile(r"Robot(\d+)_(Odometry|Measurement|Groundtruth)\.dat")


class MrclamError(ValueError):
    """A folder that cannot be read as an MRCLAM log."""


class OdometrySample(NamedTuple):
    stamp_s: float
    v_mps: float
    omega_radps: float


class Sighting(NamedTuple):
    stamp_s: float
    target: str  # a robot or landmark id
    range_m: float
    bearing_rad: float


class TruthSample(NamedTuple):
    stamp_s: float
    x_m: float
    y_m: float
    yaw_rad: float


class Landmark(NamedTuple):
    x_m: float
    y_m: float
    x_std_m: float
    y_std_m: float


@dataclass
class ReadReport:
    """What was wrong with the log, by kind; each count's rows were dropped."""

    malformed_lines: dict[str, int] = field(default_factory=dict)  # file name -> lines
    out_of_order_rows: dict[str, int] = field(default_factory=dict)  # file name -> rows sorted back
    # file name -> rows stamped far from the log (a clock gone wrong, a digit lost): odometry after a gap of
    # over MAX_INPUT_GAP_S from its longest run, other rows that far outside the odometry's span. Kept, they
    # would stretch the run over hours or years.
    stray_stamps: dict[str, int] = field(default_factory=dict)
    repeated_rows: dict[str, int] = field(default_factory=dict)  # file name -> measurement rows given twice
    # file name -> rows with a speed, turn rate or position no robot has (protocol.messages.MAX_SPEED_MPS,
    # MAX_TURN_RATE_RADPS, MAX_COORDINATE_M)
    implausible_rows: dict[str, int] = field(default_factory=dict)
    unknown_barcodes: dict[str, int] = field(default_factory=dict)  # robot -> detections dropped
    self_detections: dict[str, int] = field(default_factory=dict)  # robot -> detections of itself dropped
    missing_files: list[str] = field(default_factory=list)
    robots_without_odometry: list[str] = field(default_factory=list)  # left out of the team
    # Robots an Initial_Estimates.dat leaves out: they start from their truth.
    robots_without_initial_estimate: list[str] = field(default_factory=list)

    def total(self) -> int:
        return (sum(self.malformed_lines.values()) + sum(self.out_of_order_rows.values())
                + sum(self.stray_stamps.values()) + sum(self.implausible_rows.values())
                + sum(self.repeated_rows.values())
                + sum(self.unknown_barcodes.values()) + sum(self.self_detections.values())
                + len(self.missing_files) + len(self.robots_without_odometry)
                + len(self.robots_without_initial_estimate))


class TruthTrack:
    """One robot's ground truth, interpolated, never across a gap longer than
    ``max_gap_s`` and never beyond its first or last sample. Held as one
    (samples, 4) array of stamp, x, y, yaw."""

    def __init__(self, table: np.ndarray, max_gap_s: float = MAX_TRUTH_GAP_S) -> None:
        self.table = np.asarray(table, dtype=float).reshape(-1, 4)
        self._rows = self.table.tolist()  # plain floats: ``at`` is called once a sample
        self.stamps_s = [row[0] for row in self._rows]
        self.max_gap_s = max_gap_s

    @property
    def samples(self) -> list[TruthSample]:
        return [TruthSample(*row) for row in self.table.tolist()]

    def at(self, stamp_s: float) -> Pose | None:
        """The true pose at ``stamp_s``, or None where truth is unknown."""
        i = bisect.bisect_left(self.stamps_s, stamp_s)
        rows = self._rows
        if i < len(rows) and rows[i][0] == stamp_s:
            _, x, y, yaw = rows[i]
            return Pose(x, y, yaw)
        if i == 0 or i == len(rows):
            return None
        ta, xa, ya, yawa = rows[i - 1]
        tb, xb, yb, yawb = rows[i]
        if tb - ta > self.max_gap_s:
            return None
        w = (stamp_s - ta) / (tb - ta)
        yaw = yawa + w * wrap_angle_rad(yawb - yawa)
        return Pose(xa + w * (xb - xa), ya + w * (yb - ya), wrap_angle_rad(yaw))

    def at_many(self, stamps_s: np.ndarray) -> np.ndarray:
        """(n, 3): the true pose at each stamp, as ``at`` gives it; NaN where unknown."""
        out = np.full((len(stamps_s), 3), np.nan)
        for g, t in enumerate(np.asarray(stamps_s, dtype=float).tolist()):
            pose = self.at(t)
            if pose is not None:
                out[g] = pose
        return out

    def gaps(self) -> int:
        """How many gaps longer than ``max_gap_s`` the track has."""
        return int(np.count_nonzero(np.diff(self.table[:, 0]) > self.max_gap_s))


@dataclass
class MrclamLog:
    folder: Path
    team: tuple[str, ...]  # robots with odometry, by subject number
    landmarks: dict[str, Landmark]
    start_unix_s: float  # the first odometry stamp: time 0 of every record below
    odometry: dict[str, list[OdometrySample]]
    detections: dict[str, list[Sighting]]
    truth: dict[str, TruthTrack]
    report: ReadReport
    initial_estimates: dict[str, Pose] = field(default_factory=dict)  # robot -> its first belief, if the log has one

    def odometry_later(self, delay_s: float) -> MrclamLog:
        """The log with each odometry sample stamped ``delay_s`` later: when the robot moves as it says."""
        return replace(self, odometry={r: [s._replace(stamp_s=s.stamp_s + delay_s) for s in v]
                                       for r, v in self.odometry.items()})

    def until(self, end_s: float) -> MrclamLog:
        """The first ``end_s`` seconds of the log (stamps <= end_s)."""
        def cut(rows: list) -> list:
            return rows[: bisect.bisect_right([r.stamp_s for r in rows], end_s)]
        return MrclamLog(self.folder, self.team, self.landmarks, self.start_unix_s,
                         {r: cut(v) for r, v in self.odometry.items()},
                         {r: cut(v) for r, v in self.detections.items()},
                         {r: TruthTrack(t.table[: bisect.bisect_right(t.stamps_s, end_s)], t.max_gap_s)
                          for r, t in self.truth.items()}, self.report, self.initial_estimates)


def _within_pi(angle_rad: float) -> float:
    """The angle as written when it is in [-pi, pi] already, else wrapped."""
    return angle_rad if -math.pi <= angle_rad <= math.pi else wrap_angle_rad(angle_rad)


def robot_id(subject: int) -> str:
    return f"robot{subject}"


def landmark_id(subject: int) -> str:
    return f"lm{subject}"


def _rows(path: Path, columns: int, report: ReadReport, whole: tuple[int, ...] = ()) -> np.ndarray:
    """The numeric rows of a ``.dat`` file, (rows, columns): comment lines
    skipped, a line with the wrong number of fields, a value that is not a
    finite number, or a fraction in a column of ``whole`` numbers (a subject,
    a barcode) counted as malformed and dropped. A clean file is parsed in
    one numpy call; any doubt sends it through the line-by-line reader, which
    counts what it drops."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file: the careful reader says so
            table = np.loadtxt(path, comments="#", ndmin=2, dtype=float, encoding="utf-8")
    except (ValueError, UnicodeDecodeError):
        table = None
    if (table is not None and table.shape[1] == columns and np.isfinite(table).all()
            and all((table[:, c] == np.round(table[:, c])).all() for c in whole)):
        return table
    if table is not None and table.size == 0:
        return np.empty((0, columns))
    return np.array(_rows_one_by_one(path, columns, report, whole), dtype=float).reshape(-1, columns)


def _rows_one_by_one(path: Path, columns: int, report: ReadReport, whole: tuple[int, ...]) -> list[tuple[float, ...]]:
    rows = []
    bad = 0
    with path.open("r", encoding="utf-8", errors="replace") as f:
        for line in f:
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.split()
            try:
                values = tuple(float(p) for p in parts)
            except ValueError:
                bad += 1
                continue
            if (len(values) != columns or not all(math.isfinite(v) for v in values)
                    or any(values[c] != round(values[c]) for c in whole)):
                bad += 1
                continue
            rows.append(values)
    if bad:
        report.malformed_lines[path.name] = bad
    return rows


def _in_time_order(rows: np.ndarray, name: str, report: ReadReport) -> np.ndarray:
    """Rows sorted by their stamp, stably; the rows that came out of order are counted."""
    late = int(np.count_nonzero(np.diff(rows[:, 0]) < 0)) if len(rows) > 1 else 0
    if not late:
        return rows
    report.out_of_order_rows[name] = late
    return rows[np.argsort(rows[:, 0], kind="stable")]


def _one_run(rows: np.ndarray, name: str, report: ReadReport) -> np.ndarray:
    """A robot's sorted odometry, only its longest run with no gap over MAX_INPUT_GAP_S
    (the rest counted as stray): its agent would refuse whatever came after such a gap."""
    return _keep(rows, *longest_run_without_gap(rows[:, 0], MAX_INPUT_GAP_S), name, report)


def _within(rows: np.ndarray, first_s: float, last_s: float, name: str, report: ReadReport) -> np.ndarray:
    """The sorted rows stamped in [first_s, last_s]; the others counted as stray."""
    return _keep(rows, int(np.searchsorted(rows[:, 0], first_s, side="left")),
                 int(np.searchsorted(rows[:, 0], last_s, side="right")), name, report)


def _keep(rows: np.ndarray, first: int, end: int, name: str, report: ReadReport) -> np.ndarray:
    """rows[first:end]; the rows left out counted as stray stamps."""
    if end - first < len(rows):
        report.stray_stamps[name] = len(rows) - (end - first)
    return rows[first:end]


def _without_repeats(rows: np.ndarray, name: str, report: ReadReport) -> np.ndarray:
    """The rows, each only once: a measurement row given twice (stamp, barcode, range,
    bearing) is one detection, and fused twice it would count its information twice."""
    if len(rows) < 2:
        return rows
    _, first = np.unique(rows, axis=0, return_index=True)
    if len(first) == len(rows):
        return rows
    report.repeated_rows[name] = len(rows) - len(first)
    return rows[np.sort(first)]


def longest_run_without_gap(stamps_s: np.ndarray, max_gap_s: float) -> tuple[int, int]:
    """[first, end) of the longest run of sorted stamps in which no two neighbours
    are more than ``max_gap_s`` apart (the earliest of equal runs)."""
    if len(stamps_s) == 0:
        return 0, 0
    cuts = np.flatnonzero(np.diff(stamps_s) > max_gap_s) + 1
    bounds = np.concatenate(([0], cuts, [len(stamps_s)]))
    k = int(np.argmax(np.diff(bounds)))
    return int(bounds[k]), int(bounds[k + 1])


def _plausible(rows: np.ndarray, limits: Mapping[int, float], name: str, report: ReadReport) -> np.ndarray:
    """The rows whose value in each column of ``limits`` is within its bound; the others counted and dropped."""
    ok = np.ones(len(rows), dtype=bool)
    for column, limit in limits.items():
        ok &= np.abs(rows[:, column]) <= limit
    if ok.all():
        return rows
    report.implausible_rows[name] = report.implausible_rows.get(name, 0) + int(np.count_nonzero(~ok))
    return rows[ok]


# The columns of each file that are bounded, and their bounds.
_CONTROL_LIMITS = {1: MAX_SPEED_MPS, 2: MAX_TURN_RATE_RADPS}  # stamp, v, omega
_POSITION_LIMITS = {1: MAX_COORDINATE_M, 2: MAX_COORDINATE_M}  # stamp or subject, x, y, ...


def read_landmarks(path: Path, report: ReadReport | None = None) -> dict[str, Landmark]:
    """A ``Landmark_Groundtruth.dat`` file: landmark id -> position and its std."""
    report = report if report is not None else ReadReport()
    rows = _plausible(_rows(Path(path), 5, report, whole=(0,)), _POSITION_LIMITS, Path(path).name, report)
    return {landmark_id(int(subject)): Landmark(x, y, sx, sy) for subject, x, y, sx, sy in rows.tolist()}


def read_log(folder: Path) -> MrclamLog:
    """Read every file of an MRCLAM log folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MrclamError(f"{folder} is not a folder")
    report = ReadReport()
    barcodes_path = folder / "Barcodes.dat"
    if not barcodes_path.is_file():
        raise MrclamError(f"{folder} is not an MRCLAM log: it has no Barcodes.dat")
    subject_of_barcode = {int(b): int(s) for s, b in _rows(barcodes_path, 2, report, whole=(0, 1)).tolist()}
    subjects: dict[int, set[str]] = {}
    for path in folder.iterdir():
        m = _ROBOT_FILE.fullmatch(path.name)
        if m:
            subjects.setdefault(int(m.group(1)), set()).add(m.group(2))
    if not subjects:
        raise MrclamError(f"{folder} is not an MRCLAM log: it has no Robot<N>_*.dat file")
    landmark_path = folder / "Landmark_Groundtruth.dat"
    landmarks = read_landmarks(landmark_path, report) if landmark_path.is_file() else {}
    if not landmark_path.is_file():
        report.missing_files.append(landmark_path.name)

    odometry_rows: dict[str, np.ndarray] = {}
    for subject in sorted(subjects):
        rid = robot_id(subject)
        for kind in ("Odometry", "Measurement", "Groundtruth"):
            if kind not in subjects[subject]:
                report.missing_files.append(f"Robot{subject}_{kind}.dat")
        path = folder / f"Robot{subject}_Odometry.dat"
        rows = (_one_run(_in_time_order(_plausible(_rows(path, 3, report), _CONTROL_LIMITS, path.name, report),
                                        path.name, report), path.name, report)
                if path.is_file() else np.empty((0, 3)))
        if len(rows):
            odometry_rows[rid] = rows
        else:
            report.robots_without_odometry.append(rid)
    if not odometry_rows:
        raise MrclamError(f"{folder}: no robot has any odometry")
    team = tuple(rid for rid in (robot_id(s) for s in sorted(subjects)) if rid in odometry_rows)
    start = min(float(rows[0, 0]) for rows in odometry_rows.values())
    # Measurements and truth far outside the odometry's span are stray; a long gap inside it is not.
    first_s = start - MAX_INPUT_GAP_S
    last_s = max(float(rows[-1, 0]) for rows in odometry_rows.values()) + MAX_INPUT_GAP_S

    def target_of(barcode: int) -> str | None:
        subject = subject_of_barcode.get(barcode)
        if subject is None:
            return None
        rid = robot_id(subject)
        if rid in team:
            return rid
        lid = landmark_id(subject)
        return lid if lid in landmarks else None

    odometry = {rid: list(map(OdometrySample._make, (rows - (start, 0.0, 0.0)).tolist()))
                for rid, rows in odometry_rows.items()}
    detections: dict[str, list[Sighting]] = {}
    truth: dict[str, TruthTrack] = {}
    for rid in team:
        subject = int(rid.removeprefix("robot"))
        path = folder / f"Robot{subject}_Measurement.dat"
        sightings = []
        if path.is_file():
            rows = _in_time_order(_rows(path, 4, report, whole=(1,)), path.name, report)
            rows = _without_repeats(_within(rows, first_s, last_s, path.name, report), path.name, report)
            for t, barcode, range_m, bearing_rad in rows.tolist():
                target = target_of(int(barcode))
                if target is None:
                    report.unknown_barcodes[rid] = report.unknown_barcodes.get(rid, 0) + 1
                elif target == rid:
                    report.self_detections[rid] = report.self_detections.get(rid, 0) + 1
                elif range_m >= 0.0:
                    sightings.append(Sighting(t - start, target, range_m, _within_pi(bearing_rad)))
                else:
                    report.malformed_lines[path.name] = report.malformed_lines.get(path.name, 0) + 1
        detections[rid] = sightings
        path = folder / f"Robot{subject}_Groundtruth.dat"
        table = np.empty((0, 4))
        if path.is_file():
            table = _within(_in_time_order(_plausible(_rows(path, 4, report), _POSITION_LIMITS, path.name, report),
                                           path.name, report), first_s, last_s, path.name, report).copy()
            table[:, 0] -= start
            table[:, 3] = [_within_pi(yaw) for yaw in table[:, 3].tolist()]
        truth[rid] = TruthTrack(table)
    path = folder / INITIAL_ESTIMATES
    initial = {}
    if path.is_file():
        rows = _plausible(_rows(path, 4, report, whole=(0,)), _POSITION_LIMITS, path.name, report)
        for subject, x, y, yaw in rows.tolist():
            rid = robot_id(int(subject))
            if rid in team and rid not in initial:
                initial[rid] = Pose(x, y, _within_pi(yaw))
            else:  # no robot of the team, or one given already (the first line counts)
                report.malformed_lines[path.name] = report.malformed_lines.get(path.name, 0) + 1
        report.robots_without_initial_estimate = [rid for rid in team if rid not in initial]
    return MrclamLog(folder, team, landmarks, start, odometry, detections, truth, report, initial)
