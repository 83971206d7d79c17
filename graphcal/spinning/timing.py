"""The lidar clock offset's first steps, beside the factor graph, on fresh associations.

    step = offset_step(problem, drive, solution, time_offset_s)   # Gauss-Newton step and sigma

A point stamped t was measured at t - time_offset_s. Given a solve (its correspondences, their
points and sigmas, the estimate), every correspondence's residual is recomputed with the
navigation re-interpolated at t - (offset +/- h): the same pairs, the same points, new run
geometry. The central difference is each residual's derivative with respect to the offset.

That derivative becomes one more column beside the graph's whitened, linearised system at the
solution (the robust weights as the last solve had them):

    [N   c] [dx ]   [A'b]         N = the graph's information (observations + priors)
    [c'  d] [ddt] = [a'b]         c = A'a, d = a'a, a = whitened derivative, b = whitened residual

so the step in the offset is the profile Gauss-Newton step (every other unknown free to follow).
graphcal.spinning.calibrate takes these steps on fresh associations while the offset is far
off (the solve's residual gate would leave out the pairs a wrong offset moves apart); once a
step is small the offset becomes a variable of the graph itself (graphcal.model.RunGeometry's
rates, graphcal.factors.PairSums' rate sums), which settles it on the solve's own optimum.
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
    blocks : the graph's unknowns as Adjustment.ordering gives them; delta_x : (P,) their step
    that goes with delta_s.  n_mismatched : observations left out (factor and recomputed
    residual disagree).
    """

    time_offset_s: float
    delta_s: float
    sigma_s: float
    blocks: list[tuple[str, int, int, int]]
    delta_x: Array
    n_mismatched: int = 0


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
                est: Estimate, h_s: float = 0.001, max_step_s: float = 0.1) -> OffsetStep:
    """The profile Gauss-Newton step of the clock offset from ``est``, and its sigma.

    The pairs are found afresh under ``est`` without the residual gate (the matching window
    alone) and weighted with a Cauchy kernel: the solve's gate, set at the current offset,
    leaves out exactly the pairs a wrong offset moves apart (cross walls seen going out and
    coming back), and a step from the solve's own pairs fell short by half. The step is one
    Gauss-Newton step of the offset and the graph's unknowns together, the solve's noise model
    (``sol``'s variance components) held.
    """
    cfg = problem.config.model_copy(deep=True)
    cfg.solver.robust_kernel = "cauchy"
    adj = Adjustment(Problem(problem.runs, problem.scanners, problem.node_priors, cfg,
                             problem.estimate_trajectory, problem.run_pairs, problem.initial,
                             motions=problem.motions))
    patches, corr = adj.associate(est)
    sigma = adj.base_sigmas(patches, corr) * np.sqrt(sol.variance_factor)
    main = adj.prior_factors(sol.prior_variance, at=est)
    solver = adj.cfg.solver
    samples = sample_points(patches, corr)
    r0 = residuals_at(problem, drive, est, corr, samples, time_offset_s)
    deriv = (residuals_at(problem, drive, est, corr, samples, time_offset_s + h_s)
             - residuals_at(problem, drive, est, corr, samples, time_offset_s - h_s)) / (2.0 * h_s)
    scale = np.sqrt(robust_weights(r0 / sigma, solver.robust_kernel, solver.robust_k)) / sigma
    a = scale * deriv
    b = -scale * r0  # gtsam's right-hand side: minus the whitened error

    order, blocks = adj.ordering()
    values = adj.values_of(est)
    graph = adj._graph(adj.observation_factors(adj.pair_sums(patches, corr), sigma, est))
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
    return OffsetStep(time_offset_s=time_offset_s, delta_s=delta,
                      sigma_s=float(np.sqrt(max(covariance[-1, -1], 0.0))), blocks=blocks,
                      delta_x=shrink * step[:-1], n_mismatched=int(mismatched.sum()))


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
