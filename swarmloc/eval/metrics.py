"""Accuracy and consistency metrics, pure numpy.

Names say what they are: the paper's "RMSE" is the mean Euclidean position
error (``pos_mean_err_m``); ``pos_rmse_m`` is the true root mean square.
NEES is e^T Sigma^-1 e of the full pose error (3 degrees of freedom), so a
consistent filter has ANEES near 3.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from agent.models import Cov3, wrap_angles_rad


class Errors(NamedTuple):
    """Per step and robot, shape (steps, robots)."""

    pos_err_m: np.ndarray
    yaw_err_rad: np.ndarray
    nees: np.ndarray


def pose_nees(e_x: Any, e_y: Any, e_yaw: Any, cov: Cov3 | tuple[Any, ...]) -> Any:
    """e^T Sigma^-1 e of a pose error, with Sigma given as its upper triangle
    (xx, xy, xt, yy, yt, tt); floats or numpy arrays of one shape. NaN where
    Sigma is not positive definite."""
    a, b, c, d, f, g = cov
    # Inverse by cofactors of the symmetric matrix [[a,b,c],[b,d,f],[c,f,g]].
    ca = d * g - f * f
    cb = c * f - b * g
    cc = b * f - d * c
    det = a * ca + b * cb + c * cc
    q = (ca * e_x * e_x + (a * g - c * c) * e_y * e_y + (a * d - b * b) * e_yaw * e_yaw
         + 2.0 * (cb * e_x * e_y + cc * e_x * e_yaw + (b * c - a * f) * e_y * e_yaw))
    if isinstance(det, float):
        return q / det if det > 0.0 else math.nan
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(det > 0.0, q / np.where(det > 0.0, det, 1.0), np.nan)


def errors(states: np.ndarray, truth: np.ndarray) -> Errors:
    """Errors of estimates (steps, robots, 9) against truth (steps, robots, 3).

    A missing estimate or truth (NaN, e.g. an agent that died) gives NaN errors.
    """
    present = np.isfinite(states).all(axis=-1) & np.isfinite(truth).all(axis=-1)
    if not present.all():
        states = np.where(present[..., None], states, _UNIT_STATE)
        truth = np.where(present[..., None], truth, 0.0)
    e_x = truth[..., 0] - states[..., 0]
    e_y = truth[..., 1] - states[..., 1]
    e_yaw = wrap_angles_rad(truth[..., 2] - states[..., 2])
    nees = pose_nees(e_x, e_y, e_yaw, tuple(states[..., 3 + k] for k in range(6)))
    out = Errors(np.hypot(e_x, e_y), e_yaw, nees)
    if not present.all():
        out = Errors(*(np.where(present, a, np.nan) for a in out))
    return out


# A harmless stand-in for missing rows: zero pose, unit covariance.
_UNIT_STATE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0])


def summarize(err: Errors) -> dict[str, float]:
    """Scalar metrics over every step and robot of one run (missing rows left out)."""
    if not np.isfinite(err.pos_err_m).any():
        return dict.fromkeys(("pos_mean_err_m", "pos_rmse_m", "yaw_rmse_rad", "anees"), None)
    return {
        "pos_mean_err_m": float(np.nanmean(err.pos_err_m)),
        "pos_rmse_m": float(np.sqrt(np.nanmean(err.pos_err_m**2))),
        "yaw_rmse_rad": float(np.sqrt(np.nanmean(err.yaw_err_rad**2))),
        "anees": float(np.nanmean(err.nees)),
    }


# --- chi-square quantiles, without scipy -----------------------------------


def _regularized_lower_gamma(a: float, x: float) -> float:
    """P(a, x) by its series (x < a + 1) or continued fraction (otherwise)."""
    if x <= 0.0:
        return 0.0
    log_prefix = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        while abs(term) > abs(total) * 1e-15:
            n += 1.0
            term *= x / n
            total += term
        return total * math.exp(log_prefix)
    # Lentz's method for the upper tail Q(a, x).
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return 1.0 - math.exp(log_prefix) * h


def chi2_cdf(x: float, dof: float) -> float:
    return _regularized_lower_gamma(0.5 * dof, 0.5 * x)


def chi2_ppf(q: float, dof: float) -> float:
    """The q-quantile of chi-square(dof), by bisection on the CDF."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"q must be in (0, 1), got {q}")
    lo, hi = 0.0, max(1.0, dof)
    while chi2_cdf(hi, dof) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def anees_bounds(n_samples: int, dof: int = 3, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the mean of n independent NEES values of a consistent filter."""
    tail = 0.5 * (1.0 - confidence)
    total_dof = dof * n_samples
    return chi2_ppf(tail, total_dof) / n_samples, chi2_ppf(1.0 - tail, total_dof) / n_samples
