"""The fusion rules beyond the paper's (agent.fusion, agent.pairwise): each
against a two-robot case computed here in numpy from the textbook formulas,
each keeping its covariance symmetric positive definite on any input, and
the properties that tell them apart from the paper's rule."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent import joint
from agent.ekf import Outcome
from agent.fusion import CovarianceIntersection, IndependentEkf, SplitCovarianceIntersection, make_rule
from agent.models import Pose, cov3_of, range_bearing
from agent.filter import RobotFilter
from agent.pairwise import PairwiseFactors, apply_pair_update, factors_of, pair_fuse, pair_update
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import run_method

OBSERVER = Pose(0.3, -0.2, 0.4)
OBSERVER_COV = (0.04, 0.01, 0.002, 0.05, -0.003, 0.01)
PARTNER = Pose(2.5, 1.1, -1.0)
PARTNER_COV = (0.03, -0.005, 0.0, 0.02, 0.0, 0.02)
VAR_R, VAR_B = 1e-3, 1e-3
NO_GATE = 1e300


def _z() -> tuple[float, float]:
    rb = range_bearing(OBSERVER, PARTNER.x_m, PARTNER.y_m)
    return rb.range_m + 0.03, rb.bearing_rad - 0.02


def _m(c: tuple[float, ...]) -> np.ndarray:
    return joint.cov3_to_matrix(c)


def _textbook_update(p_obs: np.ndarray, p_partner_xy: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The observer's EKF update with the partner as an uncertain landmark: new
    pose, new covariance, and A = I - K H."""
    z_r, z_b = _z()
    rb = range_bearing(OBSERVER, PARTNER.x_m, PARTNER.y_m)
    h = joint.observer_jacobian(rb)
    ht = joint.target_jacobian(rb)[:, :2]
    s = h @ p_obs @ h.T + ht @ p_partner_xy @ ht.T + r
    k = p_obs @ h.T @ np.linalg.inv(s)
    nu = np.array([z_r - rb.range_m, math.remainder(z_b - rb.bearing_rad, 2 * math.pi)])
    a = np.eye(3) - k @ h
    return np.array(OBSERVER) + k @ nu, a @ p_obs @ a.T + k @ (ht @ p_partner_xy @ ht.T + r) @ k.T, a


def _best_w(cost) -> float:  # type: ignore[no-untyped-def]
    """A grid search, refined twice: independent of the rule's golden section."""
    lo, hi = 1e-4, 1.0 - 1e-4
    for _ in range(3):
        ws = np.linspace(lo, hi, 401)
        best = ws[int(np.argmin([cost(w) for w in ws]))]
        step = ws[1] - ws[0]
        lo, hi = max(1e-4, best - step), min(1.0 - 1e-4, best + step)
    return float(best)


def test_ci_is_the_textbook_intersection_at_the_w_of_least_trace():
    q = np.diag([VAR_R, VAR_B])
    p_i, p_j = _m(OBSERVER_COV), _m(PARTNER_COV)[:2, :2]

    def at(w: float):  # type: ignore[no-untyped-def]
        return _textbook_update(p_i / w, p_j / (1.0 - w), q / (1.0 - w))

    w = _best_w(lambda w: np.trace(at(w)[1]))
    want_x, want_p, _ = at(w)
    got = CovarianceIntersection().fuse(OBSERVER, OBSERVER_COV, PARTNER, PARTNER_COV, (), *_z(), VAR_R, VAR_B, NO_GATE)
    assert got.outcome is Outcome.FUSED
    # Both searches find w within about 1e-5: the covariances agree to about 1e-7.
    np.testing.assert_allclose(got.pose, want_x, atol=1e-5)
    np.testing.assert_allclose(_m(got.cov), want_p, atol=1e-6 * np.max(np.abs(want_p)))
    # It is not the paper's update: CI trusts the partner less.
    ekf = IndependentEkf().fuse(OBSERVER, OBSERVER_COV, PARTNER, PARTNER_COV, (), *_z(), VAR_R, VAR_B, NO_GATE)
    assert np.trace(_m(got.cov)) > np.trace(_m(ekf.cov)) + 1e-4


