"""The lidar clock offset's first steps, on fresh associations, while it is far off.

    step = offset_step(problem, solution, time_offset_s, estimate)   # Gauss-Newton step, sigma

A point stamped t was measured at t - time_offset_s. The hand-eye's offset can be 10 ms off,
and then the solve's residual gate, set at the current offset, leaves out exactly the pairs a
wrong offset moves apart (cross walls seen going out and coming back): a step from the solve's
own pairs fell short by half. So while the offset is far off, each step is one Gauss-Newton
step of the offset and the graph's unknowns together on pairs found afresh without the gate
(the matching window alone), weighted with a Cauchy kernel, the solve's noise model (its
variance components) held:

    N [dx, dt] = eta        N, eta: the priors' and observations' information and vector

with the offset a variable of the linearised graph (``problem`` built with the navigation's
rates: graphcal.spinning.problem.with_time_offset(..., variable=True)), so its column is the
residuals' analytic derivative (graphcal.factors.PairSums). Its sigma is the profile one,
every other unknown free. graphcal.spinning.calibrate takes these steps until one is small,
then solves the graph with the offset a variable from there, which settles it on the solve's
own optimum.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import Adjustment, Problem, Solution, offset_key
from graphcal.covariance import CliqueCovariance
from graphcal.model import Estimate

Array = NDArray[np.float64]


@dataclass
class OffsetStep:
    """One Gauss-Newton step of the clock offset and the graph's unknowns.

    Attributes
    ----------
    time_offset_s : the offset the step starts from.  delta_s : its step (offset + delta_s is
    the next).  sigma_s : the offset's sigma, every other unknown free (profile).
    blocks : the graph's unknowns as Adjustment.ordering gives them; delta_x : (P,) their step.
    """

    time_offset_s: float
    delta_s: float
    sigma_s: float
    blocks: list[tuple[str, int, int, int]]
    delta_x: Array


def offset_step(problem: Problem, sol: Solution, time_offset_s: float, est: Estimate,
                max_step_s: float = 0.1) -> OffsetStep:
    """The Gauss-Newton step of the clock offset (and the graph's unknowns) from ``est``, on a
    fresh association without the residual gate and with a Cauchy kernel, ``sol``'s noise
    model held; ``problem``: the offset a variable around ``time_offset_s`` (see the module
    docstring). A step beyond ``max_step_s`` in the offset is shortened to it, whole."""
    if not problem.scanners[0].estimate_time_offset:
        raise ValueError("offset_step needs the problem with the clock offset a variable")
    adj, graph, start = offset_graph(problem, sol, est)
    step, variance, blocks = solve_sparse(adj, graph, start)
    col = next(c for kind, s, c, _ in blocks if kind == "offset" and s == 0)
    shrink = min(1.0, max_step_s / max(abs(step[col]), 1e-300))
    return OffsetStep(time_offset_s=time_offset_s, delta_s=float(shrink * step[col]),
                      sigma_s=float(np.sqrt(max(variance, 0.0))), blocks=blocks,
                      delta_x=shrink * step)


def offset_graph(problem: Problem, sol: Solution, est: Estimate
                 ) -> tuple[Adjustment, gtsam.NonlinearFactorGraph, Estimate]:
    """The step's graph: the priors and the observations on a fresh association from ``est``
    (the offset's change zero), without the gate, Cauchy-weighted, ``sol``'s noise model."""
    cfg = problem.config.model_copy(deep=True)
    cfg.solver.robust_kernel = "cauchy"
    adj = Adjustment(Problem(problem.runs, problem.scanners, problem.node_priors, cfg,
                             problem.estimate_trajectory, problem.run_pairs, problem.initial,
                             motions=problem.motions))
    start = est.copy()
    start.time_offset[:] = 0.0  # the geometry is built at time_offset_s
    patches, corr = adj.associate(start)
    data, corr = adj.sums_in_block_order(patches, corr)
    sigma = adj.base_sigmas(patches, corr) * np.sqrt(sol.variance_factor)
    graph = adj._graph(adj.prior_factors(sol.prior_variance, at=start),
                       adj.linear_observation_blocks(data, sigma, start, None)(start))
    return adj, graph, start


def solve_sparse(adj: Adjustment, graph: gtsam.NonlinearFactorGraph, start: Estimate
                 ) -> tuple[Array, float, list[tuple[str, int, int, int]]]:
    """N^-1 eta of the graph linearised at ``start`` (in Adjustment.ordering's columns) and the
    clock offset's variance, by elimination and the Bayes tree's block, never a dense inverse:
    nodes 0.1 s apart in an outage make N thousands of columns wide."""
    _, blocks = adj.ordering()
    keys, dims = adj.variable_keys()
    _, tree = adj.eliminate(graph, adj.values_of(start))
    step = np.asarray(tree.optimize().vector(keys)).ravel()
    return step, float(CliqueCovariance(tree, dims).block(offset_key(0))[0, 0]), blocks


def apply_step(est: Estimate, step: OffsetStep) -> Estimate:
    """The estimate moved by the step's ``delta_x`` (the graph's unknowns following the offset;
    the offset itself moves with the geometry, rebuilt at time_offset_s + delta_s)."""
    out = est.copy()
    for kind, index, col, dim in step.blocks:
        dx = step.delta_x[col:col + dim]
        if kind == "node":
            out.nodes[0][index] += dx
        elif kind == "rpy":
            out.boresight_rpy[index] += dx
        elif kind == "lever":
            out.lever_arm[index] += dx
    return out
