"""The lidar clock offset, estimated beside the factor graph (not yet one of its variables).

    step = offset_step(problem, drive, solution, time_offset_s)   # Gauss-Newton step and sigma

A point stamped t was measured at t - time_offset_s. Given a solve (its correspondences, their
points and sigmas, the estimate), every correspondence's residual is recomputed with the
navigation re-interpolated at t - (offset +/- h): the same pairs, the same points, new run
geometry. The central difference is each residual's derivative with respect to the offset.

That derivative becomes one more column beside the graph's whitened, linearised system at the
solution (the robust weights as the last solve had them):

    [N   c] [dx ]   [A'b]         N = the graph's information (observations + priors)
    [c'  d] [ddt] = [a'b]         c = A'a, d = a'a, a = whitened derivative, b = whitened residual

so the step in the offset is the profile Gauss-Newton step (every other unknown free to follow)
and the inverse of the bordered matrix is the joint covariance: the offset's sigma from the
curvature of the weighted residual sum of squares at the a-posteriori observation sigmas, and
its correlations with the boresight and lever arm (on straight driving at constant speed a
clock offset is a lever arm along the track: ``v dt``). It is linear algebra around the graph's
solution, not a graph variable: the graph itself solves with the offset held between rounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import Adjustment, Problem, Solution
from graphcal.drive import Drive
from graphcal.spinning.problem import with_time_offset

Array = NDArray[np.float64]


@dataclass
class OffsetStep:
    """One Gauss-Newton step of the clock offset around a solve.

    Attributes
    ----------
    time_offset_s : the offset the solve used.  delta_s : the profile step (offset + delta_s is
    the next).  sigma_s : the offset's sigma, every other unknown free (profile).
    conditional_sigma_s : its sigma were everything else known (1 / sqrt(a'a)).
    rms_derivative_m_per_ms : how much the residuals move per millisecond of offset (RMS).
    covariance : (P + 1, P + 1) joint covariance of the graph's unknowns and the offset (the
    offset last), in the adjustment's ordering; ``blocks`` as Adjustment.ordering gives them.
    """

    time_offset_s: float
    delta_s: float
    sigma_s: float
    conditional_sigma_s: float
    rms_derivative_m_per_ms: float
    covariance: Array
    blocks: list[tuple[str, int, int, int]]

    def correlation(self, kind: str, scanner: int = 0) -> Array:
        """(3,) correlations of the offset with a scanner's "rpy" or "lever" block."""
        for k, s, c, d in self.blocks:
            if k == kind and s == scanner:
                cov = self.covariance
                sd = np.sqrt(np.diag(cov)[c:c + d] * cov[-1, -1])
                return cov[c:c + d, -1] / np.where(sd > 0, sd, np.inf)
        return np.full(3, np.nan)

    def block(self, kind: str, scanner: int = 0) -> Array | None:
        """(3, 3) joint-covariance block of a scanner's "rpy" or "lever" unknowns, or None."""
        for k, s, c, d in self.blocks:
            if k == kind and s == scanner:
                return self.covariance[c:c + d, c:c + d]
        return None


def robust_weights(e: Array, kernel: str, k: float) -> Array:
    """gtsam's robust weights of whitened errors ``e`` (Huber, Cauchy or none)."""
    a = np.abs(e)
    if kernel == "huber":
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + (e / k) ** 2)
    return np.ones_like(e)


def residuals_at(problem: Problem, drive: Drive, sol: Solution, time_offset_s: float) -> Array:
    """The solution's correspondences' residuals (M,) with the points' times re-corrected."""
    adj = Adjustment(with_time_offset(problem, drive, time_offset_s))
    return adj.residuals(adj.pair_sums(sol.patches, sol.correspondences), sol.estimate)


def offset_step(problem: Problem, drive: Drive, sol: Solution, time_offset_s: float,
                h_s: float = 0.001, max_step_s: float = 0.02) -> OffsetStep:
    """The profile Gauss-Newton step of the clock offset around ``sol``, and its sigmas."""
    cfg = problem.config.solver
    inliers = sol.inliers if sol.inliers is not None else np.ones(len(sol.correspondences), bool)
    r0 = residuals_at(problem, drive, sol, time_offset_s)
    deriv = (residuals_at(problem, drive, sol, time_offset_s + h_s)
             - residuals_at(problem, drive, sol, time_offset_s - h_s)) / (2.0 * h_s)
    sigma = sol.observation_sigma
    scale = np.sqrt(robust_weights(r0 / sigma, cfg.robust_kernel, cfg.robust_k)) / sigma
    a = (scale * deriv)[inliers]
    b = -(scale * r0)[inliers]  # gtsam's right-hand side: minus the whitened error

    adj = Adjustment(problem)
    order, blocks = adj.ordering()
    values = adj.values_of(sol.estimate)
    factors = adj.observation_factors(adj.pair_sums(sol.patches, sol.correspondences), sigma,
                                      sol.estimate)
    graph = gtsam.NonlinearFactorGraph()
    for f, keep in zip(factors, inliers):
        if keep:
            graph.add(f)
    A, _ = graph.linearize(values).jacobian(order)
    info, eta = sol.graph.linearize(values).hessian(order)
    c = A.T @ a
    bordered = np.zeros((len(c) + 1, len(c) + 1))
    bordered[:-1, :-1], bordered[:-1, -1], bordered[-1, :-1] = info, c, c
    bordered[-1, -1] = a @ a
    rhs = np.append(eta, a @ b)
    covariance = np.linalg.inv(bordered)
    delta = float(np.clip((covariance @ rhs)[-1], -max_step_s, max_step_s))
    return OffsetStep(
        time_offset_s=time_offset_s, delta_s=delta,
        sigma_s=float(np.sqrt(max(covariance[-1, -1], 0.0))),
        conditional_sigma_s=float(1.0 / np.sqrt(max(a @ a, 1e-300))),
        rms_derivative_m_per_ms=float(np.sqrt(np.mean(deriv[inliers] ** 2)) * 1e-3),
        covariance=covariance, blocks=blocks)
