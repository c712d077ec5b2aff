"""The paper's figures, with matplotlib (an optional dependency)."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from swarmloc.eval.evaluate import SeedResult
from swarmloc.eval.catalog import label_of
from swarmloc.eval.report import mean_over_seeds
from swarmloc.eval.metrics import anees_bounds, errors

if TYPE_CHECKING:
    from swarmloc.eval.calibrate import DelayCalibration

COLORS = {"truth": "black", "dr": "tab:red", "l-ekf": "tab:green", "de-ekf": "tab:blue", "c-ekf": "tab:purple",
          "de-ci": "tab:orange", "de-split-ci": "tab:brown", "de-ekf-unordered": "tab:cyan",
          "de-ci-unordered": "tab:olive", "de-split-ci-unordered": "tab:pink", "de-pairwise": "tab:gray",
          "de-relay": "lime"}
PLOT_SUFFIXES = (".png", ".svg", ".pdf")  # the formats a plot file may take
# Dashed: dead reckoning, and the relay rule, which lies on C-EKF's line and would hide under it.
DASHED = ("dr", "de-relay")


def color_of(method: str) -> str:
    return COLORS.get(method, "gold")


def line_of(method: str) -> str:
    return "--" if method in DASHED else "-"


def dashed_last(methods: Sequence[str]) -> list[str]:
    """The methods in their order, the dashed ones last, so that they are drawn over the lines they follow."""
    return sorted(methods, key=lambda m: m in DASHED)


def can_plot(who: str) -> bool:
    """Whether matplotlib (the [plot] extra, which scripts/run installs) is
    there; if not, ``who`` says so in one line on stderr."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print(f"{who}: matplotlib is not installed, so no plots (pip install 'swarmloc[plot]')", file=sys.stderr)
        return False
    return True


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def widest_robot(result: SeedResult) -> int:
    """The robot whose true path spans the largest box: the most telling one to plot."""
    assert result.truth is not None
    span = np.ptp(result.truth[:, :, 0], axis=0) + np.ptp(result.truth[:, :, 1], axis=0)
    return int(np.argmax(span))


