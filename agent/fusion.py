"""How an observer folds a partner's belief into its own: one small interface.

The paper treats the partner's belief as independent of the observer's and
uses it as an uncertain landmark. That ignores cross-correlations, so the
team grows overconfident when information cycles between robots. A
consistent rule (covariance intersection and its relatives) implements the
same ``FusionRule`` and plugs in without touching the agent.
"""

from __future__ import annotations

from typing import Protocol

from agent.ekf import Correction, position_block, update_range_bearing
from agent.models import Cov3, Pose


class FusionRule(Protocol):
    name: str

    def fuse(
        self,
        own_pose: Pose,
        own_cov: Cov3,
        partner_pose: Pose,
        partner_cov: Cov3,
        range_m: float,
        bearing_rad: float,
        var_range_m2: float,
        var_bearing_rad2: float,
        gate_nis: float,
    ) -> Correction:
        """Correct the observer's belief with a detection of the partner."""
        ...


class IndependentEkf:
    """The paper's rule: an EKF update that treats the partner as independent."""

    name = "independent-ekf"

    def fuse(
        self,
        own_pose: Pose,
        own_cov: Cov3,
        partner_pose: Pose,
        partner_cov: Cov3,
        range_m: float,
        bearing_rad: float,
        var_range_m2: float,
        var_bearing_rad2: float,
        gate_nis: float,
    ) -> Correction:
        return update_range_bearing(
            own_pose,
            own_cov,
            partner_pose.x_m,
            partner_pose.y_m,
            position_block(partner_cov),
            range_m,
            bearing_rad,
            var_range_m2,
            var_bearing_rad2,
            gate_nis,
        )


FUSION_RULES: dict[str, type] = {IndependentEkf.name: IndependentEkf}
