"""The methods: reproducibility, agreement between kernels, and an accuracy
regression of the paper's four over several seeds against figures measured
earlier."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.evaluate import aggregate, run_seed, run_seeds
from swarmloc.eval.catalog import METHODS, parse_methods
from swarmloc.eval.methods import run_dr, run_method, truth_array
from swarmloc.eval.metrics import errors

PAPERS = parse_methods("all")  # DR, L-EKF, DE-EKF and C-EKF: what these figures were measured for


def test_same_seed_gives_identical_results():
    cfg = dataclasses.replace(ScenarioConfig(), steps=300, p=0.5)
    a = run_seed(cfg, 21, METHODS)
    b = run_seed(cfg, 21, METHODS)
    for m in METHODS:
        assert np.array_equal(a.methods[m].states, b.methods[m].states)
        assert a.methods[m].metrics == b.methods[m].metrics


def test_worker_processes_give_the_same_results_as_one_process():
    cfg = dataclasses.replace(ScenarioConfig(), steps=200)
    serial = run_seeds(cfg, [0, 1, 2], PAPERS, jobs=1)
    parallel = run_seeds(cfg, [0, 1, 2], PAPERS, jobs=2)
    assert [r.seed for r in parallel] == [0, 1, 2]
    for s, p in zip(serial, parallel):
        for m in PAPERS:
            assert np.array_equal(s.methods[m].states, p.methods[m].states)


def test_dead_reckoning_is_consistent_and_never_fuses():
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=500), 3)
    r = run_dr(sc)
    assert sum(r.fused.values()) == sum(r.gated.values()) == 0
    nees = errors(r.states, truth_array(sc)).nees
    assert 1.5 < nees.mean() < 5.0


def test_every_method_starts_from_the_prior(short_scenario):
    """The robot that stands at step 0 still holds its prior after it (DR and
    DE-EKF); every other method has moved away from its prior."""
    sc = short_scenario
    still = sc.steps[0].tick.stationary
    i = sc.team.index(still)
    prior = sc.priors[i]
    prior_state = (prior.x_m, prior.y_m, prior.yaw_rad, *(prior.cov[k] for k in (0, 1, 2, 4, 5, 8)))
    for m in METHODS:
        run = lambda sc, m=m: run_method(m, sc)  # noqa: E731
        states = run(sc).states
        assert states.shape == (300, 5, 9)
        assert np.all(np.isfinite(states))
        if m in ("dr", "de-ekf"):
            assert tuple(states[0, i]) == prior_state
        moving = (i + 1) % len(sc.team)
        assert tuple(states[0, moving, :2]) != (sc.priors[moving].x_m, sc.priors[moving].y_m)


@pytest.fixture(scope="module")
def paper_p02():
    results = run_seeds(ScenarioConfig(p=0.2), list(range(8)), PAPERS, jobs=2, keep_states=False)
    return aggregate(results, PAPERS)


def test_accuracy_regression_at_p_0_2(paper_p02):
    """Mean position error over 8 seeds, within about 30 % of the figures
    first measured for these methods (DR 0.055, L-EKF 0.003, DE-EKF 0.019,
    C-EKF 0.008 m), and the paper's ceiling of 0.12 m for DE-EKF."""
    err = {m: paper_p02[m]["pos_mean_err_m"] for m in PAPERS}
    assert err["de-ekf"] <= 0.12
    assert 0.013 <= err["de-ekf"] <= 0.025
    assert 0.005 <= err["c-ekf"] <= 0.0105
    assert 0.002 <= err["l-ekf"] <= 0.0045
    assert 0.03 <= err["dr"] <= 0.075


def test_method_ranking(paper_p02):
    err = {m: paper_p02[m]["pos_mean_err_m"] for m in PAPERS}
    assert err["dr"] == max(err.values())
    assert err["c-ekf"] <= err["de-ekf"]
    assert err["l-ekf"] <= err["c-ekf"]


def test_consistency(paper_p02):
    """C-EKF and L-EKF are consistent (ANEES near 3); DE-EKF ignores the
    cross-correlations and is overconfident, as docs/design.md explains."""
    assert 1.8 <= paper_p02["c-ekf"]["anees"] <= 4.5
    assert 1.8 <= paper_p02["l-ekf"]["anees"] <= 4.5
    assert paper_p02["de-ekf"]["anees"] > 3 * paper_p02["c-ekf"]["anees"]


def test_counts(paper_p02):
    # 20 ordered pairs x 1000 steps x p = 0.2 robot detections per seed.
    c = paper_p02["c-ekf"]
    assert c["n_fused"] + c["n_gated"] == pytest.approx(4000, rel=0.05)
    # The 99 % gate rejects about 1 % of a consistent filter's measurements.
    assert 0.002 < c["n_gated"] / (c["n_fused"] + c["n_gated"]) < 0.03
    d = paper_p02["de-ekf"]
    assert d["n_fused"] + d["n_gated"] + d["n_skipped"] == pytest.approx(c["n_fused"] + c["n_gated"])
    # Of DE-EKF's skips, the sight rule's (not asked); no other method skips so.
    assert 0 < d["n_skipped_by_sight"] < d["n_skipped"]
    assert all(paper_p02[m]["n_skipped_by_sight"] == 0 for m in ("dr", "l-ekf", "c-ekf"))
