"""A simulated run written as an MRCLAM log, so that every tool that reads
real logs (``--source mrclam:DIR``, other groups' code) reads it too.

Subjects 1..N are the robots in team order, then the landmarks; barcode =
100 + subject. Odometry is stamped at the start of the interval it covers
(MRCLAM's convention: a control held until the next sample); detections and
truth at the end of their step, truth also at 0 (the initial pose). Stamps
are Unix seconds from ``start_unix_s``; landmarks are exact (std 0). The
robots' initial estimates (the simulation's priors) go to
``Initial_Estimates.dat``, so that a replay starts where the simulation did.

``filter_settings_of`` gives the time-stamped filter's settings
(``simhub.replay.FILTER_SETTINGS``) that model the scenario's own noise, so
that the agents of such a log assume what the simulator did.
"""

from __future__ import annotations

from pathlib import Path

from simhub.config import ScenarioConfig, landmark_ids
from simhub.mrclam import INITIAL_ESTIMATES
from simhub.scenario import Scenario

HEADER = ("# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset format\n"
          "# written by swarmloc from a simulated run\n# {what}\n# {columns}\n")
BARCODE_OFFSET = 100
DEFAULT_START_UNIX_S = 1_700_000_000.0


def _write(path: Path, what: str, columns: str, rows: list[str]) -> None:
    path.write_text(HEADER.format(what=what, columns=columns) + "".join(r + "\n" for r in rows))


def write_mrclam(scenario: Scenario, folder: Path, start_unix_s: float = DEFAULT_START_UNIX_S) -> None:
    """Write ``scenario`` into ``folder`` (created; files in it are replaced)."""
    team = scenario.team
    lms = landmark_ids(scenario.config)
    subject = {rid: n + 1 for n, rid in enumerate(team)} | {lid: len(team) + 1 + n for n, lid in enumerate(lms)}
    folder.mkdir(parents=True, exist_ok=True)
    t0 = start_unix_s
    _write(folder / "Barcodes.dat", "subjects and their barcodes", "Subject #    Barcode #",
           [f"{s} {BARCODE_OFFSET + s}" for s in subject.values()])
    _write(folder / "Landmark_Groundtruth.dat", "landmark positions", "Subject #    x [m]    y [m]    x std-dev [m]    y std-dev [m]",
           [f"{subject[lid]} {scenario.landmarks[lid][0]!r} {scenario.landmarks[lid][1]!r} 0 0" for lid in lms])
    # Each step's odometry at the stamp of the step before: the same instant as that
    # step's detections, to the last bit (a stamp minus dt may round otherwise).
    starts_s = [0.0] + [step.tick.stamp_s for step in scenario.steps[:-1]]
    priors = {p.sender: p for p in scenario.priors}
    _write(folder / INITIAL_ESTIMATES, "the robots' initial estimates",
           "Subject #    x [m]    y [m]    orientation [rad]",
           [f"{subject[rid]} {priors[rid].x_m!r} {priors[rid].y_m!r} {priors[rid].yaw_rad!r}" for rid in team])
    for rid in team:
        n = subject[rid]
        odometry = [f"{t0 + start_s!r} {o.v_mps!r} {o.omega_radps!r}"
                    for start_s, step in zip(starts_s, scenario.steps) for o in step.odometry if o.sender == rid]
        detections = [f"{t0 + d.stamp_s!r} {BARCODE_OFFSET + subject[d.target]} {d.range_m!r} {d.bearing_rad!r}"
                      for step in scenario.steps for d in step.detections if d.sender == rid]
        truth = [f"{t0!r} {t.x_m!r} {t.y_m!r} {t.yaw_rad!r}" for t in scenario.initial_truth if t.sender == rid]
        truth += [f"{t0 + t.stamp_s!r} {t.x_m!r} {t.y_m!r} {t.yaw_rad!r}"
                  for step in scenario.steps for t in step.truth if t.sender == rid]
        _write(folder / f"Robot{n}_Odometry.dat", f"odometry of {rid}", "Time [s]    v [m/s]    w [rad/s]", odometry)
        _write(folder / f"Robot{n}_Measurement.dat", f"detections of {rid}",
               "Time [s]    Subject #    range [m]    bearing [rad]", detections)
        _write(folder / f"Robot{n}_Groundtruth.dat", f"truth of {rid}", "Time [s]    x [m]    y [m]    orientation [rad]",
               truth)


def filter_settings_of(config: ScenarioConfig) -> dict[str, float]:
    """The time-stamped filter's settings for a log of this scenario: the
    simulator's odometry noise per step of ``dt_s`` as densities (a density q
    over dt is a variance q / dt), its range and bearing noise (flat in
    range), its gate, and its prior's spread."""
    return {
        "density_v_m2ps": config.sigma_v_mps ** 2 * config.dt_s,
        "density_omega_rad2ps": config.sigma_omega_radps ** 2 * config.dt_s,
        "range_std_m": config.range_std_m,
        "range_std_per_m": 0.0,
        "bearing_std_rad": config.bearing_std_rad,
        "gate_nis": config.gate_nis,
        "initial_std_m": config.init_err_pos_std_m,
        "initial_yaw_std_rad": config.init_err_yaw_std_rad,
    }
