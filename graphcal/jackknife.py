"""Leave-one-run-out sigmas of the boresight: what the data say when one run is missing.

The formal covariance of the joint is local: with the correspondences fixed, the yaw / lateral
trade is sharp, yet across re-associations the cost along it is nearly flat, and navigation
errors the prior model does not describe (sums of sinusoids, random-walk stretches) pull the
boresight run by run. Re-solving without each run in turn shows that pull directly. The jackknife
sigma of n drop-one estimates b_k is

    sigma_J = sqrt((n - 1) / n * sum_k (b_k - mean b)^2),

and the reported sigma is the larger of the formal and the jackknife one per angle. Measured on
the drive matrix's good_sinusoids drive: yaw error -28.8 mdeg, formal sigma 8.0, jackknife 30.8;
on good_gm1 (the prior's own error family) the two agree within 30 %.

Two ways to get the drop-one estimates ([solver] jackknife):

- ``linear`` (the default): one Gauss-Newton step of the final linearised problem without the
  run's pairs (Adjustment.drop_one_run_boresights): one elimination per run, a second or two in
  all; the pairs stay those of the full solution.
- ``full``: each drop-one problem solved again from the full solution's boresight (no held
  first stage), re-associating as it goes: about one joint solve per run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import Adjustment, Problem, Solution
from graphcal.drive import Drive, Progress, no_progress
from graphcal.problem import build_problem

Array = NDArray[np.float64]

MIN_RUNS = 4  # with fewer, dropping a run often leaves an angle without its opposite direction


@dataclass
class Jackknife:
    """Drop-one boresight estimates and the sigmas from their spread.

    boresight_rpy_deg : (n, S, 3) the boresight of every scanner with run k left out.
    sigma_deg : (S, 3) the jackknife sigma per scanner and angle.
    dropped : the run names, in the order of the first axis.
    """

    boresight_rpy_deg: Array
    sigma_deg: Array
    dropped: list[str]


def linear_jackknife(adjustment: Adjustment, solution: Solution) -> Jackknife | None:
    """Drop-one estimates from the final linearised problem; None with fewer than MIN_RUNS."""
    runs = adjustment.p.runs
    if len(runs) < MIN_RUNS:
        return None
    return _from_estimates(np.degrees(adjustment.drop_one_run_boresights(solution)),
                           [r.name for r in runs])


def _from_estimates(b: Array, dropped: list[str]) -> Jackknife:
    n = len(b)
    sigma = np.sqrt((n - 1) / n * np.sum((b - b.mean(axis=0)) ** 2, axis=0))
    return Jackknife(b, sigma, dropped)


def jackknife_boresight(drive: Drive, problem: Problem, solution: Solution,
                        progress: Progress = no_progress) -> Jackknife | None:
    """Re-solve the joint once without each run; None when there are fewer than MIN_RUNS."""
    n = len(problem.runs)
    if n < MIN_RUNS:
        return None
    mode = problem.config.solver.mode
    start = {sc.name: np.degrees(solution.estimate.boresight_rpy[s])
             for s, sc in enumerate(problem.scanners)}
    estimates = []
    for k in range(n):
        progress(f"jackknife: without {problem.runs[k].name}", 0.9 * k / n)
        sub = build_problem(drive, mode, start, only=[i for i in range(n) if i != k])
        sub.config.solver.coarse_to_fine = False
        sol = Adjustment(sub).solve()
        estimates.append(np.degrees(sol.estimate.boresight_rpy))
    return _from_estimates(np.array(estimates), [r.name for r in problem.runs])