def test_split_ci_is_the_textbook_split_intersection_and_marks_what_it_fused_correlated():
    own_ind = (0.01, 0.0, 0.0, 0.02, 0.0, 0.004)  # parts of OBSERVER_COV and PARTNER_COV
    partner_ind = (0.02, 0.0, 0.0, 0.01, 0.0, 0.01)
    q = np.diag([VAR_R, VAR_B])
    p_i, d_i = _m(own_ind), _m(OBSERVER_COV) - _m(own_ind)
    p_j, d_j = _m(partner_ind)[:2, :2], (_m(PARTNER_COV) - _m(partner_ind))[:2, :2]

    def at(w: float):  # type: ignore[no-untyped-def]
        return _textbook_update(d_i / w + p_i, d_j / (1.0 - w) + p_j, q)

    w = _best_w(lambda w: np.trace(at(w)[1]))
    want_x, want_p, a = at(w)
    rule = SplitCovarianceIntersection(own_ind)
    got = rule.fuse(OBSERVER, OBSERVER_COV, PARTNER, PARTNER_COV, partner_ind, *_z(), VAR_R, VAR_B, NO_GATE)
    assert got.outcome is Outcome.FUSED
    np.testing.assert_allclose(got.pose, want_x, atol=1e-5)
    np.testing.assert_allclose(_m(got.cov), want_p, atol=1e-6 * np.max(np.abs(want_p)))
    # The independent part only shrinks through A: all that came in is correlated.
    np.testing.assert_allclose(_m(rule.independent), a @ p_i @ a.T, atol=1e-6 * np.max(np.abs(p_i)))
    assert np.all(np.linalg.eigvalsh(_m(got.cov) - _m(rule.independent)) > 0)


def test_split_ci_refuses_a_partner_that_shares_no_independent_part():
    rule = SplitCovarianceIntersection(OBSERVER_COV)
    try:
        rule.fuse(OBSERVER, OBSERVER_COV, PARTNER, PARTNER_COV, (), *_z(), VAR_R, VAR_B, NO_GATE)
    except ValueError as exc:
        assert "6 numbers" in str(exc)
    else:
        raise AssertionError("split-ci fused without the partner's independent part")


def test_split_ci_takes_no_partner_whose_independent_part_is_not_within_its_covariance():
    """An Answer whose independent part exceeded its covariance was fused: the
    partner's dependent part, cov - shared, was indefinite, and so, later, was ours."""
    own_ind = (0.01, 0.0, 0.0, 0.02, 0.0, 0.004)
    for partner_ind in ((0.3, 0.0, 0.0, 0.01, 0.0, 0.01),  # larger than the partner's covariance
                        (0.01, 0.0, 0.0, -0.01, 0.0, 0.01)):  # not a covariance
        rule = SplitCovarianceIntersection(own_ind)
        got = rule.fuse(OBSERVER, OBSERVER_COV, PARTNER, PARTNER_COV, partner_ind, *_z(), VAR_R, VAR_B, NO_GATE)
        assert got.outcome is Outcome.DEGENERATE and got.cov == OBSERVER_COV and rule.independent == own_ind


def _pairwise(robot_id: str, pose: Pose, cov: tuple[float, ...], team: tuple[str, ...]) -> RobotFilter:
    return RobotFilter(robot_id, pose, cov, gate_nis=NO_GATE, fusion=PairwiseFactors(robot_id, team))


