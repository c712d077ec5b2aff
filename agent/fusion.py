"""How an observer folds a partner's belief into its own: one small interface, several rules.

A detection of robot j by robot i gives z = h(X_i, X_j) + v. Every rule
corrects the observer i, with j's belief (X_j, Sigma_j) as an uncertain
landmark, in the range-bearing kernel of ``agent.ekf``; they differ in what
they assume of the correlation between the two beliefs.

- ``ekf``, the paper's rule: none. R = H_j Sigma_j H_j^T + Q. Once beliefs
  have passed through several robots they share information, so the team
  grows overconfident.
- ``ci``, covariance intersection: any correlation at all. The prior is
  inflated to Sigma_i / w and the measurement-derived part (the partner's
  uncertainty and the sensor noise) to R / (1 - w); w minimises the trace
  of the result (see ``_cost``).
- ``split-ci``, split covariance intersection: each robot keeps its
  covariance as an independent part and a possibly-correlated part. Its own
  odometry noise adds to the independent part; only the correlated parts
  are inflated (by 1 / w and 1 / (1 - w)), the sensor noise is independent.
  What a fusion brings in is marked correlated: the robot passes its belief
  on, so that information can come back to it through any teammate. (Kept
  independent, it never leaves the independent parts, which start as the
  priors, and the rule is the paper's to rounding.) And a robot whose belief
  a teammate took holds no independent part any more from the next step:
  the teammate holds its error now.

A rule is one object per robot: it may keep a state of its own beside the
pose and covariance (``shared``: what the robot sends with its belief).
"""

from __future__ import annotations

import math
from typing import Protocol

from agent.ekf import Correction, Outcome, position_block, update_range_bearing
from agent.models import Cov2, Cov3, MotionStep, Pose, propagate_cov
from protocol.messages import is_psd3

# Golden-section search of w in [W_MIN, 1 - W_MIN]: 24 steps narrow it to 1e-5.
W_MIN = 1e-4
_W_STEPS = 24
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


class FusionRule(Protocol):
    name: str
    shared_size: int  # how many numbers ``shared`` gives

    def shared(self) -> tuple[float, ...]:
        """What this robot sends with its belief, beyond the pose and covariance."""
        ...

    def restore(self, shared: tuple[float, ...], cov: Cov3) -> None:
        """Take up the state that ``shared`` gave, beside the covariance ``cov``
        (a restarted agent's snapshot); ValueError if it is not one."""
        ...

    def predicted(self, step: MotionStep, m_v: float, m_w: float) -> None:
        """This robot moved by ``step`` with control noise diag(m_v, m_w)."""
        ...

    def given(self) -> None:
        """This robot's belief was given to a teammate (it took effect at
        ``step_started``: every teammate asking within one step gets the same)."""
        ...

    def step_started(self) -> None:
        """A new step (or, on a log, the next input) begins."""
        ...

    def corrected(self, c: Correction) -> None:
        """This robot was corrected by something else than ``fuse`` (a landmark, or
        as the target of a teammate's detection), with ``c`` FUSED."""
        ...

    def fuse(
        self,
        own_pose: Pose,
        own_cov: Cov3,
        partner_pose: Pose,
        partner_cov: Cov3,
        partner_shared: tuple[float, ...],
        range_m: float,
        bearing_rad: float,
        var_range_m2: float,
        var_bearing_rad2: float,
        gate_nis: float,
    ) -> Correction:
        """Correct the observer's belief with a detection of the partner."""
        ...


