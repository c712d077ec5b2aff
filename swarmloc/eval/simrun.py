"""``swarmloc sim`` without its parser: run seeds, write the run folder."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from simhub.config import ScenarioConfig
from swarmloc import __version__
from swarmloc.eval.evaluate import aggregate, run_seeds, sweep_p
from swarmloc.eval.plots import can_plot, plot_error_vs_p, write_plots
from swarmloc.eval.progress import Progress
from swarmloc.eval.tum import write_tum
from swarmloc.eval.report import (
    clear_outputs,
    markdown_table,
    sweep_table,
    write_errors,
    write_estimates,
    write_json,
    write_truth,
)


@dataclass(frozen=True)
class SimRequest:
    scenario_name: str
    config: ScenarioConfig
    seeds: tuple[int, ...]
    methods: tuple[str, ...]
    out_dir: Path
    jobs: int = 0
    sweep_p: tuple[float, ...] = ()
    plots: bool = True
    csv: bool = True
    progress: bool = True
    command: tuple[str, ...] = ()


def _config_record(req: SimRequest) -> dict:
    return {
        "swarmloc_version": __version__,
        "command": list(req.command),
        "scenario": req.scenario_name,
        "config": req.config.to_dict(),
        "seeds": list(req.seeds),
        "methods": list(req.methods),
        "sweep_p": list(req.sweep_p),
    }


# Everything a run writes; cleared first, so a reused folder holds one run only.
RUN_OUTPUTS = ("config.json", "summary.json", "summary.md", "truth.csv", "estimates", "errors", "tum", "plots")


def run_sim(req: SimRequest) -> dict:
    """Run the request and write its folder; return summary.json's content."""
    out = req.out_dir
    out.mkdir(parents=True, exist_ok=True)
    clear_outputs(out, RUN_OUTPUTS)
    write_json(out / "config.json", _config_record(req))
    want_plots = req.plots and can_plot("swarmloc")
    started = time.monotonic()
    if req.sweep_p:
        return _run_sweep(req, want_plots, started)

    bar = Progress(len(req.seeds), "seeds", enabled=req.progress)
    results = run_seeds(req.config, req.seeds, req.methods, req.jobs, on_done=lambda r: bar.advance(note=f"seed {r.seed}"))
    methods = aggregate(results, req.methods)
    summary = {
        "scenario": req.scenario_name,
        "seeds": list(req.seeds),
        "p": req.config.p,
        "n_robots": req.config.robots,
        "n_steps": req.config.steps,
        "wall_time_s": time.monotonic() - started,
        "methods": methods,
    }
    write_json(out / "summary.json", summary)
    (out / "summary.md").write_text(markdown_table(methods, len(req.seeds)))
    if req.csv:
        (out / "estimates").mkdir(exist_ok=True)
        (out / "errors").mkdir(exist_ok=True)
        write_truth(out / "truth.csv", results)
        for m in req.methods:
            write_estimates(out / "estimates" / f"{m}.csv", results, m)
            write_errors(out / "errors" / f"{m}.csv", results, m)
        write_seed_tum(out / "tum", results[0], req.methods)
    if want_plots:
        lo, hi = next(iter(methods.values()))["anees_bounds_95"]
        write_plots(out / "plots", results, req.methods, (lo, hi))
    return summary


def write_seed_tum(folder: Path, result, methods: Sequence[str]) -> None:
    """One seed's trajectories in TUM format: tum/truth/<robot>.txt and tum/<method>/<robot>.txt."""
    assert result.truth is not None
    (folder / "truth").mkdir(parents=True, exist_ok=True)
    for r, rid in enumerate(result.team):
        write_tum(folder / "truth" / f"{rid}.txt", result.stamps_s, result.truth[:, r, :3])
    for m in methods:
        states = result.methods[m].states
        if states is None:
            continue
        (folder / m).mkdir(parents=True, exist_ok=True)
        for r, rid in enumerate(result.team):
            write_tum(folder / m / f"{rid}.txt", result.stamps_s, states[:, r, :3])


def _run_sweep(req: SimRequest, want_plots: bool, started: float) -> dict:
    bar = Progress(len(req.seeds) * len(req.sweep_p), "sweep", enabled=req.progress)
    rows = sweep_p(
        req.config, req.sweep_p, req.seeds, req.methods, req.jobs,
        on_done=lambda r: bar.advance(note=f"seed {r.seed}"),
    )
    summary = {
        "scenario": req.scenario_name,
        "seeds": list(req.seeds),
        "n_robots": req.config.robots,
        "n_steps": req.config.steps,
        "wall_time_s": time.monotonic() - started,
        "sweep": rows,
    }
    write_json(req.out_dir / "summary.json", summary)
    (req.out_dir / "summary.md").write_text(
        f"Error against p, averaged over {len(req.seeds)} seed(s).\n\n" + sweep_table(rows)
    )
    if want_plots:
        (req.out_dir / "plots").mkdir(exist_ok=True)
        plot_error_vs_p(req.out_dir / "plots" / "error_vs_p.png", rows, len(req.seeds))
    return summary


def print_summary(summary: dict, stream=sys.stdout) -> None:
    if "methods" in summary:
        stream.write(markdown_table(summary["methods"], len(summary["seeds"])))
    else:
        stream.write(sweep_table(summary["sweep"]))