def test_the_pairwise_rule_is_the_joint_update_of_the_pair_and_keeps_the_factors():
    """Three robots; r1 detects r2. The pair's update is the joint EKF's on the
    6x6 covariance rebuilt from the factors; the pair's factors become (S12+, I);
    the third robot's cross-covariances are carried by S_ii+ S_ii^-1."""
    team = ("r1", "r2", "r3")
    f = {r: _pairwise(r, pose, cov, team)
         for r, pose, cov in (("r1", OBSERVER, OBSERVER_COV), ("r2", PARTNER, PARTNER_COV),
                              ("r3", Pose(-1.0, 2.0, 0.3), (0.02, 0.0, 0.0, 0.02, 0.0, 0.01)))}
    s = {r: factors_of(f[r]) for r in team}
    # Some history: r1-r3 and r1-r2 correlated by earlier exchanges (made up).
    s["r1"]["r3"] = np.array([[0.004, 0.001, 0.0], [0.0, 0.003, 0.001], [0.0, 0.0, 0.002]])
    s["r3"]["r1"] = np.eye(3)
    s["r1"]["r2"] = np.array([[0.002, 0.0, 0.0], [0.001, 0.002, 0.0], [0.0, 0.0, 0.001]])
    s["r2"]["r1"] = np.eye(3)
    s12 = s["r1"]["r2"].copy()
    x = np.array([*OBSERVER, *PARTNER])
    p = np.block([[_m(OBSERVER_COV), s12], [s12.T, _m(PARTNER_COV)]])
    assert joint.update_detection(x, p, 0, 1, *_z(), VAR_R, VAR_B, NO_GATE) is Outcome.FUSED
    s13_before = s["r1"]["r3"].copy()
    assert pair_fuse(f["r1"], f["r2"], *_z(), VAR_R, VAR_B, NO_GATE) is Outcome.FUSED
    np.testing.assert_allclose([*f["r1"].pose, *f["r2"].pose], x, atol=1e-12)
    np.testing.assert_allclose(_m(f["r1"].cov), p[:3, :3], atol=1e-12)
    np.testing.assert_allclose(_m(f["r2"].cov), p[3:, 3:], atol=1e-12)
    np.testing.assert_allclose(s["r1"]["r2"] @ s["r2"]["r1"].T, p[:3, 3:], atol=1e-12)
    np.testing.assert_allclose(s["r2"]["r1"], np.eye(3))
    np.testing.assert_allclose(s["r1"]["r3"], p[:3, :3] @ np.linalg.inv(_m(OBSERVER_COV)) @ s13_before, atol=1e-12)


def test_a_pair_update_carries_the_factors_from_the_covariance_it_started_from():
    """The update holds both priors: applying it does not read the robot's
    covariance of the moment, which a caller may already have replaced."""
    team = ("r1", "r2", "r3")
    s_3 = np.array([[0.004, 0.001, 0.0], [0.0, 0.003, 0.001], [0.0, 0.0, 0.002]])  # a factor with r3
    u = pair_update(OBSERVER, OBSERVER_COV, np.zeros((3, 3)), PARTNER, PARTNER_COV, np.zeros((3, 3)), *_z(),
                    VAR_R, VAR_B, NO_GATE)
    assert u.outcome is Outcome.FUSED and u.prior_covs == (OBSERVER_COV, PARTNER_COV)
    for rid, pose, prior, partner, observer, (_, new) in (("r1", OBSERVER, OBSERVER_COV, "r2", True, u.observer),
                                                          ("r2", PARTNER, PARTNER_COV, "r1", False, u.target)):
        f = _pairwise(rid, pose, prior, team)
        factors_of(f)["r3"] = s_3.copy()
        f.cov = (1.0, 0.0, 0.0, 1.0, 0.0, 1.0)  # not the prior
        apply_pair_update(f, u, partner, observer=observer)
        assert f.cov == new
        np.testing.assert_allclose(factors_of(f)["r3"], _m(new) @ np.linalg.inv(_m(prior)) @ s_3, atol=1e-12)


