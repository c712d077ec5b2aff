"""Run methods over many seeds and aggregate their metrics (no file I/O).

A library call, ``evaluate(config, seeds, methods)``, works without the
command line. Seeds run in worker processes, one seed per task.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import MethodResult, run_method, truth_array
from swarmloc.eval.metrics import Errors, anees_bounds, errors, summarize

COUNT_KEYS = ("n_fused", "n_gated", "n_skipped", "n_skipped_by_sight", "n_degenerate")


@dataclass
class MethodSeedResult:
    """One method on one seed."""

    metrics: dict[str, float]
    per_robot: dict[str, dict[str, float]]
    errors: Errors
    states: np.ndarray | None


@dataclass
class SeedResult:
    seed: int
    team: tuple[str, ...]
    stamps_s: np.ndarray
    truth: np.ndarray | None
    methods: dict[str, MethodSeedResult]


def method_seed_result(
    result: MethodResult, truth: np.ndarray, team: tuple[str, ...], keep_states: bool
) -> MethodSeedResult:
    """One method's metrics on one seed, against the truth."""
    err = errors(result.states, truth)
    counts = (result.fused, result.gated, result.skipped, result.skipped_by_sight, result.degenerate)
    metrics = summarize(err) | {k: float(sum(c.values())) for k, c in zip(COUNT_KEYS, counts)}
    per_robot = {}
    for i, rid in enumerate(team):
        one = Errors(err.pos_err_m[:, i], err.yaw_err_rad[:, i], err.nees[:, i])
        per_robot[rid] = summarize(one) | {k: float(c[rid]) for k, c in zip(COUNT_KEYS, counts)}
    return MethodSeedResult(metrics, per_robot, err, result.states if keep_states else None)


def run_seed(config: ScenarioConfig, seed: int, methods: Sequence[str], keep_states: bool = True) -> SeedResult:
    """Simulate one seed and run each method on the same event stream."""
    scenario = simulate(config, seed)
    truth = truth_array(scenario)
    out = {m: method_seed_result(run_method(m, scenario), truth, scenario.team, keep_states) for m in methods}
    stamps = np.array([s.tick.stamp_s for s in scenario.steps])
    return SeedResult(seed, scenario.team, stamps, truth if keep_states else None, out)


def _run_seed_task(args: tuple[ScenarioConfig, int, tuple[str, ...], bool]) -> SeedResult:
    return run_seed(*args)


def _leave_ctrl_c_to_the_parent() -> None:
    """A worker ignores SIGINT: Ctrl-C reaches the whole process group, and the
    parent, which stops the pool, is the one to say so (in one line)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_tasks(
    tasks: Sequence[tuple[ScenarioConfig, int]],
    methods: Sequence[str],
    jobs: int = 0,
    keep_states: bool = True,
    on_done: Callable[[SeedResult], None] | None = None,
) -> list[SeedResult]:
    """Run (config, seed) tasks in ``jobs`` processes (0: one per core), in task order."""
    jobs = max(1, min(jobs or (os.cpu_count() or 1), len(tasks)))
    args = [(config, seed, tuple(methods), keep_states) for config, seed in tasks]
    results: list[SeedResult] = []
    if jobs == 1:
        for a in args:
            results.append(_run_seed_task(a))
            if on_done:
                on_done(results[-1])
        return results
    with multiprocessing.get_context("spawn").Pool(jobs, initializer=_leave_ctrl_c_to_the_parent) as pool:
        for r in pool.imap(_run_seed_task, args):
            results.append(r)
            if on_done:
                on_done(r)
    return results


def run_seeds(
    config: ScenarioConfig,
    seeds: Sequence[int],
    methods: Sequence[str],
    jobs: int = 0,
    keep_states: bool = True,
    on_done: Callable[[SeedResult], None] | None = None,
) -> list[SeedResult]:
    """Run one configuration over every seed."""
    return run_tasks([(config, s) for s in seeds], methods, jobs, keep_states, on_done)


def _mean_counts(dicts: list[dict[str, float | None]]) -> dict[str, float]:
    """The mean of each count over seeds."""
    return {k: float(np.mean([d[k] for d in dicts])) for k in COUNT_KEYS}


def _pooled(errs: list[Errors], robot: int | None = None) -> dict[str, float | None]:
    """Metrics over every step, robot and seed together (a pooled RMSE, not a
    mean of per-seed RMSEs); ``robot``: one robot's column only."""
    pick = (lambda a: a.ravel()) if robot is None else (lambda a: a[:, robot])
    return summarize(Errors(*(np.concatenate([pick(getattr(e, f)) for e in errs]) for f in Errors._fields)))


def aggregate(results: list[SeedResult], methods: Sequence[str]) -> dict[str, dict]:
    """Per method: metrics pooled over seeds (counts: their mean per seed), per robot, and per seed."""
    team = results[0].team
    # Robots of one seed share the team's common-mode error, so only seeds
    # are independent: the band for n = seeds is the safe (wider) one.
    lo, hi = anees_bounds(len(results))
    out: dict[str, dict] = {}
    for m in methods:
        per_seed = {str(r.seed): r.methods[m].metrics for r in results}
        errs = [r.methods[m].errors for r in results]
        nees = np.asarray([e.nees for e in errs])
        seen = np.isfinite(nees).any(axis=(0, 2))  # steps with a NEES (a stopped run's last may have none)
        nees_steps = np.nanmean(nees[:, seen], axis=(0, 2))
        out[m] = _pooled(errs) | _mean_counts(list(per_seed.values())) | {
            "anees_bounds_95": [lo, hi],
            "anees_steps_in_bounds_frac": float(np.mean((nees_steps >= lo) & (nees_steps <= hi))) if seen.any() else None,
            "per_robot": {rid: _pooled(errs, i) | _mean_counts([r.methods[m].per_robot[rid] for r in results])
                          for i, rid in enumerate(team)},
            "per_seed": per_seed,
        }
    return out


def sweep_p(
    config: ScenarioConfig,
    p_values: Sequence[float],
    seeds: Sequence[int],
    methods: Sequence[str],
    jobs: int = 0,
    on_done: Callable[[SeedResult], None] | None = None,
) -> list[dict]:
    """The error-against-p experiment: one aggregate per value of p."""
    tasks = [(replace(config, p=p), s) for p in p_values for s in seeds]
    results = run_tasks(tasks, methods, jobs, keep_states=False, on_done=on_done)
    n = len(seeds)
    return [
        {"p": p, "methods": aggregate(results[k * n : (k + 1) * n], methods)}
        for k, p in enumerate(p_values)
    ]
