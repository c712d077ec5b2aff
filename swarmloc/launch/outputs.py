"""The run folder of a distributed run, in the same formats as ``swarmloc sim``.

Built in phases: read what the children reported, score the estimates the
collector saw as the decentralized method of the run's fusion rule
(``de-ekf`` for the paper's), sum the transport figures, then write the files.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from agent.histogram import LatencyHistogram
from swarmloc.eval.catalog import decentralized
from swarmloc.eval.evaluate import SeedResult, aggregate, method_seed_result
from swarmloc.eval.methods import MethodResult
from swarmloc.eval.plots import can_plot, write_plots
from swarmloc.eval.report import clear_outputs, markdown_table, write_estimates, write_json, write_truth
from swarmloc.launch.collector import Collector

# What a run folder of `swarmloc swarm` may hold: the simulated swarm's outputs, a replayed
# log's (swarmloc.launch.logswarm: tum/), and the scenario written as a log under
# --fusion pairwise (log/, filter.json). All are cleared first, so a reused folder holds
# one run only.
SWARM_OUTPUTS = ("run.json", "status.json", "scenario.json", "summary.json", "summary.md", "truth.csv",
                 "recording.rrd", "viewer.json", "estimates", "plots", "agents", "logs", "simhub.json",
                 "transport_per_step.csv", "security", "live-viewer.json", "viewer-status.json", "tum", "log",
                 "filter.json")


def clear_swarm_folder(out: Path, inputs: Sequence[Path | None] = ()) -> None:
    """Remove what any swarm run leaves in ``out``, but for what holds one of the
    run's own ``inputs`` (a log or a filter config kept in the folder)."""
    held = [Path(p).resolve() for p in inputs if p is not None]
    clear_outputs(out, [n for n in SWARM_OUTPUTS if not any(h.is_relative_to((out / n).resolve()) for h in held)])

# The latency figures the launcher prints, best first: a run without fused
# detections has none of the first.
HEADLINE_LATENCIES = (("latency_ms", "detection-to-corrected-estimate"),
                      ("latency_all_detection_steps_ms", "detection-to-estimate"),
                      ("in_agent_latency_ms", "in-agent"))


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def read_reports(out: Path, team: tuple[str, ...]) -> dict[str, dict[str, Any] | None]:
    """Each agent's report file (None: it wrote none, e.g. it was killed)."""
    return {r: read_json(out / "agents" / f"{r}.json") for r in team}


def percentiles_ms(values_s: np.ndarray) -> dict[str, float | int | None]:
    v = values_s[np.isfinite(values_s)] * 1e3
    if v.size == 0:
        return {"n": 0, "p50": None, "p90": None, "p99": None, "max": None}
    return {"n": int(v.size), "p50": round(float(np.percentile(v, 50)), 3),
            "p90": round(float(np.percentile(v, 90)), 3), "p99": round(float(np.percentile(v, 99)), 3),
            "max": round(float(v.max()), 3)}


def merged_latency(reports: list[dict[str, Any]], key: str) -> dict[str, Any]:
    total = LatencyHistogram()
    for rep in reports:
        if key in rep:
            total = total.merge(LatencyHistogram(rep[key]))
    return total.summary_ms()


def decentralized_result(col: Collector, reports: dict[str, dict[str, Any] | None], method: str) -> MethodResult:
    """The estimates the collector saw, with the agents' own counts, as one method's result."""
    def count(key: str) -> dict[str, int]:
        return {r: int((rep or {}).get(key, 0)) for r, rep in reports.items()}
    return MethodResult(method, col.states, count("fused"), count("gated"), count("skipped"),
                        count("skipped_by_sight"), count("degenerate"))


def rejections(launcher: int, agents: dict[str, dict[str, Any] | None], simhub_stats: dict[str, Any]) -> dict[str, Any]:
    """Messages refused: per process, per kind of refusal (``protocol.rejections``) and in total."""
    per_agent = {r: sum((rep or {}).get("refused_by_kind", {}).values()) for r, rep in agents.items()}
    by_kind: Counter[str] = Counter()
    for rep in [*agents.values(), simhub_stats]:
        by_kind.update((rep or {}).get("refused_by_kind", {}))
    out = {"agents": sum(per_agent.values()), "simhub": int(simhub_stats.get("rejected", 0)), "launcher": launcher}
    return out | {"total": sum(out.values()), "per_agent": per_agent, "by_kind": dict(sorted(by_kind.items()))}


