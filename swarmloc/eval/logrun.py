"""``swarmloc sim --source mrclam:DIR`` without its parser: replay a real log
through the chosen methods and write the run folder.

The folder holds ``config.json``, ``summary.json`` (figures per method and
robot, and every hard input of the log, counted), ``summary.md`` (the same
as tables), ``tum/<method>/<robot>.txt`` and ``tum/truth/<robot>.txt``
(trajectories in TUM format, for evo and other tools) and ``plots/``.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simhub.mrclam import MAX_TRUTH_GAP_S, MrclamLog, read_log
from simhub.replay import ReplayConfig, ReplayInputs, replay_inputs
from swarmloc import __version__
from swarmloc.eval.catalog import label_of
from swarmloc.eval.metrics import Errors, errors, summarize
from swarmloc.eval.progress import Progress
from swarmloc.eval.replay import ReplayRun, run_replay
from swarmloc.eval.report import clear_outputs, write_json
from swarmloc.eval.tum import write_tum

DATASET_CITATION = ("K. Y. K. Leung, Y. Halpern, T. D. Barfoot, H. H. T. Liu, \"The UTIAS Multi-Robot Cooperative "
                    "Localization and Mapping Dataset\", IJRR 30(8), 2011")
# The public reference: CoLo's centralized EKF (LS-Cen), first 600 s of Dataset 6,
# with a position-only state, ground-truth heading and the landmarks.
COLO_LS_CEN_MEAN_ERROR_M = 0.178
# Odometry slower than this is reported: such logs exist, and their dt is large.
LOW_ODOMETRY_RATE_HZ = 20.0

RUN_OUTPUTS = ("config.json", "summary.json", "summary.md", "tum", "plots")


@dataclass(frozen=True)
class LogRequest:
    folder: Path
    config: ReplayConfig
    methods: tuple[str, ...]
    out_dir: Path
    plots: bool = True
    progress: bool = True
    command: tuple[str, ...] = ()


def truth_on_grid(log: MrclamLog, team: tuple[str, ...], stamps_s: np.ndarray) -> np.ndarray:
    """(samples, robots, 3): true x, y, yaw at each stamp; NaN where truth is unknown."""
    return np.stack([log.truth[rid].at_many(stamps_s) for rid in team], axis=1).reshape(len(stamps_s), len(team), 3)


def _metrics(err: Errors, robot: int | None = None) -> dict:
    pick = (lambda a: a) if robot is None else (lambda a: a[:, robot])
    return summarize(Errors(*(pick(a) for a in err))) | {
        "n_samples": int(np.isfinite(pick(err.pos_err_m)).sum())}


def method_summary(run: ReplayRun, err: Errors, blind: tuple[str, ...]) -> dict:
    c = run.counts
    out = _metrics(err) | {
        "n_fused": sum(c.fused.values()),
        "n_gated": sum(c.gated.values()),
        "n_degenerate": sum(c.degenerate.values()),
        "n_skipped": sum(c.skipped.values()),
        "n_corrected_target": sum(c.corrected_target.values()),
        "duties_broken": c.duty_broken,
        "per_robot": {rid: _metrics(err, r) | {"blind": rid in blind, "n_gated": c.gated[rid],
                                               "n_fused": c.fused[rid]}
                      for r, rid in enumerate(run.team)},
    }
    if blind:
        for group, members in (("blind", [r for r, rid in enumerate(run.team) if rid in blind]),
                               ("seeing", [r for r, rid in enumerate(run.team) if rid not in blind])):
            out[group] = summarize(Errors(*(a[:, members] for a in err))) if members else None
    return out


def hard_inputs(log: MrclamLog, inputs: ReplayInputs) -> dict:
    """What the log got wrong, by kind: every count in ``summary.json``."""
    r = log.report
    rates = {}
    for rid, samples in log.odometry.items():
        span = samples[-1].stamp_s - samples[0].stamp_s if len(samples) > 1 else 0.0
        rates[rid] = (len(samples) - 1) / span if span > 0 else 0.0
    odometry_end = {rid: s[-1].stamp_s for rid, s in log.odometry.items() if s}
    truth_end = {rid: (t.stamps_s[-1] if t.stamps_s else None) for rid, t in log.truth.items()}
    return {
        "malformed_lines": r.malformed_lines,
        "out_of_order_rows": r.out_of_order_rows,
        "stray_stamps": r.stray_stamps,
        "implausible_rows": r.implausible_rows,
        "repeated_rows": r.repeated_rows,
        "unknown_barcodes": r.unknown_barcodes,
        "self_detections": r.self_detections,
        "missing_files": r.missing_files,
        "robots_without_odometry": r.robots_without_odometry,
        "robots_without_initial_estimate": r.robots_without_initial_estimate,
        "robots_never_started": [rid for rid in inputs.team if rid not in inputs.starts],
        "inputs_before_start": inputs.before_start,
        "truth_gaps": {rid: t.gaps() for rid, t in log.truth.items()},
        "truth_ends_early_s": {rid: odometry_end[rid] - end for rid, end in truth_end.items()
                               if end is not None and rid in odometry_end and odometry_end[rid] - end > MAX_TRUTH_GAP_S},
        "odometry_rate_hz": rates,
        "low_rate_odometry": sorted(rid for rid, hz in rates.items() if hz < LOW_ODOMETRY_RATE_HZ),
        "landmark_detections_withheld": inputs.withheld,
    }


def _config_record(req: LogRequest) -> dict:
    return {"swarmloc_version": __version__, "command": list(req.command), "source": f"mrclam:{req.folder}",
            "config": req.config.to_dict(), "methods": list(req.methods)}


def run_log(req: LogRequest) -> dict:
    """Replay the log through every method and write the run folder; return summary.json's content."""
    started = time.monotonic()
    log = read_log(req.folder)
    inputs = replay_inputs(log, req.config)
    out = req.out_dir
    out.mkdir(parents=True, exist_ok=True)
    clear_outputs(out, RUN_OUTPUTS)
    write_json(out / "config.json", _config_record(req))
    runs: dict[str, ReplayRun] = {}
    methods: dict[str, dict] = {}
    truth = None
    warnings: list[str] = []
    for m in req.methods:
        bar = Progress(100, f"{m:>6}", enabled=req.progress)

        def advance(frac: float, bar: Progress = bar) -> None:
            bar.advance(int(100 * frac) - bar.done)

        run = run_replay(m, inputs, log.landmarks, req.config, on_progress=advance)
        bar.advance(bar.total - bar.done)
        if truth is None:
            truth = truth_on_grid(log, inputs.team, run.stamps_s)
        err = errors(run.states, truth)
        runs[m] = run
        methods[m] = method_summary(run, err, req.config.blind)
        warnings += [f"{m}: {w}" for w in run.warnings]
    for w in warnings:
        print(f"swarmloc sim: warning: {w}", file=sys.stderr)
    summary = {
        "source": f"mrclam:{req.folder}",
        "dataset": Path(req.folder).name,
        "dataset_citation": DATASET_CITATION,
        "team": list(inputs.team),
        "landmarks": sorted(log.landmarks),
        "anchors": req.config.anchors,
        "blind": list(req.config.blind),
        "until_s": req.config.until_s,
        "replayed_s": inputs.end_s,
        "n_inputs": len(inputs.inputs),
        "hard_inputs": hard_inputs(log, inputs),
        "methods": methods,
        "reference": {"colo_ls_cen_mean_position_error_m_first_600_s_dataset6": COLO_LS_CEN_MEAN_ERROR_M},
        "warnings": warnings,
        "wall_time_s": time.monotonic() - started,
    }
    write_json(out / "summary.json", summary)
    (out / "summary.md").write_text(log_tables(summary))
    assert truth is not None or not req.methods
    if truth is not None:
        _write_tum(out / "tum", runs, truth, inputs.team)
        if req.plots:
            from swarmloc.eval.plots import can_plot, plot_log_run

            if can_plot("swarmloc"):
                plot_log_run(out / "plots", inputs.team, next(iter(runs.values())).stamps_s,
                             {m: run.states for m, run in runs.items()}, truth)
    return summary