def test_a_pair_whose_factors_disagree_is_updated_as_uncorrelated_and_agrees_again():
    """A lost half (both factors I: each robot last took a target's half) makes
    s_ij s_ji^T no cross-covariance of the pair. The update takes it as zero,
    says so, and leaves factors that agree: the pair's next update is a
    proper one. Factors that agree are used as they are."""
    eye = np.eye(3)
    assert np.linalg.eigvalsh(np.block([[_m(OBSERVER_COV), eye], [eye, _m(PARTNER_COV)]]))[0] < 0
    u = pair_update(OBSERVER, OBSERVER_COV, eye, PARTNER, PARTNER_COV, eye, *_z(), VAR_R, VAR_B, NO_GATE)
    zero = np.zeros((3, 3))
    independent = pair_update(OBSERVER, OBSERVER_COV, zero, PARTNER, PARTNER_COV, zero, *_z(), VAR_R, VAR_B,
                              NO_GATE)
    assert u.outcome is Outcome.FUSED and u.factors_disagreed and not independent.factors_disagreed
    assert (u.observer, u.target) == (independent.observer, independent.target)
    np.testing.assert_array_equal(u.cross, independent.cross)
    team = ("r1", "r2")
    f = {"r1": _pairwise("r1", OBSERVER, OBSERVER_COV, team), "r2": _pairwise("r2", PARTNER, PARTNER_COV, team)}
    factors_of(f["r1"])["r2"], factors_of(f["r2"])["r1"] = eye.copy(), eye.copy()
    assert pair_fuse(f["r1"], f["r2"], *_z(), VAR_R, VAR_B, NO_GATE) is Outcome.FUSED
    again = pair_update(f["r1"].pose, f["r1"].cov, factors_of(f["r1"])["r2"], f["r2"].pose, f["r2"].cov,
                        factors_of(f["r2"])["r1"], *_z(), VAR_R, VAR_B, NO_GATE)
    assert again.outcome is Outcome.FUSED and not again.factors_disagreed


def test_a_factor_carried_past_what_a_float_holds_is_taken_as_no_correlation_not_kept_as_nan():
    """A prior all but singular (1e-200) made S_ii+ S_ii^-1 some 1e200: the
    factors it carried overflowed to NaN, and every later update with those
    teammates, and every Answer carrying them, failed."""
    from agent.pairwise import PairUpdate

    team = ("r1", "r2", "r3")
    f = _pairwise("r1", OBSERVER, OBSERVER_COV, team)
    factors_of(f)["r3"] = np.full((3, 3), 1e200)
    tiny = tuple(1e-200 * v for v in OBSERVER_COV)
    cross = np.full((3, 3), 0.001)
    apply_pair_update(f, PairUpdate(Outcome.FUSED, (OBSERVER, OBSERVER_COV), (PARTNER, PARTNER_COV), cross,
                                    (tiny, PARTNER_COV)), "r2", observer=True)
    assert np.array_equal(factors_of(f)["r3"], np.zeros((3, 3)))
    assert np.array_equal(factors_of(f)["r2"], cross)


def test_a_landmark_or_a_prediction_moves_the_pairwise_factors_exactly():
    """Both touch one robot alone: S_ab+ = A S_ab, with A = G, or I - K H."""
    f = _pairwise("a", OBSERVER, OBSERVER_COV, ("a", "b"))
    factors_of(f)["b"] = np.eye(3) * 0.01
    step = f.predict(0.2, 0.3, 0.05)
    g, _ = joint.motion_jacobians(step)
    np.testing.assert_allclose(factors_of(f)["b"], g @ (np.eye(3) * 0.01), atol=1e-15)
    before, p = factors_of(f)["b"].copy(), _m(f.cov)
    lm, lm_cov = (3.0, 1.0), np.diag([1e-4, 1e-4])
    rb = range_bearing(f.pose, *lm)
    h, ht = joint.observer_jacobian(rb), joint.target_jacobian(rb)[:, :2]
    k = p @ h.T @ np.linalg.inv(h @ p @ h.T + ht @ lm_cov @ ht.T + np.diag([1e-4, 1e-4]))
    assert f.fuse_landmark(*lm, (1e-4, 0.0, 1e-4), rb.range_m + 0.01, rb.bearing_rad) is Outcome.FUSED
    np.testing.assert_allclose(factors_of(f)["b"], (np.eye(3) - k @ h) @ before, atol=1e-12)


def test_in_a_two_robot_team_the_pairwise_rule_is_the_centralized_filter():
    """No third robot can bring a correlation the factors miss: equal to C-EKF,
    detection for detection, over many seeds and steps."""
    for seed in range(3):
        sc = simulate(ScenarioConfig(robots=2, steps=600, p=0.5), seed)
        pw, c = run_method("de-pairwise", sc), run_method("c-ekf", sc)
        assert np.max(np.abs(pw.states - c.states)) <= 1e-9
        assert pw.fused == c.fused and sum(pw.fused.values()) > 100
    # With three, it is not: the factors approximate what a third robot brings.
    sc = simulate(ScenarioConfig(robots=3, steps=600, p=0.5), 0)
    assert np.max(np.abs(run_method("de-pairwise", sc).states - run_method("c-ekf", sc).states)) > 1e-6


