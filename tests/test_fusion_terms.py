"""Terms of the updates that a wrong line would drop silently, each pinned by a
case where leaving it out changes the answer: the partner's covariance in a
DE-EKF update, the bearing wrap and the Joseph form in C-EKF and in the
unrolled kernel, the corrected beliefs passed down the chain, and degenerate
geometry, which every method and the agent skip and count."""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np

from agent.ekf import Outcome, update_range_bearing
from agent.filter import MeasurementNoise, RobotFilter
from agent.fusion import IndependentEkf
from agent.models import Pose, range_bearing
from protocol.messages import Belief, Detection, Odometry, Prior
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from agent import joint
from swarmloc.eval.catalog import METHODS
from swarmloc.eval.methods import run_method
from tests.fakebus import run_lockstep

OBSERVER = Pose(0.3, -0.2, 0.4)
OBSERVER_COV = (0.04, 0.01, 0.002, 0.05, -0.003, 0.01)
PARTNER = Pose(2.5, 1.1, -1.0)
PARTNER_COV = (0.30, -0.05, 0.0, 0.20, 0.0, 0.02)  # large: its term moves the answer a lot
VAR_R, VAR_B = 1e-4, 1e-4


def _joint_update_of_the_observer(z_r: float, z_b: float) -> tuple[np.ndarray, np.ndarray]:
    """The observer's block after a joint EKF update of both robots, whose
    beliefs start independent: what the paper's rule must equal exactly."""
    x = np.array([*OBSERVER, *PARTNER], dtype=float)
    p = np.zeros((6, 6))
    p[:3, :3] = joint.cov3_to_matrix(OBSERVER_COV)
    p[3:, 3:] = joint.cov3_to_matrix(PARTNER_COV)
    assert joint.update_detection(x, p, 0, 1, z_r, z_b, VAR_R, VAR_B, 1e300) is Outcome.FUSED
    return x[:3], p[:3, :3]


def _measurement() -> tuple[float, float]:
    rb = range_bearing(OBSERVER, PARTNER.x_m, PARTNER.y_m)
    return rb.range_m + 0.03, rb.bearing_rad - 0.02


def test_the_partners_covariance_enters_a_de_ekf_update_in_every_layer():
    z_r, z_b = _measurement()
    want_x, want_p = _joint_update_of_the_observer(z_r, z_b)
    kernel = update_range_bearing(OBSERVER, OBSERVER_COV, PARTNER.x_m, PARTNER.y_m,
                                  (PARTNER_COV[0], PARTNER_COV[1], PARTNER_COV[3]), z_r, z_b, VAR_R, VAR_B, 1e300)
    rule = IndependentEkf().fuse(OBSERVER, OBSERVER_COV, PARTNER, PARTNER_COV, (), z_r, z_b, VAR_R, VAR_B, 1e300)
    robot = RobotFilter("r1", OBSERVER, OBSERVER_COV, measurement_noise=MeasurementNoise(0.01, 0.01), gate_nis=1e300)
    assert robot.fuse_robot(PARTNER, PARTNER_COV, z_r, z_b) is Outcome.FUSED
    for pose, cov in ((kernel.pose, kernel.cov), (rule.pose, rule.cov), (robot.pose, robot.cov)):
        np.testing.assert_allclose(pose, want_x, atol=1e-12)
        np.testing.assert_allclose(joint.cov3_to_matrix(cov), want_p, atol=1e-12)
    # Without the partner's term the answer is far from it: the check can tell.
    blind = update_range_bearing(OBSERVER, OBSERVER_COV, PARTNER.x_m, PARTNER.y_m, (0.0, 0.0, 0.0),
                                 z_r, z_b, VAR_R, VAR_B, 1e300)
    assert np.max(np.abs(np.array(blind.pose) - want_x)) > 1e-3


def test_c_ekf_wraps_the_bearing_innovation():
    """Predicted bearing just under +pi, measured just over -pi: 0.002 rad apart, not 2 pi."""
    x = np.array([0.0, 0.0, 0.0, -2.0, 0.002, 0.0])
    p = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    predicted = range_bearing(Pose(0.0, 0.0, 0.0), -2.0, 0.002)
    assert predicted.bearing_rad > math.pi - 0.01
    before = x.copy()
    outcome = joint.update_detection(x, p, 0, 1, predicted.range_m, -math.pi + 0.001, 1e-4, 1e-4, 9.21)
    assert outcome is Outcome.FUSED
    assert np.max(np.abs(x - before)) < 0.01