def plot_trajectory(path: Path, result: SeedResult, robot_index: int | None = None) -> None:
    """One robot's path (truth, DR, DE-EKF, ...) and its position error over time."""
    plt = _pyplot()
    if robot_index is None:
        robot_index = widest_robot(result)
    fig, (ax, ax_e) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.2]})
    assert result.truth is not None
    t = result.truth[:, robot_index]
    ax.plot(t[:, 0], t[:, 1], color=COLORS["truth"], lw=3, label="truth")
    for m in result.methods:
        if m in result.methods and result.methods[m].states is not None:
            s = result.methods[m].states[:, robot_index]
            ax.plot(s[:, 0], s[:, 1], color=color_of(m), lw=1.2, ls=line_of(m), label=label_of(m))
            ax_e.plot(result.stamps_s, result.methods[m].errors.pos_err_m[:, robot_index], color=color_of(m), label=label_of(m))
    ax.plot(t[0, 0], t[0, 1], "ko", ms=6, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"Trajectory of robot {result.team[robot_index]}, seed {result.seed}")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax_e.set_xlabel("time [s]")
    ax_e.set_ylabel("position error [m]")
    ax_e.set_title("Its position error")
    ax_e.grid(alpha=0.3)
    ax_e.legend(loc="upper left")
    # Margins in inches, as a tight layout would leave them, for none of its cost (a third of the figure's).
    fig.subplots_adjust(left=0.06, right=0.985, bottom=0.1, top=0.93, wspace=0.2)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_errors_over_time(path: Path, results: Sequence[SeedResult], methods: Sequence[str]) -> None:
    """Position and orientation error over time, averaged over seeds and robots."""
    plt = _pyplot()
    fig, (ax_p, ax_y) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    stamps = results[0].stamps_s
    for m in dashed_last(methods):
        ax_p.plot(stamps, mean_over_seeds(results, m, "pos_err_m"), color=color_of(m), ls=line_of(m), label=label_of(m))
        ax_y.plot(stamps, mean_over_seeds(results, m, "yaw_err_rad"), color=color_of(m), ls=line_of(m),
                  label=label_of(m))
    ax_p.set_ylabel("mean position error [m]")
    ax_y.set_ylabel("yaw RMS error [rad]")
    ax_y.set_xlabel("time [s]")
    ax_p.set_title(f"Errors over time ({len(results)} seeds x {len(results[0].team)} robots)")
    for ax in (ax_p, ax_y):
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left")
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.08, top=0.95, hspace=0.08)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_nees_over_time(
    path: Path, results: Sequence[SeedResult], methods: Sequence[str], bounds: tuple[float, float]
) -> None:
    """Per-step ANEES against the chi-square 95 % band of a consistent filter."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    stamps = results[0].stamps_s
    for m in dashed_last(methods):
        ax.plot(stamps, mean_over_seeds(results, m, "nees"), color=color_of(m), ls=line_of(m), label=label_of(m))
    ax.axhspan(bounds[0], bounds[1], color="0.8", alpha=0.6, label="95 % band, consistent")
    ax.axhline(3.0, color="0.4", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("ANEES (3 = consistent)")
    ax.set_title("Consistency: average NEES over seeds and robots")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left")
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.12, top=0.92)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_plots(folder: Path, results: Sequence[SeedResult], methods: Sequence[str], bounds: tuple[float, float]) -> None:
    """A run folder's plots: the first seed's trajectory, errors and NEES over time."""
    folder.mkdir(parents=True, exist_ok=True)
    plot_trajectory(folder / "trajectory.png", results[0])
    plot_errors_over_time(folder / "errors_over_time.png", results, methods)
    plot_nees_over_time(folder / "nees_over_time.png", results, methods, bounds)


def plot_error_vs_p(path: Path, rows: list[dict], n_seeds: int) -> None:
    """Mean position error against detection probability p (paper, Fig. 6)."""
    plt = _pyplot()
    fig, (ax_e, ax_n) = plt.subplots(1, 2, figsize=(11, 4.2))
    ps = [row["p"] for row in rows]
    for m in dashed_last(list(rows[0]["methods"])):
        mean = [row["methods"][m]["pos_mean_err_m"] for row in rows]
        sem = [
            np.std([s["pos_mean_err_m"] for s in row["methods"][m]["per_seed"].values()]) / np.sqrt(n_seeds)
            for row in rows
        ]
        ax_e.errorbar(ps, mean, yerr=sem, color=color_of(m), ls=line_of(m), marker="o", capsize=3, label=label_of(m))
        ax_n.plot(ps, [row["methods"][m]["anees"] for row in rows], color=color_of(m), ls=line_of(m), marker="o",
                  label=label_of(m))
    ax_e.set_xlabel("detection probability p")
    ax_e.set_ylabel("mean position error [m]")
    ax_e.set_title(f"Error against p ({n_seeds} seeds, bars: std. error)")
    lo, hi = anees_bounds(n_seeds)
    ax_n.axhspan(lo, hi, color="0.8", alpha=0.6, label="95 % band, consistent")
    ax_n.axhline(3.0, color="0.4", lw=0.8)
    ax_n.set_yscale("log")
    ax_n.set_xlabel("detection probability p")
    ax_n.set_ylabel("ANEES (3 = consistent)")
    ax_n.set_title("Consistency against p")
    for ax in (ax_e, ax_n):
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="best")
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.12, top=0.92, wspace=0.22)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def band_of_means(n_robots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, the 95 % bounds of a consistent filter's NEES averaged over
    that many robots (NaN where there are none): fewer robots, a wider band."""
    lo, hi = np.full(len(n_robots), np.nan), np.full(len(n_robots), np.nan)
    for n in np.unique(n_robots[n_robots > 0]):
        lo[n_robots == n], hi[n_robots == n] = anees_bounds(int(n))
    return lo, hi