def test_split_ci_differs_from_the_paper_rule_on_a_three_robot_chain():
    """r3 anchors; r1 and r2 each fuse r3, then r1 fuses r2. Both now hold r3's
    information: the paper's rule counts it twice; split CI holds it as
    correlated in both and inflates it, so r1 ends less certain. (Kept
    independent, the rule would give the paper's answer to rounding.)"""
    priors = {"r1": (0.05, 0.0, 0.0, 0.05, 0.0, 0.01), "r2": (0.5, 0.0, 0.0, 0.5, 0.0, 0.01),
              "r3": (0.001, 0.0, 0.0, 0.001, 0.0, 0.001)}
    r1, r2, r3 = Pose(0.0, 0.0, 0.0), Pose(1.5, 0.5, 0.2), Pose(3.0, 1.0, -0.4)
    answers = {}
    for name in ("ekf", "split-ci"):
        rules = {r: make_rule(name, prior) for r, prior in priors.items()}
        z = range_bearing(r1, r3.x_m, r3.y_m)
        c0 = rules["r1"].fuse(r1, priors["r1"], r3, priors["r3"], rules["r3"].shared(), z.range_m - 0.01,
                              z.bearing_rad, 1e-4, 1e-4, NO_GATE)
        # r2, uncertain, fuses r3's belief: what it then knows is mostly r3's.
        z = range_bearing(r2, r3.x_m, r3.y_m)
        c2 = rules["r2"].fuse(r2, priors["r2"], r3, priors["r3"], rules["r3"].shared(), z.range_m + 0.01,
                              z.bearing_rad, 1e-4, 1e-4, NO_GATE)
        # r1 fuses r2's corrected belief.
        z = range_bearing(c0.pose, c2.pose.x_m, c2.pose.y_m)
        c1 = rules["r1"].fuse(c0.pose, c0.cov, c2.pose, c2.cov, rules["r2"].shared(), z.range_m, z.bearing_rad,
                              1e-4, 1e-4, NO_GATE)
        answers[name] = c1.cov
    assert np.linalg.det(_m(answers["split-ci"])) > 1.2 * np.linalg.det(_m(answers["ekf"]))
    # And in a simulated team of three, the whole run differs.
    sc = simulate(ScenarioConfig(robots=3, steps=400, p=0.5), 1)
    assert np.max(np.abs(run_method("de-split-ci", sc).states - run_method("de-ekf", sc).states)) > 1e-4


def test_a_belief_fused_again_and_again_is_counted_once_by_ci_and_split_ci():
    """r1 stands and fuses the same standing anchor 200 times, with fresh
    measurement noise each time. The anchor's own error is common to every
    fusion, so r1 cannot become more certain than its own prior and the
    anchor's, combined once: the paper's rule does, the two intersections do
    not. (Split CI: the anchor gave its belief, so from the next step none of
    it is independent.)"""
    anchor_pose, anchor_cov = Pose(2.0, 0.0, 0.0), (0.01, 0.0, 0.0, 0.01, 0.0, 0.01)
    r1_pose, r1_prior = Pose(0.0, 0.0, 0.0), (0.05, 0.0, 0.0, 0.05, 0.0, 0.01)
    z = range_bearing(r1_pose, anchor_pose.x_m, anchor_pose.y_m)
    rng = np.random.default_rng(1)
    final = {}
    for name in ("ekf", "ci", "split-ci"):
        anchor, r1 = make_rule(name, anchor_cov), make_rule(name, r1_prior)
        pose, cov = r1_pose, r1_prior
        for _ in range(200):
            anchor.step_started()
            r1.step_started()
            c = r1.fuse(pose, cov, anchor_pose, anchor_cov, anchor.shared(), z.range_m + rng.normal(0, 0.01),
                        z.bearing_rad + rng.normal(0, 0.01), 1e-4, 1e-4, NO_GATE)
            anchor.given()
            assert c.outcome is Outcome.FUSED
            pose, cov = c.pose, c.cov
        final[name] = cov[0]  # x: along the line of sight, where the range tells
    once_m2 = 1.0 / (1.0 / r1_prior[0] + 1.0 / anchor_cov[0])  # the measurement noise averages out
    assert final["ekf"] < 0.3 * once_m2  # overconfident
    assert final["ci"] >= once_m2
    assert final["split-ci"] >= once_m2