def _write_tum(folder: Path, runs: dict[str, ReplayRun], truth: np.ndarray, team: tuple[str, ...]) -> None:
    stamps = next(iter(runs.values())).stamps_s
    (folder / "truth").mkdir(parents=True, exist_ok=True)
    for r, rid in enumerate(team):
        write_tum(folder / "truth" / f"{rid}.txt", stamps, truth[:, r, :3])
    for m, run in runs.items():
        (folder / m).mkdir(parents=True, exist_ok=True)
        for r, rid in enumerate(team):
            write_tum(folder / m / f"{rid}.txt", stamps, run.states[:, r, :3])


def _num(v: float | None, fmt: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def log_tables(summary: dict) -> str:
    """summary.md: the methods, each robot, and the log's hard inputs."""
    span = f"the first {summary['until_s']:g} s" if summary["until_s"] else "the whole log"
    lines = [
        f"{summary['dataset']}, {span} ({summary['replayed_s']:.0f} s replayed), anchors: {summary['anchors']}. "
        "Errors pooled over every robot and sample (every "
        "0.1 s where truth is known).",
        "",
        "| method | mean position error [m] | position RMSE [m] | yaw RMSE [rad] | ANEES (consistent: 3) | fused | gated |",
        "|---|---|---|---|---|---|---|",
    ]
    for m, s in summary["methods"].items():
        lines.append(f"| {label_of(m)} | {_num(s['pos_mean_err_m'], '.3f')} | {_num(s['pos_rmse_m'], '.3f')} | "
                     f"{_num(s['yaw_rmse_rad'], '.3f')} | {_num(s['anees'], '.1f')} | {s['n_fused']} | {s['n_gated']} |")
    lines += ["", f"Reference: CoLo's centralized EKF (LS-Cen), mean position error {COLO_LS_CEN_MEAN_ERROR_M} m over "
              "the first 600 s of Dataset 6, with a position-only state, true heading and the landmarks.", "",
              "Mean position error per robot [m]" + (" (blind: no landmark detections)" if summary["blind"] else ""),
              "", "| method | " + " | ".join(f"{r}{' (blind)' if r in summary['blind'] else ''}" for r in summary["team"])
              + " |", "|---|" + "---|" * len(summary["team"])]
    for m, s in summary["methods"].items():
        lines.append(f"| {label_of(m)} | " + " | ".join(_num(s["per_robot"][r]["pos_mean_err_m"], ".3f")
                                                       for r in summary["team"]) + " |")
    lines += ["", "Hard inputs of the log (each counted, dropped or handled; none stops the replay):", ""]
    for key, value in summary["hard_inputs"].items():
        if key == "odometry_rate_hz":
            value = {r: round(hz, 1) for r, hz in value.items()}
        lines.append(f"- {key.replace('_', ' ')}: {value if value else 'none'}")
    lines += ["", f"Data: {summary['dataset_citation']}."]
    return "\n".join(lines) + "\n"


def print_log_summary(summary: dict, stream=sys.stdout) -> None:
    stream.write(log_tables(summary).split("\n\nReference")[0] + "\n")