def gaps_of(col: Collector, simhub_stats: dict[str, Any]) -> dict[str, int]:
    """Missing estimates of the agents the simhub saw come back: a gap in their
    track, not a failure of the run."""
    rejoined = set(simhub_stats.get("rejoined", []))
    return {r: n for r, n in col.missing_of_survivors(set()).items() if r in rejoined}


def transport_summary(col: Collector, reports: dict[str, dict[str, Any] | None], result: MethodResult,
                      simhub_stats: dict[str, Any], tapped: bool) -> dict[str, Any]:
    """Messages, detections and latencies of the run. Counts only the tap takes
    on the wire are None without it: not counted is not 0."""
    agents = [rep for rep in reports.values() if rep]
    per_kind: dict[str, int] = {}
    for rep in agents:
        for kind, n in rep.get("msgs_out", {}).items():
            per_kind[kind] = per_kind.get(kind, 0) + n

    def tap(value: Any) -> Any:
        return value if tapped else None

    return {
        "inter_agent_messages": sum(rep["inter_agent_messages_out"] for rep in agents),
        "inter_agent_bytes": sum(rep["inter_agent_bytes_out"] for rep in agents),
        "inter_agent_messages_tapped": tap(int(col.inter_agent_per_step.sum())),
        "inter_agent_bytes_tapped": tap(col.inter_agent_bytes),
        "detections": sum(int(rep.get("robot_detections", 0)) for rep in agents),
        "detections_tapped": tap(int(col.robot_detections_total)),
        "detections_by_moving_robots_tapped": tap(int(col.robot_detections.sum())),
        "fused": sum(result.fused.values()),
        # Detections of the anchor fused from the belief it gave earlier in its
        # period (it does not change while the anchor stands still): no message.
        "anchor_reused": sum(int(rep.get("anchor_reused", 0)) for rep in agents),
        # Detections whose target the observer saw clearly after itself in the
        # order: it was expected to refuse, so nobody asked it (agent.ordering.unasked_by_sight).
        "skipped_by_sight": sum(result.skipped_by_sight.values()),
        "gated": sum(result.gated.values()),
        "degenerate": sum(result.degenerate.values()),
        "skipped": sum(result.skipped.values()),
        "messages_per_kind": per_kind,
        # Every input refused, by whom: bad bytes, invalid or misaddressed messages.
        "rejections": rejections(int(col.rejected), reports, simhub_stats),
        "inter_agent_messages_per_kind_tapped": tap(col.kinds),
        # Detection -> corrected estimate, end to end: the simhub publishes a robot's
        # sensors (stamped with the wall clock) -> its agent publishes the estimate,
        # for the steps where a teammate's belief came and was tested, or was due
        # and missed the deadline (AgentNode.e2e_corrected_latency). Measured by
        # every agent; each percentile is the upper edge of a 2.3 % histogram bin.
        "latency_ms": merged_latency(agents, "e2e_corrected_latency_histogram"),
        # The same clock, over every step with a detection of a teammate: also the
        # anchor's (which never fuses) and detections refused by the order.
        "latency_all_detection_steps_ms": merged_latency(agents, "e2e_latency_histogram"),
        # Inside each agent: its step's inputs complete -> its estimate sent.
        "in_agent_latency_ms": merged_latency(agents, "latency_histogram"),
        # As an observer sees it (needs --tap): the launcher receives the sensors ->
        # it receives the estimate. One more hop, and the tap's own load.
        "observed_latency_ms": tap(percentiles_ms(col.est_arrival_s - col.det_arrival_s)),
        "late_steps": simhub_stats.get("late_steps"),
        "late_estimates": simhub_stats.get("late_estimates"),
        "missing_estimates": int(np.isnan(col.states[..., 0]).sum()),
        "agents_reporting": len(agents),
    }


