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
from graphcal.errors import SolverError
from graphcal.factors import robust_weights
from graphcal.matching import Correspondences
from graphcal.model import Estimate, interpolate_nodes, node_segments, rotate_vectors
from graphcal.patches import Patches
from graphcal.rotations import rotate_by, rpy_to_matrix

Array = NDArray[np.float64]

# Whitened residuals of the factors and of this module's georeferencing that differ by more
# than this are left out of the offset's column (see offset_step).
MATCH_TOLERANCE = 0.05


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
    delta_x: Array | None = None  # (P,) the step of the graph's unknowns that goes with delta_s
    n_mismatched: int = 0  # observations left out (factor and recomputed residual disagree)
    seconds: float = 0.0  # wall time of the round (this step and the solve after it)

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


@dataclass
class SamplePoints:
    """Every point that enters a correspondence's residual, flat: the residual of correspondence
    m is the sum over its points of ``coef`` times the normal's component of the point (the mean
    of patch b minus the mean of patch a, as graphcal.adjustment.Adjustment.pair_sums forms it).
    """

    run: NDArray[np.int64]
    index: NDArray[np.int64]
    coef: Array
    factor: NDArray[np.int64]
    n_factors: int


def sample_points(patches: list[Patches], corr: Correspondences) -> SamplePoints:
    """The sample points of the correspondences (both patches of each)."""
    run, index, coef, factor = [], [], [], []
    ids = np.arange(len(corr))
    for run_col, patch_col, sign in ((corr.run_a, corr.patch_a, -1.0),
                                     (corr.run_b, corr.patch_b, 1.0)):
        for r in np.unique(run_col):
            sel = run_col == r
            pt = patches[r]
            rows = patch_col[sel]
            mask = pt.sample_mask[rows]
            n = mask.sum(axis=1)
            idx = pt.sample[rows][mask]
            index.append(idx)
            run.append(np.full(len(idx), r, np.int64))
            coef.append(np.repeat(sign / n, n))
            factor.append(np.repeat(ids[sel], n))
    return SamplePoints(np.concatenate(run), np.concatenate(index), np.concatenate(coef),
                        np.concatenate(factor), len(corr))


def residuals_at(problem: Problem, drive: Drive, est: Estimate, corr: Correspondences,
                 samples: SamplePoints, time_offset_s: float) -> Array:
    """The correspondences' residuals (M,) under ``est`` with the points' times corrected by
    ``time_offset_s``: the navigation and the node corrections re-interpolated at t - offset for
    the sample points alone."""
    t_stamp = np.concatenate([run.t for run in drive.runs])
    u_all = np.concatenate([g.u for g in problem.runs])
    start = np.cumsum([0] + [len(g) for g in problem.runs])[samples.run] + samples.index
    t = t_stamp[start] - time_offset_s
    p_nav, R_nav = drive.local.interpolate(t, source=str(drive.spinning.path))
    x_body = u_all[start] @ rpy_to_matrix(*est.boresight_rpy[0]).T + est.lever_arm[0]
    y = rotate_by(R_nav, x_body)
    theta, d = interpolate_nodes(est.nodes[0], *node_segments(problem.node_times[0], t))
    points = p_nav + d + rotate_vectors(theta, y)
    normal = corr.normal[samples.factor]
    return np.bincount(samples.factor, weights=samples.coef * np.sum(normal * points, axis=1),
                       minlength=samples.n_factors)