def _exact_short_form(p: np.ndarray, h: np.ndarray, r: np.ndarray) -> np.ndarray:
    """P - K S K^T for the optimal K, in exact rational arithmetic on the same floats."""
    n = p.shape[0]
    fp = [[Fraction(float(v)) for v in row] for row in p]
    fh = [[Fraction(float(v)) for v in row] for row in h]

    def mm(a, b):
        return [[sum(a[i][k] * b[k][j] for k in range(len(b))) for j in range(len(b[0]))] for i in range(len(a))]

    ht = [list(c) for c in zip(*fh)]
    hp = mm(fh, fp)
    s = mm(hp, ht)
    s = [[s[i][j] + Fraction(float(r[i, j])) for j in range(2)] for i in range(2)]
    det = s[0][0] * s[1][1] - s[0][1] * s[1][0]
    s_inv = [[s[1][1] / det, -s[0][1] / det], [-s[1][0] / det, s[0][0] / det]]
    k = mm(mm(fp, ht), s_inv)
    khp = mm(k, hp)
    return np.array([[float(fp[i][j] - khp[i][j]) for j in range(n)] for i in range(n)])


# A prior a million times wider than the measurement noise along its axes: the
# short form (I - K H) P then loses the small posterior variances to rounding
# (one comes out negative, -2e-10 against +9e-11), the Joseph form does not.
WIDE_COV = (1e6, 3e5, 0.0, 1e6, 0.0, 1.0)
TINY_VAR = 1e-10
LANDMARK = (3.0, 1.0)


def _wide_case() -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    rb = range_bearing(OBSERVER, *LANDMARK)
    h = joint.observer_jacobian(rb)
    return joint.cov3_to_matrix(WIDE_COV), h, np.diag([TINY_VAR, TINY_VAR]), rb.range_m + 1e-6, rb.bearing_rad - 1e-6


def test_the_short_form_fails_the_wide_case_so_the_check_can_tell():
    p, h, r, _, _ = _wide_case()
    k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    short = (np.eye(3) - k @ h) @ p
    assert np.linalg.eigvalsh(0.5 * (short + short.T))[0] < 0.0


def test_the_unrolled_kernel_keeps_the_joseph_form():
    p, _, _, z_r, z_b = _wide_case()
    c = update_range_bearing(OBSERVER, WIDE_COV, *LANDMARK, (0.0, 0.0, 0.0), z_r, z_b, TINY_VAR, TINY_VAR, 1e300)
    assert c.outcome is Outcome.FUSED
    _, h, r, _, _ = _wide_case()
    exact = np.linalg.eigvalsh(_exact_short_form(p, h, r))
    got = np.linalg.eigvalsh(joint.cov3_to_matrix(c.cov))
    assert got[0] > 0.0
    np.testing.assert_allclose(got, exact, rtol=1e-3)


def test_the_c_ekf_update_keeps_the_joseph_form():
    p, h, r, z_r, z_b = _wide_case()
    rb = range_bearing(OBSERVER, *LANDMARK)
    innovation = np.array([z_r - rb.range_m, z_b - rb.bearing_rad])
    p_after = p.copy()
    assert joint.joseph_update(np.array(OBSERVER, dtype=float), p_after, h, innovation, r, 1e300, [2])[0] \
        is Outcome.FUSED
    got = np.linalg.eigvalsh(p_after)
    exact = np.linalg.eigvalsh(_exact_short_form(p, h, r))
    assert got[0] > 0.0
    np.testing.assert_allclose(got, exact, rtol=1e-3)


def test_beliefs_passed_down_the_chain_are_the_corrected_ones():
    """Every Belief an agent hands a farther robot is its estimate of that
    step, after its own corrections, and never its prediction."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=200, p=0.5), seed=4)
    bus, _ = run_lockstep(sc)
    beliefs = [m for _, channel, _, m in bus.inter_agent if isinstance(m, Belief)]
    assert len(beliefs) > 100
    corrected_first = 0
    for b in beliefs:
        e = bus.estimates[(b.step, b.sender)]
        assert (b.x_m, b.y_m, b.yaw_rad, b.cov) == (e.x_m, e.y_m, e.yaw_rad, e.cov)
        corrected_first += any(m.target == b.sender and m.step == b.step for m in beliefs)
    assert corrected_first > 10  # chains of at least two corrections in one step


# --- degenerate geometry: skipped and counted, never raised


def _coincident_scenario():
    """Step 0 of a 3-robot team, rewritten: r2 starts where r1 does, and no
    robot moves, so r1 and r2 see each other at their own position; r3
    starts on landmark L1 and detects it."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), robots=3, steps=5, p=0.0, landmark_p=0.0), seed=1)
    lx, ly = sc.landmarks["L1"]
    p1 = sc.priors[0]
    priors = (p1, dataclasses.replace(sc.priors[1], x_m=p1.x_m, y_m=p1.y_m),
              dataclasses.replace(sc.priors[2], x_m=lx, y_m=ly))
    steps = []
    for step in sc.steps:
        still = [dataclasses.replace(o, v_mps=0.0, omega_radps=0.0, n_detections={"r1": 1, "r2": 1, "r3": 1}[o.sender])
                 for o in step.odometry]
        k, stamp = step.tick.step, step.tick.stamp_s
        dets = (Detection("r1", stamp, k, "r2", 0.5, 0.1), Detection("r2", stamp, k, "r1", 0.5, 0.1),
                Detection("r3", stamp, k, "L1", 0.5, 0.1))
        steps.append(dataclasses.replace(step, odometry=tuple(still), detections=dets))
    return dataclasses.replace(sc, priors=priors, steps=tuple(steps))