def write_transport_per_step(path: Path, col: Collector, tapped: bool) -> None:
    with path.open("w") as f:
        f.write("step,stationary,detections_by_moving_robots,anchors,requests,replies\n")
        for k, still in enumerate(col.stationary):
            a, rq, rp = col.inter_agent_per_step[k]
            counts = f"{col.robot_detections[k]},{a},{rq},{rp}" if tapped else ",,,"  # not counted: empty, not 0
            f.write(f"{k},{still or ''},{counts}\n")


def draw_plots(who: str, draw: Callable[[], None]) -> None:
    """A run folder's plots/, if matplotlib is there; ``who``: the command that says so if not. A figure that
    fails is said in one line: the run's summary and exit code stand."""
    if not can_plot(who):
        return
    try:
        draw()
    except Exception as e:  # noqa: BLE001 - a figure is not worth the run's outcome
        print(f"{who}: the plots could not be drawn ({type(e).__name__}: {e})", file=sys.stderr)


def write_run_folder(out: Path, summary: dict[str, Any], seed_result: SeedResult, col: Collector,
                     tapped: bool, plots: bool = True, who: str = "swarm") -> None:
    """The simulated swarm's outputs; its plots (if asked) only for a run that took a step and was not
    interrupted."""
    write_json(out / "summary.json", summary)
    (out / "summary.md").write_text(markdown_table(summary["methods"], 1))
    (out / "estimates").mkdir(exist_ok=True)
    for method in seed_result.methods:
        write_estimates(out / "estimates" / f"{method}.csv", [seed_result], method)
    if plots and len(seed_result.stamps_s) and not summary["interrupted"]:
        draw_plots(who, lambda: write_plots(out / "plots", [seed_result], list(seed_result.methods),
                                       next(iter(summary["methods"].values()))["anees_bounds_95"]))
    write_truth(out / "truth.csv", [seed_result])
    write_transport_per_step(out / "transport_per_step.csv", col, tapped)


def summarize_run(out: Path, col: Collector, stamps_s: np.ndarray, seed: int, run_record: dict[str, Any],
                  failures: list[str], interrupted: bool, tapped: bool, plots: bool = True,
                  who: str = "swarm") -> dict[str, Any]:
    """Score the run, write its folder, and return summary.json's content.

    ``run_record`` holds what run.json says of the run (its scenario's name,
    mode, speed and settings among them); ``who``, the command that writes it.
    """
    team = col.team
    reports = read_reports(out, team)
    simhub_stats = read_json(out / "simhub.json") or {}
    config = run_record["config"]
    method = decentralized(config.get("fusion", "ekf"))
    result = decentralized_result(col, reports, method)
    seed_result = SeedResult(seed, team, stamps_s, col.truth,
                             {method: method_seed_result(result, col.truth, team, keep_states=True)})
    methods = aggregate([seed_result], [method])
    summary = {
        "scenario": run_record["scenario"],
        "seeds": [seed],
        "p": config["p"],
        "n_robots": len(team),
        "n_steps": len(stamps_s),
        "mode": run_record["mode"],
        "speed": run_record["speed"],
        "wall_time_s": simhub_stats.get("wall_s"),
        "methods": methods,
        "transport": transport_summary(col, reports, result, simhub_stats, tapped),
        "agents": reports,
        "viewer": read_json(out / "viewer.json"),
        "failures": failures,
        "warnings": [f"agent {r} was dropped from the lockstep barrier for silence: the run is no longer "
                     "deterministic" for r in simhub_stats.get("dropped_for_silence", [])]
                    + [f"agent {r} was cut off and rejoined: {n} of its estimates are missing (a gap)"
                       for r, n in gaps_of(col, simhub_stats).items()],
        # Estimates missing from agents that were cut off (paused, a network fault) and came back.
        "gaps": gaps_of(col, simhub_stats),
        "interrupted": interrupted,
    }
    write_run_folder(out, summary, seed_result, col, tapped, plots, who)
    write_json(out / "run.json", {**run_record, "failures": failures})
    return summary