# --- any input: the fused covariance stays symmetric positive definite -------


def _spd(draw, scale: float) -> np.ndarray:  # type: ignore[no-untyped-def]
    """A random SPD 3x3 matrix, eigenvalues in [1e-6, 1] * scale."""
    a = np.array(draw(st.lists(st.floats(-1, 1), min_size=9, max_size=9))).reshape(3, 3)
    q, _ = np.linalg.qr(a + 3 * np.eye(3))
    ev = np.array(draw(st.lists(st.floats(1e-6, 1.0), min_size=3, max_size=3))) * scale
    return q @ np.diag(ev) @ q.T


@st.composite
def _case(draw):  # type: ignore[no-untyped-def]
    obs = Pose(draw(st.floats(-5, 5)), draw(st.floats(-5, 5)), draw(st.floats(-3, 3)))
    ang, dist = draw(st.floats(-3.1, 3.1)), draw(st.floats(0.2, 8.0))
    partner = Pose(obs.x_m + dist * math.cos(ang), obs.y_m + dist * math.sin(ang), draw(st.floats(-3, 3)))
    own, part = _spd(draw, 0.5), _spd(draw, 0.5)
    own_ind = own * draw(st.floats(0.0, 1.0))
    part_ind = part * draw(st.floats(0.0, 1.0))
    noise = draw(st.floats(-0.2, 0.2)), draw(st.floats(-0.2, 0.2))
    var = draw(st.floats(1e-6, 1e-1)), draw(st.floats(1e-6, 1e-1))
    return obs, partner, own, part, own_ind, part_ind, noise, var


def _is_spd(c: tuple[float, ...]) -> bool:
    m = _m(c)
    return bool(np.allclose(m, m.T) and np.min(np.linalg.eigvalsh(m)) > 0.0)


def _c(m: np.ndarray) -> tuple[float, ...]:
    return cov3_of(list((0.5 * (m + m.T)).ravel()))


@settings(max_examples=150, deadline=None)
@given(_case())
def test_every_rules_fused_covariance_stays_symmetric_positive_definite(case):
    obs, partner, own, part, own_ind, part_ind, (nr, nb), (var_r, var_b) = case
    z = range_bearing(obs, partner.x_m, partner.y_m)
    z_r, z_b = max(0.0, z.range_m + nr), math.remainder(z.bearing_rad + nb, 2 * math.pi)
    for name in ("ekf", "ci", "split-ci"):
        rule = make_rule(name, _c(own_ind))
        c = rule.fuse(obs, _c(own), partner, _c(part), _c(part_ind) if name == "split-ci" else (), z_r, z_b,
                      var_r, var_b, NO_GATE)
        assert c.outcome is Outcome.FUSED
        assert _is_spd(c.cov), name
        if name == "split-ci":  # its independent part stays a covariance within the whole
            ind = _m(rule.independent)  # type: ignore[attr-defined]
            assert np.min(np.linalg.eigvalsh(ind)) >= -1e-12
            assert np.min(np.linalg.eigvalsh(_m(c.cov) - ind)) >= -1e-9 * np.max(np.abs(_m(c.cov)))
    a, b = _pairwise("a", obs, _c(own), ("a", "b")), _pairwise("b", partner, _c(part), ("a", "b"))
    factors_of(a)["b"] = 0.3 * np.linalg.cholesky(own) @ np.linalg.cholesky(part).T  # a valid cross-covariance
    factors_of(b)["a"] = np.eye(3)
    assert pair_fuse(a, b, z_r, z_b, var_r, var_b, NO_GATE) is Outcome.FUSED
    cross = factors_of(a)["b"] @ factors_of(b)["a"].T
    for p in (_m(a.cov), _m(b.cov), np.block([[_m(a.cov), cross], [cross.T, _m(b.cov)]])):
        assert np.allclose(p, p.T) and np.min(np.linalg.eigvalsh(p)) > 0.0