def congruence(t: tuple[float, ...], c: Cov3) -> Cov3:
    """A C A^T, with A row-major and C symmetric (upper triangle)."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = t
    a, b, cc, d, e, f = c
    r00, r01, r02 = a00 * a + a01 * b + a02 * cc, a00 * b + a01 * d + a02 * e, a00 * cc + a01 * e + a02 * f
    r10, r11, r12 = a10 * a + a11 * b + a12 * cc, a10 * b + a11 * d + a12 * e, a10 * cc + a11 * e + a12 * f
    r20, r21, r22 = a20 * a + a21 * b + a22 * cc, a20 * b + a21 * d + a22 * e, a20 * cc + a21 * e + a22 * f
    return (
        r00 * a00 + r01 * a01 + r02 * a02,
        r00 * a10 + r01 * a11 + r02 * a12,
        r00 * a20 + r01 * a21 + r02 * a22,
        r10 * a10 + r11 * a11 + r12 * a12,
        r10 * a20 + r11 * a21 + r12 * a22,
        r20 * a20 + r21 * a21 + r22 * a22,
    )


def _mix(dependent: tuple[float, ...], scale: float, independent: tuple[float, ...]) -> tuple[float, ...]:
    """scale * dependent + independent, term by term (upper triangles)."""
    return tuple(scale * p + q for p, q in zip(dependent, independent))


def _intersect(
    own_pose: Pose,
    own_dependent: Cov3,
    own_independent: Cov3,
    partner_pose: Pose,
    partner_dependent_xy: Cov2,
    partner_independent_xy: Cov2,
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    noise_dependent: bool,
    gate_nis: float,
) -> Correction:
    """The observer's update with the dependent parts inflated, ours by 1 / w and
    the partner's (with the sensor noise if ``noise_dependent``) by 1 / (1 - w),
    at the w of least trace; gated only at that w."""
    def update(w: float, gate: float) -> Correction:
        u = 1.0 / (1.0 - w)
        q = u if noise_dependent else 1.0
        return update_range_bearing(own_pose, _mix(own_dependent, 1.0 / w, own_independent),  # type: ignore[arg-type]
                                    partner_pose.x_m, partner_pose.y_m,
                                    _mix(partner_dependent_xy, u, partner_independent_xy),  # type: ignore[arg-type]
                                    range_m, bearing_rad, var_range_m2 * q, var_bearing_rad2 * q, gate)

    return update(_minimising_w(lambda w: _cost(update(w, math.inf))), gate_nis)


def _minimising_w(cost) -> float:  # type: ignore[no-untyped-def]
    """The w in [W_MIN, 1 - W_MIN] where ``cost(w)`` is least, by golden section
    (the trace of a CI result is convex in w, so unimodal)."""
    lo, hi = W_MIN, 1.0 - W_MIN
    x1, x2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    f1, f2 = cost(x1), cost(x2)
    for _ in range(_W_STEPS):
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - _GOLDEN * (hi - lo)
            f1 = cost(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + _GOLDEN * (hi - lo)
            f2 = cost(x2)
    return x1 if f1 <= f2 else x2


class IndependentEkf:
    """The paper's rule: an EKF update that treats the partner as independent."""

    name = "ekf"
    shared_size = 0

    def shared(self) -> tuple[float, ...]:
        return ()

    def restore(self, shared: tuple[float, ...], cov: Cov3) -> None:
        if shared:
            raise ValueError(f"rule {self.name} keeps no state, got {len(shared)} numbers")

    def predicted(self, step: MotionStep, m_v: float, m_w: float) -> None:
        pass

    def given(self) -> None:
        pass

    def step_started(self) -> None:
        pass

    def corrected(self, c: Correction) -> None:
        pass

    def fuse(
        self,
        own_pose: Pose,
        own_cov: Cov3,
        partner_pose: Pose,
        partner_cov: Cov3,
        partner_shared: tuple[float, ...],
        range_m: float,
        bearing_rad: float,
        var_range_m2: float,
        var_bearing_rad2: float,
        gate_nis: float,
    ) -> Correction:
        return update_range_bearing(own_pose, own_cov, partner_pose.x_m, partner_pose.y_m,
                                    position_block(partner_cov), range_m, bearing_rad,
                                    var_range_m2, var_bearing_rad2, gate_nis)


class CovarianceIntersection(IndependentEkf):
    """Covariance intersection of our belief with what the detection says of us."""

    name = "ci"

    def fuse(
        self,
        own_pose: Pose,
        own_cov: Cov3,
        partner_pose: Pose,
        partner_cov: Cov3,
        partner_shared: tuple[float, ...],
        range_m: float,
        bearing_rad: float,
        var_range_m2: float,
        var_bearing_rad2: float,
        gate_nis: float,
    ) -> Correction:
        # Nothing is known independent: all of both, and the sensor noise with the partner's part.
        return _intersect(own_pose, own_cov, (0.0,) * 6, partner_pose, position_block(partner_cov), (0.0,) * 3,
                          range_m, bearing_rad, var_range_m2, var_bearing_rad2, True, gate_nis)


class SplitCovarianceIntersection:
    """Split covariance intersection; ``independent`` is this robot's independent part."""

    name = "split-ci"
    shared_size = 6

    def __init__(self, prior_cov: Cov3) -> None:
        self.independent: Cov3 = prior_cov  # robots start with independent priors
        self._given = False

    def shared(self) -> tuple[float, ...]:
        return self.independent

    def restore(self, shared: tuple[float, ...], cov: Cov3) -> None:
        if len(shared) != 6:
            raise ValueError(f"rule {self.name} keeps 6 numbers, got {len(shared)}")
        if not _splits(shared, cov):
            raise ValueError(f"rule {self.name}: the independent part is not a covariance within the whole")
        self.independent = shared  # type: ignore[assignment]

    def predicted(self, step: MotionStep, m_v: float, m_w: float) -> None:
        self.independent = propagate_cov(self.independent, step, m_v, m_w)

    def given(self) -> None:
        self._given = True

    def step_started(self) -> None:
        # A teammate now holds our error: none of it is independent of the team
        # any more (fused again later, it would be counted twice). What we
        # gather from here on, our own odometry noise, is.
        if self._given:
            self.independent = (0.0,) * 6
            self._given = False

    def corrected(self, c: Correction) -> None:
        if c.transition is not None:
            self.independent = congruence(c.transition, self.independent)

    def fuse(
        self,
        own_pose: Pose,
        own_cov: Cov3,
        partner_pose: Pose,
        partner_cov: Cov3,
        partner_shared: tuple[float, ...],
        range_m: float,
        bearing_rad: float,
        var_range_m2: float,
        var_bearing_rad2: float,
        gate_nis: float,
    ) -> Correction:
        if len(partner_shared) != 6:
            raise ValueError(f"split-ci needs the partner's independent covariance (6 numbers), got {len(partner_shared)}")
        if not _splits(partner_shared, partner_cov):
            # No split of the partner's covariance: fused, its dependent part would make ours indefinite.
            return Correction(own_pose, own_cov, Outcome.DEGENERATE, math.nan)
        own_ind = self.independent
        partner_ind = position_block(partner_shared)  # type: ignore[arg-type]
        c = _intersect(own_pose, _mix(own_ind, -1.0, own_cov), own_ind, partner_pose,  # type: ignore[arg-type]
                       _mix(partner_ind, -1.0, position_block(partner_cov)), partner_ind,  # type: ignore[arg-type]
                       range_m, bearing_rad, var_range_m2, var_bearing_rad2, False, gate_nis)
        self.corrected(c)  # what came in is marked correlated
        return c