def offset_step(problem: Problem, drive: Drive, sol: Solution, time_offset_s: float,
                h_s: float = 0.001, max_step_s: float = 0.1, reassociate: bool = False,
                est: Estimate | None = None) -> OffsetStep:
    """The profile Gauss-Newton step of the clock offset around ``sol``, and its sigmas.

    With ``reassociate`` the pairs are found afresh under the solution without the residual
    gate (the matching window alone) and weighted with a Cauchy kernel: the solve's gate, set
    at the current offset, leaves out exactly the pairs a wrong offset moves apart (cross walls
    seen going out and coming back), and the step from the solve's own pairs falls short by
    half. Without it, the solve's pairs, sigmas and weights: the sigma and covariance reported.
    ``est`` (with ``reassociate``) replaces the solution's estimate: the step is then one
    Gauss-Newton step of offset and graph unknowns together from there, the solve's noise model
    (variance components) held.
    """
    est = sol.estimate if est is None or not reassociate else est
    if reassociate:
        cfg = problem.config.model_copy(deep=True)
        cfg.solver.robust_kernel = "cauchy"
        adj = Adjustment(Problem(problem.runs, problem.scanners, problem.node_priors, cfg,
                                                  problem.estimate_trajectory, problem.run_pairs,
                                 problem.initial, motions=problem.motions))
        patches, corr = adj.associate(est)
        sigma = adj.base_sigmas(patches, corr) * np.sqrt(sol.variance_factor)
        inliers = np.ones(len(corr), bool)
        main = adj.prior_factors(sol.prior_variance, at=est)
    else:
        adj = Adjustment(problem)
        patches, corr, sigma = sol.patches, sol.correspondences, sol.observation_sigma
        inliers = sol.inliers if sol.inliers is not None else np.ones(len(corr), bool)
        main = None
    solver = adj.cfg.solver
    samples = sample_points(patches, corr)
    r0 = residuals_at(problem, drive, est, corr, samples, time_offset_s)
    deriv = (residuals_at(problem, drive, est, corr, samples, time_offset_s + h_s)
             - residuals_at(problem, drive, est, corr, samples, time_offset_s - h_s)) / (2.0 * h_s)
    scale = np.sqrt(robust_weights(r0 / sigma, solver.robust_kernel, solver.robust_k)) / sigma
    a = (scale * deriv)[inliers]
    b = -(scale * r0)[inliers]  # gtsam's right-hand side: minus the whitened error

    order, blocks = adj.ordering()
    values = adj.values_of(est)
    factors = adj.observation_factors(adj.pair_sums(patches, corr), sigma, est)
    graph = gtsam.NonlinearFactorGraph()
    for f, keep in zip(factors, inliers):
        if keep:
            graph.add(f)
    if main is None:
        main = sol.graph
    else:
        main.push_back(graph)
    n_obs = graph.size()
    # A negligible prior on every unknown after the observations, so that the dense Jacobian
    # has every column (a node no pair reaches included); only the observations' rows are used.
    for i in range(order.size()):
        key = order.at(i)
        dim = len(values.atVector(key))
        graph.add(gtsam.PriorFactorVector(key, values.atVector(key),
                                          gtsam.noiseModel.Isotropic.Sigma(dim, 1e9)))
    A, b_lin = graph.linearize(values).jacobian(order)
    A, b_lin = A[:n_obs], b_lin[:n_obs]
    # The factors and this module georeference alike: their whitened residuals agree to a few
    # hundredths of a sigma (on the simulated spinning drive with a GNSS outage: at most 0.024,
    # 0.036 with the odometry factors, whose trajectory corrections are rougher). A
    # correspondence where they do not is left out of the offset's column (counted); many such
    # mean the factor core has changed under this module.
    mismatched = np.abs(b_lin - b) > MATCH_TOLERANCE
    if mismatched.mean() > 0.05:
        raise SolverError(f"clock offset: {mismatched.sum()} of {len(b)} linearised observations "
                          "do not match the recomputed residuals (graphcal.spinning.timing "
                          "needs updating for the factor core)")
    a = np.where(mismatched, 0.0, a)
    b = np.where(mismatched, b_lin, b)
    info, eta = main.linearize(values).hessian(order)
    c = A.T @ a
    bordered = np.zeros((len(c) + 1, len(c) + 1))
    bordered[:-1, :-1], bordered[:-1, -1], bordered[-1, :-1] = info, c, c
    bordered[-1, -1] = a @ a
    rhs = np.append(eta, a @ b)
    covariance = np.linalg.inv(bordered)
    step = covariance @ rhs
    shrink = min(1.0, max_step_s / max(abs(step[-1]), 1e-300))
    delta = float(shrink * step[-1])
    return OffsetStep(
        time_offset_s=time_offset_s, delta_s=delta,
        sigma_s=float(np.sqrt(max(covariance[-1, -1], 0.0))),
        conditional_sigma_s=float(1.0 / np.sqrt(max(a @ a, 1e-300))),
        rms_derivative_m_per_ms=float(np.sqrt(np.mean(deriv[inliers] ** 2)) * 1e-3),
        covariance=covariance, blocks=blocks, delta_x=shrink * step[:-1],
        n_mismatched=int(mismatched.sum()))


def apply_step(est: Estimate, step: OffsetStep) -> Estimate:
    """The estimate moved by the step's ``delta_x`` (the graph's unknowns following the offset)."""
    out = est.copy()
    for kind, index, col, dim in step.blocks:
        dx = step.delta_x[col:col + dim]
        if kind == "node":
            out.nodes[0][index] += dx
        elif kind == "rpy":
            out.boresight_rpy[index] += dx
        else:
            out.lever_arm[index] += dx
    return out