def plot_log_run(folder: Path, team: Sequence[str], stamps_s: np.ndarray, states: Mapping[str, np.ndarray],
                 truth: np.ndarray) -> None:
    """A replayed log: every robot's path (truth and each method's ``states``,
    (samples, robots, 9) on the grid ``stamps_s``), and the position error and
    NEES over time, averaged over the robots scored at each sample. Writes trajectories.png and errors_over_time.png."""
    plt = _pyplot()
    folder.mkdir(parents=True, exist_ok=True)
    # A line of more points than a figure has pixels only costs time to draw.
    every = max(1, len(stamps_s) // 2000)
    truth = truth[::every]
    stamps_s = stamps_s[::every]
    states = {m: s[::every] for m, s in states.items()}
    cols = min(3, len(team))
    rows = (len(team) + cols - 1) // cols
    height_in = 4.2 * rows
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, height_in), squeeze=False)
    # Margins in inches, as a constrained layout would leave them, at a tenth of its cost.
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.55 / height_in, top=1 - 0.35 / height_in, wspace=0.25,
                        hspace=0.3)
    for r, rid in enumerate(team):
        ax = axes[r // cols][r % cols]
        ax.plot(truth[:, r, 0], truth[:, r, 1], color=COLORS["truth"], lw=2.5, label="truth")
        for m, st in states.items():
            ax.plot(st[:, r, 0], st[:, r, 1], color=color_of(m), lw=1.0,
                    ls=line_of(m), label=label_of(m))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(rid)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
    for k in range(len(team), rows * cols):
        axes[k // cols][k % cols].axis("off")
    axes[0][0].legend(loc="upper right", fontsize=8)
    fig.savefig(folder / "trajectories.png", dpi=100)
    plt.close(fig)

    fig, (ax, ax_n) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.08, top=0.95, hspace=0.08)
    positive = False  # a log scale needs one error above 0
    scored = np.zeros(truth.shape[:2], dtype=bool)  # (samples, robots): some method's NEES there
    for m, st in states.items():
        err = errors(st, truth)
        scored |= np.isfinite(err.nees)
        with warnings.catch_warnings():  # a grid sample before any robot started: NaN, not a warning
            warnings.simplefilter("ignore", RuntimeWarning)
            mean_err_m = np.nanmean(err.pos_err_m, axis=1)
            ax.plot(stamps_s, mean_err_m, color=color_of(m), lw=1.0, label=label_of(m))
            ax_n.plot(stamps_s, np.nanmean(err.nees, axis=1), color=color_of(m), lw=1.0)
        positive = positive or bool(np.any(mean_err_m > 0))
    lo, hi = band_of_means(scored.sum(axis=1))
    ax_n.fill_between(stamps_s, lo, hi, step="mid", color="0.8", alpha=0.6, label="95 % band, consistent")
    ax_n.axhline(3.0, color="0.4", lw=0.8)
    for a in (ax, ax_n) if positive else (ax_n,):
        a.set_yscale("log")
    for a in (ax, ax_n):
        a.grid(alpha=0.3, which="both")
        a.legend(loc="upper left")
    ax.set_ylabel("position error, mean over robots [m]")
    ax.set_title("Position error and consistency over time")
    ax_n.set_ylabel("NEES, mean over robots (3 = consistent)")
    ax_n.set_xlabel("time in the log [s]")
    fig.savefig(folder / "errors_over_time.png", dpi=100)
    plt.close(fig)


def plot_tracks(path: Path, tracks: Mapping[str, np.ndarray]) -> None:
    """A team recorded live, with no truth: each robot's estimated path, and
    how sure it was over time (the standard deviation of its position).
    ``tracks``: per robot, rows of (stamp_s, x_m, y_m, position std in m)."""
    plt = _pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax, ax_s) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.2]})
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.11, top=0.92, wspace=0.22)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    positive = False
    for k, (rid, rows) in enumerate(tracks.items()):
        if not len(rows):
            continue
        rows = rows[:: max(1, len(rows) // 2000)]  # more points than pixels only cost time to draw
        color = cycle[k % len(cycle)]
        ax.plot(rows[:, 1], rows[:, 2], color=color, lw=1.2, label=rid)
        ax.plot(rows[0, 1], rows[0, 2], "o", color=color, ms=5)
        ax_s.plot(rows[:, 0], rows[:, 3], color=color, lw=1.0, label=rid)
        positive = positive or bool(np.any(rows[:, 3] > 0))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Estimated paths (a dot: where each began)")
    ax_s.set_xlabel("time [s]")
    ax_s.set_ylabel("position std, sqrt(cxx + cyy) [m]")
    ax_s.set_title("How sure each robot was")
    if positive:
        ax_s.set_yscale("log")
    for a in (ax, ax_s):
        a.grid(alpha=0.3, which="both")
        a.legend(loc="best", fontsize=8)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_delay_match(path: Path, cal: DelayCalibration) -> None:
    """Each robot's match of odometry to truth against the delay tried, and the team's pick."""
    plt = _pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 4.8))
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.11, top=0.92)
    for rid, match in cal.match.items():
        ax.plot(cal.delays_s, match, lw=1.2, label=rid)
    ax.axvline(cal.delay_s, color="0.3", ls="--", lw=1.0, label=f"team: {cal.delay_s:.2f} s")
    ax.set_xlabel("odometry delay [s]")
    ax.set_ylabel("correlation of speed + that of yaw rate (at most 2)")
    ax.set_title(f"Odometry against truth, log time {cal.from_s:g} s to {cal.until_s:.0f} s")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.savefig(path, dpi=100)
    plt.close(fig)