def test_every_method_skips_and_counts_degenerate_geometry():
    sc = _coincident_scenario()
    for name in METHODS:
        result = run_method(name, sc)  # never raises
        assert np.all(np.isfinite(result.states)), name
        if name != "dr":  # dead reckoning fuses nothing, so meets no geometry
            assert sum(result.degenerate.values()) > 0, name


def test_the_agent_skips_and_counts_degenerate_geometry():
    sc = _coincident_scenario()
    bus, states = run_lockstep(sc)
    assert np.all(np.isfinite(states))
    assert sum(n.counters.degenerate for n in bus.nodes.values()) > 0


def test_an_innovation_covariance_that_is_not_finite_is_degenerate_not_raised():
    """A partner's variances at the largest float: S overflows in the unrolled kernel."""
    huge = (1.797e308, 0.0, 1.797e308)
    c = update_range_bearing(OBSERVER, OBSERVER_COV, PARTNER.x_m, PARTNER.y_m, huge, 3.0, 0.1, VAR_R, VAR_B)
    assert c.outcome is Outcome.DEGENERATE and c.pose == OBSERVER and c.cov == OBSERVER_COV


def test_an_innovation_covariance_that_is_not_positive_definite_is_degenerate_not_raised():
    """A partner whose variance is negative (no valid message carries one, but
    the maths must not trust that): S is not positive definite."""
    bad = (-10.0, 0.0, 0.0, -10.0, 0.0, 0.02)
    c = update_range_bearing(OBSERVER, OBSERVER_COV, PARTNER.x_m, PARTNER.y_m, (bad[0], bad[1], bad[3]),
                             3.0, 0.1, VAR_R, VAR_B)
    assert c.outcome is Outcome.DEGENERATE and c.pose == OBSERVER and c.cov == OBSERVER_COV
    x = np.array([*OBSERVER, *PARTNER], dtype=float)
    p = np.zeros((6, 6))
    p[:3, :3] = joint.cov3_to_matrix(OBSERVER_COV)
    p[3:, 3:] = joint.cov3_to_matrix(bad)
    before = (x.copy(), p.copy())
    assert joint.update_detection(x, p, 0, 1, 3.0, 0.1, VAR_R, VAR_B, 9.21) is Outcome.DEGENERATE
    assert np.array_equal(x, before[0]) and np.array_equal(p, before[1])


def test_prior_and_odometry_of_the_rewritten_scenario_are_valid_messages():
    """The degenerate cases above are built from valid messages only."""
    sc = _coincident_scenario()
    assert all(isinstance(m, Prior) for m in sc.priors)
    assert all(isinstance(o, Odometry) and o.v_mps == 0.0 for s in sc.steps for o in s.odometry)


def test_every_update_keeps_a_covariance_a_message_may_carry_or_keeps_the_prior():
    """With priors far wider than any real one, rounding can push the Joseph
    result out of the covariances a message may carry; the kernel then keeps
    the prior (DEGENERATE) instead of handing the agent one it cannot send."""
    from protocol.messages import is_psd3

    rng = np.random.default_rng(5)
    outcomes = set()
    for _ in range(3000):
        a = rng.standard_normal((3, 3)) * 10.0 ** rng.uniform(-3, 55)
        m = a @ a.T + np.eye(3) * 1e-9
        cov = tuple(float(v) for v in (m[0, 0], m[0, 1], m[0, 2], m[1, 1], m[1, 2], m[2, 2]))
        c = update_range_bearing(OBSERVER, cov, PARTNER.x_m, PARTNER.y_m, (1e-4, 0.0, 1e-4),
                                 *_measurement(), VAR_R, VAR_B, 1e300)
        outcomes.add(c.outcome)
        if c.outcome is Outcome.FUSED:
            assert is_psd3(*c.cov) and all(math.isfinite(v) for v in c.cov)
        else:
            assert c.cov == cov and c.pose == OBSERVER
    assert Outcome.FUSED in outcomes
