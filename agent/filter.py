"""The per-robot filter: one robot's latest pose and covariance, nothing more.

Memory is O(1) in the run's length: the filter keeps no history. It knows
only its own odometry and the beliefs that partners hand it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from agent.ekf import CHI2_2DOF_99, Correction, Outcome, update_as_target, update_range_bearing
from agent.fusion import FusionRule, IndependentEkf
from agent.models import (
    Cov2,
    Cov3,
    MotionStep,
    Pose,
    control_noise_alpha,
    control_noise_density,
    control_noise_fixed,
    motion_step,
    propagate_cov,
)

CONTROL_NOISE_MODELS = ("fixed", "alpha", "density")


@dataclass(frozen=True, slots=True)
class ControlNoise:
    """The control-noise covariance M of the motion model.

    - ``fixed``: M = diag(sigma_v^2, sigma_w^2), per odometry sample.
    - ``alpha``: Thrun's M = diag(a1 v^2 + a2 w^2, a3 v^2 + a4 w^2).
    - ``density``: M = diag(q_v, q_w) / dt, for logs with irregular dt.
    """

    model: str = "fixed"
    sigma_v_mps: float = 0.01
    sigma_omega_radps: float = 0.05
    alphas: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    density_v_m2ps: float = 0.0
    density_omega_rad2ps: float = 0.0

    def __post_init__(self) -> None:
        if self.model not in CONTROL_NOISE_MODELS:
            raise ValueError(f"control noise model must be one of {CONTROL_NOISE_MODELS}, got {self.model!r}")

    def covariance(self, v_mps: float, omega_radps: float, dt_s: float) -> tuple[float, float]:
        if self.model == "fixed":
            return control_noise_fixed(self.sigma_v_mps, self.sigma_omega_radps)
        if self.model == "alpha":
            return control_noise_alpha(v_mps, omega_radps, self.alphas)
        return control_noise_density(self.density_v_m2ps, self.density_omega_rad2ps, dt_s)


@dataclass(frozen=True, slots=True)
class MeasurementNoise:
    """Range-bearing noise: sigma_r = range_std_m + range_std_per_m * range."""

    range_std_m: float = 0.01
    bearing_std_rad: float = 0.01
    range_std_per_m: float = 0.0

    def variances(self, range_m: float) -> tuple[float, float]:
        sr = self.range_std_m + self.range_std_per_m * range_m
        return sr * sr, self.bearing_std_rad * self.bearing_std_rad


@dataclass(slots=True)
class FilterCounters:
    predicted: int = 0
    fused: int = 0
    gated: int = 0
    degenerate: int = 0  # no update existed (agent.ekf.Outcome.DEGENERATE)
    skipped: int = 0


@dataclass(slots=True)
class RobotFilter:
    """EKF of one robot. ``pose`` and ``cov`` are its whole state."""

    robot_id: str
    pose: Pose
    cov: Cov3
    control_noise: ControlNoise = field(default_factory=ControlNoise)
    measurement_noise: MeasurementNoise = field(default_factory=MeasurementNoise)
    gate_nis: float = CHI2_2DOF_99
    fusion: FusionRule = field(default_factory=IndependentEkf)
    counters: FilterCounters = field(default_factory=FilterCounters)

    def predict(self, v_mps: float, omega_radps: float, dt_s: float) -> MotionStep:
        """Predict over dt_s; return the motion step (its Jacobians) applied."""
        m_v, m_w = self.control_noise.covariance(v_mps, omega_radps, dt_s)
        step = motion_step(self.pose, v_mps, omega_radps, dt_s)
        self.pose, self.cov = step.pose, propagate_cov(self.cov, step, m_v, m_w)
        self.fusion.predicted(step, m_v, m_w)
        self.counters.predicted += 1
        return step

    def _count(self, outcome: Outcome) -> Outcome:
        if outcome is Outcome.FUSED:
            self.counters.fused += 1
        elif outcome is Outcome.GATED:
            self.counters.gated += 1
        else:
            self.counters.degenerate += 1
        return outcome

    def fuse_robot(
        self, partner_pose: Pose, partner_cov: Cov3, range_m: float, bearing_rad: float,
        partner_shared: tuple[float, ...] = (),
    ) -> Outcome:
        """Correct with a detection of a partner robot whose belief is given, with
        what the partner's fusion rule shares (``FusionRule.shared``)."""
        var_r, var_b = self.measurement_noise.variances(range_m)
        c = self.fusion.fuse(self.pose, self.cov, partner_pose, partner_cov, partner_shared, range_m, bearing_rad,
                             var_r, var_b, self.gate_nis)
        self.pose, self.cov = c.pose, c.cov
        return self._count(c.outcome)

    def fuse_seen_by(
        self, observer_pose: Pose, observer_cov: Cov3, range_m: float, bearing_rad: float
    ) -> Outcome:
        """Correct with a partner's detection of this robot, the partner's belief given."""
        var_r, var_b = self.measurement_noise.variances(range_m)
        c = update_as_target(self.pose, self.cov, observer_pose, observer_cov, range_m, bearing_rad,
                             var_r, var_b, self.gate_nis)
        return self._corrected(c)

    def fuse_landmark(
        self, x_m: float, y_m: float, cov_xy: Cov2, range_m: float, bearing_rad: float
    ) -> Outcome:
        """Correct with a detection of a landmark at a known position."""
        var_r, var_b = self.measurement_noise.variances(range_m)
        c = update_range_bearing(
            self.pose, self.cov, x_m, y_m, cov_xy, range_m, bearing_rad, var_r, var_b, self.gate_nis
        )
        return self._corrected(c)

    def _corrected(self, c: Correction) -> Outcome:
        """A correction by something else than the fusion rule: the rule is told."""
        if c.outcome is Outcome.FUSED:
            self.fusion.corrected(c)
        self.pose, self.cov = c.pose, c.cov
        return self._count(c.outcome)

    def skip(self) -> None:
        """Count a detection this robot may not fuse (order rule or no reply)."""
        self.counters.skipped += 1
