"""Leave-one-run-out sigmas of the boresight: what the data say when one run is missing.

The formal covariance of the joint is local: with the correspondences fixed, the yaw / lateral
trade is sharp, yet across re-associations the cost along it is nearly flat, and navigation
errors the prior model does not describe (sums of sinusoids, random-walk stretches) pull the
boresight run by run. Re-solving without each run in turn shows that pull directly. The jackknife
sigma of n drop-one estimates b_k is

    sigma_J = sqrt((n - 1) / n * sum_k (b_k - mean b)^2),

and the reported sigma is at least the larger of the formal and the jackknife one per angle
(and of the block one, below). Measured on
the drive matrix's good_sinusoids drive: yaw error -28.8 mdeg, formal sigma 8.0, jackknife 30.8;
on good_gm1 (the prior's own error family) the two agree within 30 %.

Two ways to get the drop-one estimates ([solver] jackknife):

- ``linear`` (the default): one Gauss-Newton step of the final linearised problem without the
  run's pairs (Adjustment.drop_out_boresights): one elimination per run, a second or two in
  all; the pairs stay those of the full solution.

With more runs than ``[solver] jackknife_groups`` (12), the runs are dealt round robin into that
many groups and a group is left out at a time (the delete-a-group jackknife, the same formula
with n the number of groups): a 42-run city pays 12 eliminations, not 42.
- ``full``: each drop-one problem solved again from the full solution's boresight (no held
  first stage), re-associating as it goes: about one joint solve per run.

Beside the runs, the drive is cut into ``[solver] jackknife_blocks`` (8) bands across its
longest horizontal axis, equal in correspondences, and each band's correspondences are left out
in turn (linear, whatever ``jackknife`` says): the block jackknife of dependent data. A
navigation error that pulls the boresight where one stretch of street is seen (the same error
in every run there) moves every run's estimate alike, so leaving a run out cannot show it;
leaving the stretch out does. The reported sigma is the largest of the formal, the run and the
block one per angle. Measured on the 42-drive matrix (bench/matrix.md): the block sigma alone
is too small in roll and pitch (RMS error / sigma 2.8 / 2.0), but as a third bound it takes the
drive beyond 3 sigma (smrmsg_optimistic_s304, yaw +47.3 mdeg: 9.3 -> 15.9 mdeg, 3.0 sigma) just
inside, and the RMS of yaw error / sigma over the drives from 1.48 to 1.26, the median yaw sigma
11.6 -> 12.0. With 4, 6, 12 or 16 bands that ratio is 1.31-1.40 and s304 stays outside.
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
    """Drop-out boresight estimates and the sigmas from their spread.

    boresight_rpy_deg : (n, S, 3) the boresight of every scanner with set k left out.
    sigma_deg : (S, 3) the jackknife sigma per scanner and angle.
    dropped : what each set left out ("run_3", or "run_1+run_13+run_25" for a group).
    groups : the number of sets; grouped : whether a set is a group of runs, not one run.
    block_sigma_deg : (S, 3) the block jackknife's sigma (bands of the drive left out), or None.
    block_lever_sigma_m : (S, 3) the block jackknife's lever-arm sigma, or None.
    block_offset_sigma_s : (S,) the block jackknife's clock-offset sigma, or None.
    blocks : the number of bands.
    A block jackknife alone (a spinning lidar's chunks are not runs) has no drop-run estimates:
    ``sigma_deg`` None.
    """

    boresight_rpy_deg: Array
    sigma_deg: Array | None
    dropped: list[str]
    grouped: bool = False
    block_sigma_deg: Array | None = None
    block_lever_sigma_m: Array | None = None
    block_offset_sigma_s: Array | None = None  # (S,) of the clock offsets (zero when held)
    blocks: int = 0

    @property
    def groups(self) -> int:
        return len(self.dropped)


def run_groups(n_runs: int, most: int) -> list[NDArray[np.int64]]:
    """The runs dealt round robin into at most ``most`` sets (one run a set when they fit).

    Run k goes to set k mod g: with runs in time order every set spans the drive, both driving
    directions and every frame angle, as the delete-a-group jackknife wants its groups alike.
    """
    g = min(n_runs, most)
    return [np.arange(k, n_runs, g) for k in range(g)]


def linear_jackknife(adjustment: Adjustment, solution: Solution) -> Jackknife | None:
    """Drop-out estimates from the final linearised problem; None with fewer than MIN_RUNS."""
    runs = adjustment.p.runs
    if len(runs) < MIN_RUNS:
        return None
    sets = run_groups(len(runs), adjustment.cfg.solver.jackknife_groups)
    b = np.degrees(adjustment.drop_out_boresights(solution, sets))
    return _from_estimates(b, _names(runs, sets), len(sets) < len(runs))


def spatial_blocks(solution: Solution, n_blocks: int) -> list[NDArray[np.bool_]]:
    """Masks of the correspondences in ``n_blocks`` bands across the drive's longest horizontal
    axis (the principal axis of their first patches' centroids), equal in count."""
    corr = solution.correspondences
    first = np.cumsum([0] + [len(p.centroid) for p in solution.patches])
    xy = np.concatenate([p.centroid[:, :2] for p in solution.patches])[
        first[corr.run_a] + corr.patch_a]
    xy = xy - xy.mean(axis=0)
    axis = np.linalg.svd(xy, full_matrices=False)[2][0]
    rank = np.argsort(np.argsort(xy @ axis, kind="stable"), kind="stable")
    band = rank * n_blocks // max(len(rank), 1)
    return [band == k for k in range(n_blocks)]


def with_blocks(jackknife: Jackknife | None, adjustment: Adjustment, solution: Solution
                ) -> Jackknife | None:
    """The jackknife with its block sigmas ([solver] jackknife_blocks bands; 0: none), of the
    boresight and the lever arm; ``jackknife`` None: the block jackknife alone."""
    n = adjustment.cfg.solver.jackknife_blocks
    if n < 2 or len(solution.correspondences) < 10 * n:
        return jackknife
    rpy, lever, offset = adjustment.drop_out_correspondences(solution,
                                                             spatial_blocks(solution, n))
    if jackknife is None:
        jackknife = Jackknife(np.empty((0, *rpy.shape[1:])), None, [])
    jackknife.block_sigma_deg = _from_estimates(np.degrees(rpy), []).sigma_deg
    jackknife.block_lever_sigma_m = _from_estimates(lever, []).sigma_deg
    jackknife.block_offset_sigma_s = _from_estimates(offset, []).sigma_deg
    jackknife.blocks = n
    return jackknife


def _names(runs, sets: list[NDArray[np.int64]]) -> list[str]:
    return ["+".join(runs[i].name for i in s) for s in sets]


def _from_estimates(b: Array, dropped: list[str], grouped: bool = False) -> Jackknife:
    n = len(b)
    sigma = np.sqrt((n - 1) / n * np.sum((b - b.mean(axis=0)) ** 2, axis=0))
    return Jackknife(b, sigma, dropped, grouped)


def jackknife_boresight(drive: Drive, problem: Problem, solution: Solution,
                        progress: Progress = no_progress) -> Jackknife | None:
    """Re-solve the joint once without each run (or group); None with fewer than MIN_RUNS."""
    n = len(problem.runs)
    if n < MIN_RUNS:
        return None
    mode = problem.config.solver.mode
    start = {sc.name: np.degrees(solution.estimate.boresight_rpy[s])
             for s, sc in enumerate(problem.scanners)}
    sets = run_groups(n, problem.config.solver.jackknife_groups)
    names = _names(problem.runs, sets)
    estimates = []
    for k, left_out in enumerate(sets):
        progress(f"jackknife: without {names[k]}", 0.9 * k / len(sets))
        sub = build_problem(drive, mode, start, only=[i for i in range(n) if i not in left_out])
        sub.config.solver.coarse_to_fine = False
        sol = Adjustment(sub).solve()
        estimates.append(np.degrees(sol.estimate.boresight_rpy))
    return _from_estimates(np.array(estimates), names, len(sets) < n)