def _splits(independent: tuple[float, ...], cov: Cov3) -> bool:
    """Whether ``independent`` is a covariance within ``cov`` (``cov - independent`` one too), up to the rounding
    of that subtraction, which is relative to ``cov`` (an independent part may be the whole: a robot's own noise
    since it last shared)."""
    whole = max(abs(cov[0]), abs(cov[3]), abs(cov[5]))
    return is_psd3(*independent) and is_psd3(*_mix(independent, -1.0, cov), scale=whole)


def _cost(c: Correction) -> float:
    """What w minimises: the trace of the fused covariance (m^2 and rad^2 added as
    numbers; over the paper's scenario it fuses more accurately than the
    determinant, which lets the yaw's inflation weigh as much as the position's)."""
    if c.outcome is not Outcome.FUSED:
        return math.inf
    return c.cov[0] + c.cov[3] + c.cov[5]


def given_away(shared: tuple[float, ...]) -> tuple[float, ...]:
    """What a belief's ``shared`` part says once its holder has given it (a
    belief kept and fused again): split-ci's independent part is all zero."""
    return (0.0,) * len(shared)


FUSION_RULES: dict[str, str] = {
    IndependentEkf.name: "the paper's EKF update, the partner taken as independent",
    CovarianceIntersection.name: "covariance intersection, w minimising the trace",
    SplitCovarianceIntersection.name: "split covariance intersection: own odometry noise independent, fused information correlated",
}


# The pairwise rule (agent.pairwise) corrects both robots of a detection with one joint
# update: not a rule of the observer alone, so not in FUSION_RULES. Time-stamped agents
# (agent.timed) and the in-process methods run it.
PAIRWISE = "pairwise"
# The relay rule (agent.relay, agent.relaynode) moves inputs, not beliefs: each robot runs the
# centralized filter on what it holds. Not a rule of the observer alone either.
RELAY = "relay"
# The anchors it runs under: landmarks taken into its joint filter, or none.
RELAY_ANCHORS = ("landmarks", "none")


def anchors_refused(fusion: str, anchors: str) -> str | None:
    """Why a fusion rule cannot run under an anchor policy (``--anchors``), or None if it can."""
    if fusion == RELAY and anchors not in RELAY_ANCHORS:
        return (f"the relay rule runs the centralized filter, which has no standing anchors: "
                f"--anchors {' or '.join(RELAY_ANCHORS)}, not {anchors}")
    return None

ALL_FUSION_RULES: dict[str, str] = {
    **FUSION_RULES,
    PAIRWISE: "pairwise cross-covariance factors, both robots corrected by one joint update (Luft et al. 2018; "
              "time-stamped agents and in process)",
    RELAY: "relayed inputs: each robot runs the centralized filter on the inputs it holds, which a detection's "
           "pair exchange (Leung et al. 2010; time-stamped agents and in process)",
}
# The rules that run on time-stamped agents only: each needs the target's part in the update, which
# the stepped agents' order does not give.
TIMESTAMPED_ONLY = (PAIRWISE, RELAY)


def names_another_rule(said: str, ours: str) -> bool:
    """Whether a teammate's message names a fusion rule other than ours (``said``:
    its ``rule``, "" from a sender before schema 1.7, which names none)."""
    return bool(said) and said != ours


def make_rule(name: str, prior_cov: Cov3) -> FusionRule:
    """The rule called ``name`` for one robot whose prior covariance is ``prior_cov``."""
    if name == IndependentEkf.name:
        return IndependentEkf()
    if name == CovarianceIntersection.name:
        return CovarianceIntersection()
    if name == SplitCovarianceIntersection.name:
        return SplitCovarianceIntersection(prior_cov)
    raise ValueError(f"unknown fusion rule {name!r}; choose from {', '.join(FUSION_RULES)}")
