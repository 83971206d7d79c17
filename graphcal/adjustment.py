"""The factor graph and its solution: boresight(s) and trajectory corrections from patch pairs.

Variables (graphcal.model): one 6-vector correction per trajectory node of each run, one roll/pitch/
yaw vector per scanner (and a lever arm when asked). Factors:

- the navigation error process at the nodes of each run, as an exact first-order Gauss-Markov chain
  in the navigation's own accuracy, its whitened channels (roll, pitch, heading, east, north, up)
  scaled by variance components estimated from the data (PriorRows);
- a weak prior on each boresight around the nominal (and on each estimated lever arm);
- for a spinning lidar, kiss-icp's motion over node steps as linear two-node factors made at
  the current mounting (graphcal.spinning.relative; fixed weights, like the mounting priors);
- the patch correspondences (graphcal.factors) as block factors: those whose nodes fall in the
  same windows stacked into one gtsam.CustomFactor with vectorised analytic Jacobians, the
  Huber or Cauchy kernel as IRLS weights of the residuals where each solve starts ([solver]
  factor_core = "custom": the reference, one CustomFactor per correspondence with the kernel).

The prior chain is linear, so its factors are gtsam.JacobianFactors (no Python call when iSAM2
relinearises). Covariances and the variance components' redundancies come from the Bayes tree
of the eliminated system (graphcal.covariance): only the blocks of the inverse that the report
and the traces need, never the dense inverse ([solver] covariance = "dense": the reference).

The solve runs in stages (Adjustment.stages): in joint mode by default the boresight first with the
trajectory held, then boresight and trajectory together. Each stage iterates: associate (patches
under the current estimate, pairs within a residual gate), solve in iSAM2 (or batch LM), refit
without outliers at a stage's first iteration, re-estimate the variance components on the
linearised problem (Foerstner's iteration), and re-associate only when the estimate has moved
enough to change the patches, until the RMS, the last three iterations and the components settle.
"""

from __future__ import annotations

import copy
import functools
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import gtsam
import numpy as np
from numpy.typing import NDArray

from graphcal import heap
from graphcal.config import PatchConfig, ProjectConfig
from graphcal.covariance import CliqueCovariance, fill_reducing_ordering, information_diagonal
from graphcal.errors import ConfigError, SolverError
from graphcal.factors import (
    FactorKeys,
    PairFactorData,
    PairSums,
    make_block_factor,
    make_custom_factor,
    pair_sums,
    robust_weights,
)
from graphcal.matching import Correspondences, match_patches
from graphcal.model import Estimate, RunGeometry, georeference_run
from graphcal.patches import Patches, extract_patches
from graphcal.result import PRIOR_COMPONENTS
from graphcal.rotations import rpy_to_matrix
from graphcal.tiles import TileEngine

if TYPE_CHECKING:
    from graphcal.incremental import FrozenRuns
    from graphcal.spinning.relative import RelativeMotions

Array = NDArray[np.float64]


@dataclass
class ScannerSetup:
    """One scanner in the adjustment: its nominal mounting and what is estimated."""

    name: str
    boresight_rpy: Array  # (3,) radians, the starting (nominal) value
    lever_arm: Array  # (3,) metres
    estimate_boresight: bool = True
    estimate_lever_arm: bool = False
    # The clock offset as a variable: its change from the offset the runs' geometry was built
    # at, which needs their navigation rates (graphcal.model.RunGeometry v_nav, w_nav).
    estimate_time_offset: bool = False
    time_offset_prior_sigma_s: float = 0.01


@dataclass
class NodePrior:
    """Navigation accuracy at one node group's nodes.

    covariance : (K, 6, 6) of [theta, d] at each node.
    whitening : (K, 6, 6) W with W cov W^T = I whose rows are the channels roll, pitch, heading,
        east, north, up (each channel's prior is scaled by its own variance component). Without
        it, the inverse Cholesky factor of the covariance.
    """

    covariance: Array
    whitening: Array | None = None
    # (K, 6, 6) row k: node k-1's whitening in node k's channels, for the chain's increments
    # (None: whitening[k - 1]). The position channels turn with the vehicle; a world-fixed
    # position error must not look like a jump to the chain where the vehicle turns.
    whitening_previous: Array | None = None

    def __post_init__(self) -> None:
        if self.whitening is None:
            self.whitening = np.linalg.inv(np.linalg.cholesky(self.covariance))


@dataclass
class Problem:
    """Everything the adjustment needs; built by graphcal.pipeline from a project."""

    runs: list[RunGeometry]
    scanners: list[ScannerSetup]
    node_priors: list[NodePrior]  # per node group
    config: ProjectConfig
    estimate_trajectory: bool = True
    run_pairs: NDArray[np.bool_] | None = None  # (R, R) which runs may be matched
    initial: Estimate | None = None  # start (and held) values; default nominal and zero
    frozen: FrozenRuns | None = None  # stored runs of an earlier adjustment (runs added to it)
    stored_paths: dict[int, str] | None = None  # the files of those runs, by run index
    # a spinning lidar's odometry between consecutive nodes of group 0 (relative-pose factors)
    motions: RelativeMotions | None = None
    start: Estimate | None = None  # where the solve starts, when not at initial (finer nodes)
    notes: list[str] = field(default_factory=list)  # how it was built, for the warnings
    # (G,) per node group the group just before it in time on the same navigation (-1: none),
    # whose last node its prior chain continues from ([solver] chain_runs); None: no links
    preceding_group: NDArray[np.int64] | None = None

    @property
    def node_times(self) -> list[Array]:
        """Node times of each group (the runs of a group share them)."""
        groups: dict[int, Array] = {}
        for run in self.runs:
            groups.setdefault(run.group, run.node_times)
        return [groups[g] for g in range(len(groups))]


# Seconds of trajectory per window of a block factor: the correspondences whose first and last
# nodes share windows form one factor (graphcal.factors.make_block_factor), at least two nodes a
# window. A window of a fixed number of nodes makes four times the factors at nodes 0.25 s apart,
# and each factor's linearisation copies every value of the graph for its Python call (gtsam's
# CustomFactor): on a drive of 889 nodes 2,855 factors spent 31 % of iSAM2's update copying
# Values, and its solves took 76 s (23 s with windows of 2 s). At 1 s nodes larger windows slow
# the variance components' cliques more than they speed the solve.
BLOCK_SECONDS = 2.0
# Most nodes a window holds where the nodes are closer together than usual (0.1 s apart where
# GNSS is weak): there a window of BLOCK_SECONDS would join 20 nodes into one factor, and one of
# two nodes would make ten times the factors.
BLOCK_MAX_NODES = 8

# The shortest correlation time the evidence may choose, in node intervals.
MIN_TAU_NODE_INTERVALS = 2.5
# Foerstner steps for each candidate correlation time (from the components converged under the
# current one; the chosen one then iterates to convergence). One step takes a component most of
# the way (an iteration's steps shrink about 0.4x each) and the evidence is flat at its maximum.
SELECTION_VCE_STEPS = 1
# A variance-component iteration on one linearisation has settled when no log component moves by
# more than this fraction of [solver] variance_tolerance in a step (the stage's own test).
VCE_STEP_SHARE = 1 / 3
# The block factors' robust weights are made again at each solution of an association until the
# points move less than this (a bound over 30 m of range), at most IRLS_PASSES times more (a pass
# is one Gauss-Newton step).
IRLS_TOLERANCE_M = 1e-3
IRLS_PASSES = 4

# Variance components of the navigation prior: the whitened channels roll, pitch, heading,
# along-track, cross-track, up map to five components per node group. Along- and cross-track
# are apart because the patches see them so differently (facades and ground fix cross-track and
# height; along-track only the few surfaces across the street do), and so are their errors'
# correlation times as the evidence chooses them.
_CHANNEL_COMPONENT = np.array([0, 0, 1, 2, 3, 4])


@dataclass
class IterationRecord:
    iteration: int
    rms_m: float
    n_correspondences: int
    sigma0: float
    boresight_rpy: Array
    runtime_s: float
    solve_s: float = 0.0  # the solver alone: graph update and relinearisation
    stage: str = "joint"  # "boresight" (trajectory held), "joint" or "strip"
    robust_std_m: float = 0.0  # 1.4826 MAD of the residuals after the solve
    gate_m: float = 0.0  # largest |residual| admitted into this iteration's association
    n_outliers: int = 0  # correspondences beyond the gate after the solve
    observation_variance: float = 1.0  # variance component of the observations
    prior_variance: Array | None = None  # (G, 5) components of the navigation prior
    split_s: dict[str, float] = field(default_factory=dict)  # seconds per part (ITERATION_PARTS)


# The parts of an outer iteration, each timed on its own (IterationRecord.split_s).
ITERATION_PARTS = ("association", "factors", "solve", "variance_components",
                   "correlation_time")


@dataclass
class Solution:
    estimate: Estimate
    boresight_cov: list[Array]  # (3, 3) per scanner, rad^2
    boresight_cond_sigma: list[Array]  # (3,) sigma if every other unknown were known, rad
    lever_cov: list[Array | None]
    node_sigma: list[Array]  # (K, 6) per node group: sqrt of node_cov's diagonal
    residuals_before: Array
    residuals_after: Array
    residuals_final_at_start: Array  # the last correspondences at the starting values
    correspondences: Correspondences
    patches: list[Patches]
    variance_factor: float  # s^2 applied to the a-priori observation sigmas
    sigma0: float  # a-posteriori std of unit weight of the last solve
    observation_sigma: Array  # (M,) final observation sigmas, m
    history: list[IterationRecord] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    iterations: int = 0
    graph: gtsam.NonlinearFactorGraph | None = None  # priors + the last correspondences
    initial_values: gtsam.Values | None = None  # where the adjustment started
    prior_variance: Array | None = None  # (G, 5) final components of the navigation prior
    correlation_time_s: Array | None = None  # (5,) the prior chain's, per component
    predicted_std_m: float = 0.0  # residual std the patch noise alone predicts
    residual_std_m: float = 0.0  # RMS of the final residuals within the gate (the inliers)
    inliers: NDArray[np.bool_] | None = None  # (M,) final correspondences within the gate
    converged: bool = True
    warnings: list[str] = field(default_factory=list)
    associated_at: Estimate | None = None  # the estimate the patches and pairs were made under
    # per scanner whose clock offset is a variable (else None): its variance (s^2), its sigma
    # were every other unknown known (s), and its covariance with the lever arm (3,) (s m)
    time_offset_var: list[float | None] = field(default_factory=list)
    time_offset_cond_sigma: list[float | None] = field(default_factory=list)
    time_offset_lever_cov: list[Array | None] = field(default_factory=list)
    # with the trajectory held: what the navigation's own errors put into each scanner's
    # boresight, (3, 3) rad^2, beside the data's boresight_cov (None: the trajectory was free)
    held_navigation_cov: list[Array] | None = None
    sums: PairSums | None = None  # the correspondences' sums (the drop-outs linearise them)
    # (K, 6, 6) per node group: the covariance of each node's [theta, d] (local ENU); zeros
    # with the trajectory held
    node_cov: list[Array] = field(default_factory=list)


def node_key(offset: int) -> int:
    return gtsam.symbol("n", offset)


def rpy_key(s: int) -> int:
    return gtsam.symbol("b", s)


def lever_key(s: int) -> int:
    return gtsam.symbol("l", s)


def offset_key(s: int) -> int:
    return gtsam.symbol("t", s)


def robust_std(x: Array) -> float:
    """1.4826 x the median absolute value: the std of the bulk, blind to a tail of mismatches."""
    return float(1.4826 * np.median(np.abs(x))) if len(x) else 0.0


@dataclass
class ChainLink:
    """Where a node group's prior chain continues from: the last node of the group before it
    on the same navigation (global index), its time, and its whitening in the first node's
    channels (6, 6): a world-fixed position error stays one error across the turn between.
    The attitude's rows start afresh (an absolute prior): whether an attitude error keeps its
    world axis through a U-turn (an INS's tilt) or its body axis (an error of the angles) is
    the navigation's own, and the boresight would follow the wrong guess."""

    node: int
    time: float
    whitening: Array


@dataclass
class PriorRows:
    """The navigation prior of one node group as unit-variance linear rows (before the components).

    Every row is ``coef . [v_k0, v_k1]`` for two nodes (k0 == k1 for the first node's absolute
    prior): the exact first-order Gauss-Markov chain e_0 ~ N(0, I), (e_{k+1} - rho_k e_k) /
    sqrt(1 - rho_k^2) ~ N(0, I) of the whitened channels e_k = W_k v_k. ``component`` says which
    variance component scales the row.
    """

    nodes: NDArray[np.int64]  # (L, 2) global node index of the two nodes of each row
    coef: Array  # (L, 12) coefficients of [v_k0, v_k1]
    component: NDArray[np.int64]  # (L,) 0..4, PRIOR_COMPONENTS

    @staticmethod
    def chain(first_node: int, times: Array, whitening: Array, tau: float | Array,
              previous: Array | None = None, before: ChainLink | None = None) -> PriorRows:
        """``tau``: one correlation time, or one per component (PRIOR_COMPONENTS), s.
        ``previous`` (K, 6, 6): row k is node k-1's whitening in node k's channels (see
        :class:`NodePrior`); without it, node k-1's own. ``before``: the node the first node's
        row continues the chain from (the last node of the run before, on the same
        navigation); without it, the first node's row is its absolute prior."""
        K = len(times)
        tau_channel = np.broadcast_to(np.asarray(tau, float), (len(PRIOR_COMPONENTS),))[_CHANNEL_COMPONENT]
        t_prev = np.r_[times[0] if before is None else before.time, times[:-1]]
        rho = np.exp(-(times - t_prev)[:, None] / tau_channel)  # (K, 6) per channel
        if before is None:
            rho[0] = 0.0  # the first node: absolute prior (its pair is itself)
        else:  # the attitude's errors start afresh: only the position's run on (ChainLink)
            rho[0, :3] = 0.0
        scale = 1.0 / np.sqrt(np.maximum(1.0 - rho**2, 1e-12))
        coef = np.zeros((K, 6, 12))
        coef[0, :, 6:] = scale[0][:, None] * whitening[0]
        if before is not None:
            coef[0, :, :6] = -(rho[0] * scale[0])[:, None] * before.whitening
        prior = whitening[:-1] if previous is None else previous[1:]
        coef[1:, :, :6] = -(rho[1:] * scale[1:])[:, :, None] * prior
        coef[1:, :, 6:] = scale[1:, :, None] * whitening[1:]
        k = np.arange(K) + first_node
        nodes = np.stack([np.r_[k[0] if before is None else before.node, k[:-1]], k], -1)
        return PriorRows(np.repeat(nodes, 6, axis=0), coef.reshape(K * 6, 12),
                         np.tile(_CHANNEL_COMPONENT, K))

    def columns(self) -> NDArray[np.int64]:
        """(L, 12) columns of each coefficient in the ordering (nodes first, 6 each)."""
        return (6 * self.nodes[:, :, None] + np.arange(6)).reshape(-1, 12)

    def log_det_information(self, variance: Array) -> float:
        """log det of the chain's information A^T A with the components ``variance`` (5,).

        The rows are square and block lower-bidiagonal over the nodes (each node's block of
        its own rows is the coefficient of that node), so det A is the product of those blocks.
        """
        own = self.coef.reshape(-1, 6, 12)[:, :, 6:]
        _, log_abs = np.linalg.slogdet(own)
        return float(2.0 * np.sum(log_abs) - np.sum(np.log(variance[self.component])))


# Shots the association's threads may hold at once: each run in flight holds its points and
# their patch temporaries (about 100 B a shot), so runs of more than half of this go one at a
# time instead of doubling the largest transient of a drive of long runs.
SHOTS_IN_FLIGHT = 20_000_000


def run_patches(runs: list[RunGeometry], est: Estimate, cfg: PatchConfig) -> list[Patches]:
    """The patches of every run under ``est``, runs side by side on the machine's cores (as
    many as SHOTS_IN_FLIGHT allows for the longest run).

    numpy releases the interpreter lock in the georeferencing's and the patches' array work:
    on the demo's six runs 0.47 s one after the other, 0.24 s two at a time on 2 cores.
    """
    def one(i: int) -> Patches:
        return extract_patches(georeference_run(runs[i], est), runs[i].t, cfg, i)

    longest = max((len(r) for r in runs), default=1)
    workers = min(len(runs), _cores(), max(SHOTS_IN_FLIGHT // max(longest, 1), 1))
    if workers <= 1:
        return [one(i) for i in range(len(runs))]
    _one_malloc_arena()
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(one, range(len(runs))))


def _cores() -> int:
    """The cores this process may run on (all of the machine's where that cannot be asked)."""
    if hasattr(os, "sched_getaffinity"):  # Linux
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


@functools.cache
def _one_malloc_arena() -> None:
    """Let threads share the main thread's malloc arena (glibc), unless MALLOC_ARENA_MAX says
    otherwise. An arena of each association thread's own keeps what it freed: the demo's
    calibrate peaked at 0.61 GB with them, 0.55 GB sharing one, in the same wall time (numpy's
    allocations are few and large: the threads hardly wait for each other's)."""
    if "MALLOC_ARENA_MAX" not in os.environ:
        heap.mallopt(heap.M_ARENA_MAX, 1)


class Adjustment:
    """Builds and solves the graph; one instance per calibration or strip adjustment.

    The solve runs in stages: in joint mode the boresight first with the trajectory held (the
    seed's method, whose basin is wide), then boresight and trajectory together from there with
    the association redone from scratch, so the trajectory never absorbs a boresight the data
    have not yet settled. Each stage iterates association and solution with a residual gate
    and damped variance components until both settle.
    """

    def __init__(self, problem: Problem, progress: Callable[[str, float], None] | None = None,
                 on_iteration: Callable[[IterationRecord, Correspondences, list[Patches]], None]
                 | None = None, tiles: TileEngine | None = None) -> None:
        self.p = problem
        self.tiles = tiles  # the association on tiles (graphcal.tiles), or in this process
        self.cfg = problem.config
        self.progress = progress or (lambda msg, frac: None)
        self.on_iteration = on_iteration
        self.node_times = problem.node_times
        self.node_offset = np.cumsum([0] + [len(t) for t in self.node_times])
        self.run_node_offset = self.node_offset[[r.group for r in problem.runs]]
        steps = np.concatenate([np.diff(t) for t in self.node_times]) if self.node_times else []
        # Nodes per window of a block factor (BLOCK_SECONDS at the nodes' usual spacing: the
        # longest step, as the steps are shorter where GNSS is weak).
        self.node_step = float(np.max(steps)) if len(steps) else 1.0
        self.block_nodes = max(2, round(BLOCK_SECONDS / self.node_step) if len(steps) else 2)
        # Whether the trajectory is a variable in the current stage (held in the first stage of
        # a joint solve).
        self.trajectory_free = problem.estimate_trajectory
        # Correlation time of each prior component (PRIOR_COMPONENTS), s.
        self.tau = np.full(len(PRIOR_COMPONENTS), float(self.cfg.solver.correlation_time_s))
        self.timings: dict[str, float] = {"patches": 0.0, "matching": 0.0, "factors": 0.0,
                                          "solve": 0.0, "covariance": 0.0,
                                          "correlation_time": 0.0, "jackknife": 0.0}
        for s, sc in enumerate(problem.scanners):
            if not sc.estimate_time_offset:
                continue
            if any(r.scanner == s and r.v_nav is None for r in problem.runs):
                raise SolverError(f"{sc.name}: the clock offset is a variable, but a run of it "
                                  "carries no navigation rates (RunGeometry rates)")
            if self.cfg.solver.factor_core == "custom" or tiles is not None \
                    or problem.frozen is not None:
                raise ConfigError(f"{sc.name}: the clock offset as a variable needs the block "
                                  "factors in one process: [solver] factor_core = \"blocks\", "
                                  "[tiles] enabled = false, no runs added to a stored "
                                  "adjustment")

    # ----------------------------------------------------------------------------- variables
    def initial_estimate(self) -> Estimate:
        if self.p.initial is not None:
            return self.p.initial.copy()
        return Estimate(
            np.array([s.boresight_rpy for s in self.p.scanners], np.float64),
            np.array([s.lever_arm for s in self.p.scanners], np.float64),
            [np.zeros((len(t), 6)) for t in self.node_times],
        )

    def values_of(self, est: Estimate) -> gtsam.Values:
        v = gtsam.Values()
        if self.trajectory_free:
            for i, nodes in enumerate(est.nodes):
                for k, value in enumerate(nodes):
                    v.insert(node_key(self.node_offset[i] + k), value)
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                v.insert(rpy_key(s), est.boresight_rpy[s])
            if sc.estimate_lever_arm:
                v.insert(lever_key(s), est.lever_arm[s])
            if sc.estimate_time_offset:
                v.insert(offset_key(s), est.time_offset[s:s + 1].copy())
        return v

    def estimate_of(self, values: gtsam.Values, previous: Estimate) -> Estimate:
        est = previous.copy()
        if self.trajectory_free:
            for i, nodes in enumerate(est.nodes):
                for k in range(len(nodes)):
                    nodes[k] = values.atVector(node_key(self.node_offset[i] + k))
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                est.boresight_rpy[s] = values.atVector(rpy_key(s))
            if sc.estimate_lever_arm:
                est.lever_arm[s] = values.atVector(lever_key(s))
            if sc.estimate_time_offset:
                est.time_offset[s] = values.atVector(offset_key(s))[0]
        return est

    def ordering(self) -> tuple[gtsam.Ordering, list[tuple[str, int, int, int]]]:
        """A fixed ordering of all variables and (kind, index, column, dim) blocks."""
        order = gtsam.Ordering()
        blocks: list[tuple[str, int, int, int]] = []
        col = 0
        if self.trajectory_free:
            for g in range(int(self.node_offset[-1])):
                order.push_back(node_key(g))
                blocks.append(("node", g, col, 6))
                col += 6
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                order.push_back(rpy_key(s))
                blocks.append(("rpy", s, col, 3))
                col += 3
            if sc.estimate_lever_arm:
                order.push_back(lever_key(s))
                blocks.append(("lever", s, col, 3))
                col += 3
            if sc.estimate_time_offset:
                order.push_back(offset_key(s))
                blocks.append(("offset", s, col, 1))
                col += 1
        return order, blocks

    # ------------------------------------------------------------------------------- priors
    def prior_rows(self, linked: bool | None = None) -> list[PriorRows]:
        """The navigation prior of every node group, unit-variance rows (see PriorRows);
        ``linked``: each run's chain continued from the run before it (None: [solver]
        chain_runs)."""
        return self._rows_for(self.tau, linked)

    def _rows_for(self, tau: Array, linked: bool | None = None) -> list[PriorRows]:
        return [PriorRows.chain(int(self.node_offset[g]), times, prior.whitening, tau,
                                prior.whitening_previous, self._link(g, linked))
                for g, (times, prior) in enumerate(zip(self.node_times, self.p.node_priors))]

    def _link(self, g: int, linked: bool | None = None) -> ChainLink | None:
        """Group g's chain continued from the group before it in time ([solver] chain_runs):
        one navigation solution's errors run on through the turn between two runs."""
        before = self.p.preceding_group
        if linked is None:
            linked = self.cfg.solver.chain_runs
        if before is None or before[g] < 0 or not linked:
            return None
        h = int(before[g])
        W_last, W_first = self.p.node_priors[h].whitening[-1], self.p.node_priors[g].whitening[0]
        # W = [R^T / sigma_att (rows), Q / sigma_enu (columns)] with unit R^T rows and Q
        # columns: the last node's sigmas, the first node's axes
        att = np.linalg.norm(W_first[:3, :3], axis=1) / np.linalg.norm(W_last[:3, :3], axis=1)
        pos = np.linalg.norm(W_first[3:, 3:], axis=0) / np.linalg.norm(W_last[3:, 3:], axis=0)
        W = np.zeros((6, 6))
        W[:3, :3] = W_first[:3, :3] / att[:, None]
        W[3:, 3:] = W_first[3:, 3:] / pos[None, :]
        return ChainLink(int(self.node_offset[h]) + len(self.node_times[h]) - 1,
                         float(self.node_times[h][-1]), W)

    def prior_factors(self, prior_variance: Array | None = None, chain: bool = True,
                      at: Estimate | None = None, linked: bool | None = None
                      ) -> gtsam.NonlinearFactorGraph:
        """Navigation priors (scaled per group and component), the weak mounting priors and,
        with ``at``, the lidar odometry's relative-pose factors made at that estimate's
        mounting (:meth:`motion_factors`). ``chain=False``: all but the navigation prior (the
        factors whose weights the variance components do not change). ``linked``: see
        :meth:`prior_rows`."""
        graph = gtsam.NonlinearFactorGraph()
        solver = self.cfg.solver
        if self.trajectory_free and chain:
            G = len(self.node_times)
            comps = np.ones((G, len(PRIOR_COMPONENTS))) if prior_variance is None else prior_variance
            for g, rows in enumerate(self.prior_rows(linked)):
                self._chain_factors(graph, rows, np.sqrt(comps[g][rows.component]))
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                graph.add(gtsam.PriorFactorVector(
                    rpy_key(s), sc.boresight_rpy,
                    gtsam.noiseModel.Isotropic.Sigma(3, np.radians(solver.boresight_prior_sigma_deg))))
            if sc.estimate_lever_arm:
                graph.add(gtsam.PriorFactorVector(
                    lever_key(s), sc.lever_arm,
                    gtsam.noiseModel.Isotropic.Sigma(3, solver.lever_arm_prior_sigma_m)))
            if sc.estimate_time_offset:  # weak, around the offset the geometry was built at
                graph.add(gtsam.PriorFactorVector(
                    offset_key(s), np.zeros(1),
                    gtsam.noiseModel.Isotropic.Sigma(1, sc.time_offset_prior_sigma_s)))
        if at is not None:
            for lin in self.motion_factors(at):
                zero = gtsam.Values()
                for key in lin.keys():
                    zero.insert(key, np.zeros(6))
                graph.add(gtsam.LinearContainerFactor(lin, zero))
        return graph

    def motion_factors(self, est: Estimate) -> list[gtsam.JacobianFactor]:
        """The lidar odometry over each node step as a linear 6-row factor on its two nodes,
        with the mounting held at ``est`` (graphcal.spinning.relative); none while the
        trajectory is held or without odometry."""
        m = self.p.motions
        if m is None or not len(m) or not self.trajectory_free:
            return []
        from graphcal.spinning.relative import motion_residual_rows  # numpy only, not kiss-icp

        s = self.p.runs[0].scanner
        R_bl = rpy_to_matrix(*est.boresight_rpy[s]) @ m.C
        r0, J = motion_residual_rows(m, R_bl, est.lever_arm[s])
        sigma = m.step_sigma
        A = J / sigma[:, :, None]
        b = -r0 / sigma
        unit = gtsam.noiseModel.Unit.Create(6)
        first = int(self.node_offset[0])
        return [gtsam.JacobianFactor(node_key(first + int(k)), A[i, :, :6],
                                     node_key(first + int(k) + 1), A[i, :, 6:], b[i], unit)
                for i, k in enumerate(m.step)]

    @staticmethod
    def _chain_factors(graph: gtsam.NonlinearFactorGraph, rows: PriorRows, sigma: Array) -> None:
        """One 6-row linear factor per node of the chain (the first: its absolute prior).

        The rows are linear in the node values, so each is a gtsam.JacobianFactor held at the
        zero point (LinearContainerFactor): exact at any values, no Python call when linearised.
        """
        for k, lin in enumerate(Adjustment._chain_linear(rows, sigma)):
            n0, n1 = rows.nodes[6 * k]
            zero = gtsam.Values()
            for n in {int(n0), int(n1)}:
                zero.insert(node_key(n), np.zeros(6))
            graph.add(gtsam.LinearContainerFactor(lin, zero))

    @staticmethod
    def _chain_linear(rows: PriorRows, sigma: Array, x: Array | None = None
                      ) -> list[gtsam.JacobianFactor]:
        """The chain rows as one gtsam.JacobianFactor per node, linearised at ``x`` (zero)."""
        L = len(rows.nodes)
        coef = rows.coef / sigma[:, None]
        b = np.zeros(L) if x is None else -np.einsum("lc,lc->l", coef, x[rows.columns()])
        unit = gtsam.noiseModel.Unit.Create(6)
        out = []
        for k in range(L // 6):
            sl = slice(6 * k, 6 * k + 6)
            n0, n1 = rows.nodes[6 * k]
            if n0 == n1:
                out.append(gtsam.JacobianFactor(node_key(int(n1)), coef[sl, 6:], b[sl], unit))
            else:
                out.append(gtsam.JacobianFactor(node_key(int(n0)), coef[sl, :6],
                                                node_key(int(n1)), coef[sl, 6:], b[sl], unit))
        return out

    # ------------------------------------------------------------------------- observations
    def associate(self, est: Estimate, gate_m: float | None = None,
                  prior_variance: Array | None = None) -> tuple[list[Patches], Correspondences]:
        """Patches of every run under ``est`` and their correspondences.

        A pair's distance along the normal (its residual at ``est``) must be within the
        matching window, and within ``gate_m`` when given: once the adjustment has converged
        near the data, a pair far beyond the residuals' spread is a mismatch (neighbouring
        facades a few decimetres apart). With ``prior_variance`` (the first association of a
        stage that frees the trajectory) each pair may also be as far apart as the navigation
        errors of its two runs allow at its times (``nav_gate_k`` sigma): decimetres where GNSS
        was weak, a few centimetres elsewhere.
        """
        t0 = time.perf_counter()
        allowed = self.p.run_pairs
        if not self.trajectory_free:  # a pair of two runs whose mounting is held has no unknown
            free = np.array([self.p.scanners[r.scanner].estimate_boresight
                             or self.p.scanners[r.scanner].estimate_lever_arm for r in self.p.runs])
            pairs = free[:, None] | free[None, :]
            allowed = pairs if allowed is None else allowed & pairs
        if self.p.frozen is not None:  # runs added to a stored adjustment (graphcal.incremental)
            patches, corr = self.p.frozen.associate(self.p, est, self.cfg, allowed)
            t1 = time.perf_counter()
        elif self.tiles is not None:  # patches and pairs per tile, on Dask (matching included)
            self.tiles.ensure(self.p.runs, est, self.cfg.patches.cell_size_m)
            patches, corr = self.tiles.associate(est, self.cfg.patches, self.cfg.matching,
                                                 allowed)
            t1 = time.perf_counter()
        else:
            patches = run_patches(self.p.runs, est, self.cfg.patches)
            t1 = time.perf_counter()
            corr = match_patches(patches, self.cfg.matching, allowed=allowed, thin=False)
        if gate_m is not None:
            limit = np.full(len(corr), gate_m)
            if prior_variance is not None:
                limit = np.maximum(limit, self.cfg.solver.nav_gate_k
                                   * self.navigation_spread(patches, corr, prior_variance))
            corr = corr.subset(np.abs(corr.residual) <= limit)
        most = self.cfg.matching.max_correspondences
        if not self.trajectory_free and self.stages()[-1] != "boresight":
            most = min(most, self.cfg.solver.first_stage_correspondences)
        corr = corr.thinned(most)
        self.timings["patches"] += t1 - t0
        self.timings["matching"] += time.perf_counter() - t1
        return patches, corr

    def navigation_spread(self, patches: list[Patches], corr: Correspondences,
                          prior_variance: Array) -> Array:
        """(M,) std of each pair's residual from the navigation prior's position sigmas alone."""
        var = np.zeros(len(corr))
        n = corr.normal
        for run_col, patch_col in ((corr.run_a, corr.patch_a), (corr.run_b, corr.patch_b)):
            for r in np.unique(run_col):
                sel = run_col == r
                run = self.p.runs[r]
                pt = patches[r]
                t = 0.5 * (pt.t_min + pt.t_max)[patch_col[sel]]
                k = np.clip(np.searchsorted(run.node_times, t), 0, len(run.node_times) - 1)
                cov = self.p.node_priors[run.group].covariance[k, 3:, 3:]  # ENU, m^2
                scale = prior_variance[run.group][[2, 2, 3]]
                var[sel] += np.einsum("mi,mij,mj->m", n[sel] * scale, cov, n[sel])
        return np.sqrt(var)

    def pair_sums(self, patches: list[Patches], corr: Correspondences,
                  reference: bool | None = None) -> PairSums:
        """Gather the points of every patch in a correspondence (once each) and form the sums;
        ``reference`` (by default: with ``[solver] factor_core = "custom"``) keeps what the
        per-correspondence factors are made from (:meth:`PairSums.factor`)."""
        M = len(corr)
        ids = np.concatenate([corr.run_a, corr.run_b]).astype(np.int64) << 32 \
            | np.concatenate([corr.patch_a, corr.patch_b]).astype(np.int64)
        uniq, inverse = np.unique(ids, return_inverse=True)
        inverse = inverse.ravel()
        patch_run, patch_row = uniq >> 32, uniq & 0xFFFFFFFF
        index, count = [], []
        for r in np.unique(patch_run):
            rows = patch_row[patch_run == r]
            mask = patches[r].sample_mask[rows]
            index.append(patches[r].sample[rows][mask])
            count.append(mask.sum(axis=1))
        if reference is None:
            reference = self.cfg.solver.factor_core == "custom"
        return pair_sums(self.p.runs, self.run_node_offset, patch_run, np.concatenate(count),
                         np.concatenate(index), inverse[:M], inverse[M:], corr.normal,
                         reference=reference)

    def sums_in_block_order(self, patches: list[Patches], corr: Correspondences
                            ) -> tuple[PairSums, Correspondences]:
        """The sums of ``corr`` and ``corr`` itself, both in the order of the block factors.

        A block of :meth:`observation_blocks` is then a run of rows, and its factor holds views
        of these sums instead of a copy of its rows: one copy of the sums for every graph made
        from them (the solve, the one without the mismatches, the variance components').
        """
        sums = self.pair_sums(patches, corr)
        order = np.lexsort(block_keys(sums.nodes, sums.scanners, self.block_windows()).T[::-1])
        if np.array_equal(order, np.arange(len(order))):
            return sums, corr
        return sums.subset(order), corr.subset(order)

    def block_windows(self) -> NDArray[np.int64]:
        """The window of every node (global index) that its block factors are grouped by.

        A window spans ``block_nodes`` node steps of the usual spacing and holds at most
        ``max(block_nodes, BLOCK_MAX_NODES)`` nodes; windows never join two node groups.
        """
        span = self.block_nodes * self.node_step
        cap = max(self.block_nodes, BLOCK_MAX_NODES)
        out, base = [], 0
        for t in self.node_times:
            by_time = np.floor((t - t[0]) / span + 1e-6).astype(np.int64)
            first = np.searchsorted(by_time, by_time, side="left")  # of each node's window
            chunk = (np.arange(len(t)) - first) // cap
            _, window = np.unique(by_time * (len(t) + 1) + chunk, return_inverse=True)
            out.append(window.ravel() + base)
            base += int(window.max()) + 1 if len(t) else 0
        return np.concatenate(out) if out else np.zeros(0, np.int64)

    def factor_keys(self, data: PairFactorData, est: Estimate) -> FactorKeys:
        if self.trajectory_free:
            node_keys, node_values = [node_key(int(g)) for g in data.nodes], None
        else:
            node_keys, node_values = None, np.concatenate(est.nodes)[data.nodes]
        sc = self.p.scanners
        scanners = [int(s) for s in data.scanners]
        return FactorKeys(
            node_keys=node_keys, node_values=node_values,
            rpy_keys=[rpy_key(s) if sc[s].estimate_boresight else None for s in scanners],
            rpy_values=est.boresight_rpy[scanners].copy(),
            lever_keys=[lever_key(s) if sc[s].estimate_lever_arm else None for s in scanners],
            lever_values=est.lever_arm[scanners].copy(),
        )

    def patch_noise(self, patches: list[Patches], corr: Correspondences) -> Array:
        """(M,) std of each observation from the patch fits alone.

        The residual is a difference of two means of at most ``sample_points`` points each, so
        each patch contributes rms^2 / min(count, sample_points).
        """
        rms = np.concatenate([p.rms for p in patches])
        used = np.minimum(np.concatenate([p.count for p in patches]),
                          self.cfg.patches.sample_points)
        offset = np.cumsum([0] + [len(p) for p in patches])
        fit = np.zeros(len(corr))
        for run_col, patch_col in ((corr.run_a, corr.patch_a), (corr.run_b, corr.patch_b)):
            g = offset[run_col] + patch_col
            fit += rms[g] ** 2 / used[g]
        return np.sqrt(fit)

    def base_sigmas(self, patches: list[Patches], corr: Correspondences) -> Array:
        """A-priori sigma of each observation: patch-fit noise of both centroids and a floor."""
        return np.sqrt(self.patch_noise(patches, corr) ** 2
                       + self.cfg.solver.observation_sigma_floor_m ** 2)

    def noise(self, sigma: float) -> gtsam.noiseModel.Base:
        base = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
        kernel = self.cfg.solver.robust_kernel
        if kernel == "none":
            return base
        k = self.cfg.solver.robust_k
        m = (gtsam.noiseModel.mEstimator.Huber.Create(k) if kernel == "huber"
             else gtsam.noiseModel.mEstimator.Cauchy.Create(k))
        return gtsam.noiseModel.Robust.Create(m, base)

    def observation_factors(self, sums: PairSums, sigmas: Array, est: Estimate
                            ) -> list[gtsam.CustomFactor]:
        """One factor per correspondence, in the correspondences' order."""
        factors = []
        for c, sigma in enumerate(sigmas):
            data = sums.factor(c)
            keys = self.factor_keys(data, est)
            if not keys.ordered():
                raise SolverError("a correspondence without unknowns: nothing to estimate")
            factors.append(make_custom_factor(data, keys, self.noise(float(sigma))))
        return factors

    def _blocks(self, sums: PairSums, sigmas: Array, est: Estimate,
                mask: NDArray[np.bool_] | None, residuals: Array | None = None
                ) -> tuple[Array, list[tuple[NDArray[np.int64], Array, list[int]]]]:
        """How :meth:`observation_blocks` groups the correspondences ``mask``: the rows' sigmas
        with the robust weights at ``est`` folded in, and per block its rows (into ``sums``),
        its nodes (global indices) and its scanners. ``residuals``: at ``est``, if known."""
        index = np.arange(len(sums)) if mask is None else np.flatnonzero(mask)
        if len(index) == 0:
            return np.zeros(0), []
        row_sigma = self.row_sigmas(sums, sigmas, est, index, residuals)
        nodes, scanners = sums.nodes[index], sums.scanners[index]
        key = (block_keys(nodes, scanners, self.block_windows()) if self.trajectory_free
               else scanners)
        block_of = _row_groups(key)
        order = np.argsort(block_of, kind="stable")
        rows = index[order]
        bounds = np.r_[0, np.flatnonzero(np.diff(block_of[order])) + 1, len(order)]
        block_of = block_of[order]
        n_blocks = len(bounds) - 1
        block_nodes = _distinct_per_group(block_of, sums.nodes[rows], n_blocks)
        used = _distinct_per_group(block_of, sums.scanners[rows], n_blocks)
        blocks = list(zip(np.split(rows, bounds[1:-1]), block_nodes,
                          (u.tolist() for u in used), strict=True))
        return row_sigma, blocks

    def row_sigmas(self, sums: PairSums, sigmas: Array, est: Estimate,
                   index: NDArray[np.int64], residuals: Array | None = None) -> Array:
        """(M,) each correspondence's sigma with the robust kernel's weight at ``est`` folded
        in, infinite outside ``index`` (the rows the factors hold); ``residuals`` at ``est``,
        if known."""
        cfg = self.cfg.solver
        r = self.residuals(sums, est) if residuals is None else residuals
        u = r[index] / sigmas[index]
        row_sigma = np.full(len(sums), np.inf)
        row_sigma[index] = sigmas[index] / np.sqrt(robust_weights(u, cfg.robust_kernel,
                                                                  cfg.robust_k))
        return row_sigma

    def observation_blocks(self, sums: PairSums, sigmas: Array, est: Estimate,
                           mask: NDArray[np.bool_] | None = None) -> list[gtsam.CustomFactor]:
        """The correspondences (those where ``mask`` is set) as block factors.

        A block holds the correspondences whose first and last nodes fall in the same windows
        (:meth:`block_windows`) and that see the same scanners: one Python call per block
        and linearisation instead of one per correspondence, and only a few nodes more in a
        block than in its correspondences. The robust kernel becomes IRLS weights of the
        residuals at ``est`` (the linearisation point of the solve they enter), folded into
        the rows' sigmas: at ``est`` the linearised system is the kernel's.
        """
        row_sigma, blocks = self._blocks(sums, sigmas, est, mask)
        all_nodes = np.concatenate(est.nodes)
        sc = self.p.scanners
        factors = []
        for rows, block_nodes, used in blocks:
            global_nodes = sums.nodes[rows]
            picked = rows
            if rows[-1] - rows[0] + 1 == len(rows):  # a run of rows (sums in block order)
                picked = slice(int(rows[0]), int(rows[-1]) + 1)  # views, not copies
            sub = sums.subset(picked, np.where(global_nodes >= 0,
                                               np.searchsorted(block_nodes, global_nodes), -1))
            keys = FactorKeys(
                node_keys=[node_key(int(g)) for g in block_nodes] if self.trajectory_free
                else None,
                node_values=all_nodes[block_nodes],
                rpy_keys=[rpy_key(s) if s in used and sc[s].estimate_boresight else None
                          for s in range(len(sc))],
                rpy_values=est.boresight_rpy.copy(),
                lever_keys=[lever_key(s) if s in used and sc[s].estimate_lever_arm else None
                            for s in range(len(sc))],
                lever_values=est.lever_arm.copy(),
                offset_keys=[offset_key(s) if s in used and sc[s].estimate_time_offset else None
                             for s in range(len(sc))],
                offset_values=est.time_offset.copy(),
            )
            if not keys.ordered():
                raise SolverError("a correspondence without unknowns: nothing to estimate")
            factors.append(make_block_factor(sub, keys, row_sigma[rows]))
        return factors

    def linear_observation_blocks(self, sums: PairSums, sigmas: Array, est: Estimate,
                                  mask: NDArray[np.bool_] | None,
                                  evaluated: LinearResiduals | None = None
                                  ) -> Callable[[Estimate], list[gtsam.LinearContainerFactor]]:
        """The block factors of :meth:`observation_blocks` (weights at ``est``) as a function
        of the point they are linearised at: linear factors in the unknowns themselves, what
        gtsam's linearisation of the block factors gives there, every row formed at once.

        A block factor's linearisation is one Python call from gtsam, and each call copies
        every value of the graph (pybind11 hands the CustomFactor a copy of the Values): time
        in factors x variables. These factors make no call: each block is a gtsam.JacobianFactor
        of all its keys (built through a GaussianConditional, the one binding that takes any
        number of terms), held at the zero point (LinearContainerFactor), exact at any values
        as the navigation priors are.

        ``evaluated``: the sums' rows at ``est`` (their residuals and Jacobians), when the
        caller has them: the blocks at ``est`` of many masks (the drop-outs') then take them
        from there instead of evaluating the sums again for each.
        """
        row_sigma, blocks = self._blocks(sums, sigmas, est, mask,
                                         None if evaluated is None else evaluated.r0)
        if not blocks:
            return lambda at: []
        rows = np.concatenate([r for r, _, _ in blocks])
        sizes = np.array([len(r) for r, _, _ in blocks])
        starts = np.r_[0, np.cumsum(sizes)]
        n_keys = np.array([len(g) for _, g, _ in blocks])
        k_max = int(n_keys.max()) if self.trajectory_free else 0
        # each slot's place among its block's nodes
        slot_place = np.full(sums.nodes[rows].shape, -1)
        if self.trajectory_free:
            for i, (r, g, _) in enumerate(blocks):
                slot = sums.nodes[r]
                slot_place[starts[i]:starts[i + 1]] = np.where(slot >= 0,
                                                               np.searchsorted(g, slot), -1)
        w = 1.0 / row_sigma[rows]
        on = sums.scanners[rows]
        sc = self.p.scanners
        flag = {"rpy": "estimate_boresight", "lever": "estimate_lever_arm",
                "offset": "estimate_time_offset"}
        variables = [(s, kind) for s in range(len(sc)) for kind in flag
                     if getattr(sc[s], flag[kind])]
        keyed = [[node_key(int(n)) for n in g] if self.trajectory_free else []
                 for _, g, _ in blocks]
        unit = [gtsam.noiseModel.Unit.Create(int(n)) for n in sizes]
        # the zero point of every factor's keys, one Values that each factor takes its own from
        zero = gtsam.Values()
        for k in sorted({k for ks in keyed for k in ks}):
            zero.insert(k, np.zeros(6))
        for s, kind in variables:
            zero.insert(variable_key(kind, s), np.zeros(1 if kind == "offset" else 3))
        # where each row's node slots go among its block's nodes (a slot is one place of its
        # row: no repeats), and the node of each slot in use
        in_use = slot_place >= 0
        row_of_slot = np.nonzero(in_use)[0]
        place = row_of_slot * max(k_max, 1) + slot_place[in_use]
        node_of_slot = sums.nodes[rows][in_use]

        def at(x: Estimate) -> list[gtsam.LinearContainerFactor]:
            all_nodes = np.concatenate(x.nodes)
            if evaluated is not None and evaluated.holds(x):
                r, J_nodes, J_rpy, J_lever, J_offset = evaluated.rows
            else:
                r, J_nodes, J_rpy, J_lever, J_offset = sums.rows(
                    all_nodes, x.boresight_rpy, x.lever_arm, offset=x.time_offset)
            b = -r[rows] * w
            A_nodes = np.zeros((len(rows), max(k_max, 1), 6))
            if self.trajectory_free:
                J = J_nodes[rows][in_use]
                A_nodes.reshape(-1, 6)[place] = J
                A_nodes *= w[:, None, None]
                b += w * np.bincount(row_of_slot, np.einsum("iq,iq->i", J, all_nodes[node_of_slot]),
                                     len(rows))
            mounting = {}
            for s, kind in variables:
                Jm, value = {"rpy": (J_rpy, x.boresight_rpy[s]),
                             "lever": (J_lever, x.lever_arm[s]),
                             "offset": (None if J_offset is None else J_offset[..., None],
                                        x.time_offset[s:s + 1])}[kind]
                A = np.einsum("ns,nsq->nq", on == s, Jm[rows]) * w[:, None]
                b += A @ value
                mounting[s, kind] = A
            factors = []
            for i, (_, _, used) in enumerate(blocks):
                sl = slice(starts[i], starts[i + 1])
                terms = [(k, A_nodes[sl, j]) for j, k in enumerate(keyed[i])]
                terms += [(variable_key(kind, s), mounting[s, kind][sl])
                          for s, kind in variables if s in used]
                if not terms:
                    raise SolverError("a correspondence without unknowns: nothing to estimate")
                factors.append(gtsam.LinearContainerFactor(gtsam.JacobianFactor(
                    gtsam.GaussianConditional(terms, 1, b[sl], unit[i])), zero))
            return factors

        return at

    def observations(self, sums: PairSums, sigmas: Array, est: Estimate
                     ) -> Callable[[NDArray[np.bool_] | None], gtsam.NonlinearFactorGraph]:
        """The observation graph at ``est`` for a mask of the correspondences ([solver]
        factor_core: blocks, or the reference's one CustomFactor each, made once)."""
        if self.cfg.solver.factor_core == "custom":
            factors = self.observation_factors(sums, sigmas, est)
            return lambda mask: self._graph(factors, mask=mask)
        return lambda mask: self._graph(self.observation_blocks(sums, sigmas, est, mask))

    def linearised_observations(self, sums: PairSums, sigmas: Array, est: Estimate
                                ) -> Callable[[NDArray[np.bool_] | None],
                                              gtsam.NonlinearFactorGraph]:
        """The observation graph of :meth:`observations` for the uses that only linearise it
        at ``est`` (the covariance, the variance components, the drop-outs): the block
        factors' linearisation there formed in numpy (:meth:`linear_observation_blocks`, the
        same system to 1e-9) instead of one gtsam callback per block, each of which copies
        every value of the graph. The reference's factors as they are."""
        if self.cfg.solver.factor_core == "custom":
            return self.observations(sums, sigmas, est)
        return lambda mask: self._graph(
            self.linear_observation_blocks(sums, sigmas, est, mask)(est))

    def residuals(self, sums: PairSums, est: Estimate) -> Array:
        return sums.residuals(np.concatenate(est.nodes), est.boresight_rpy, est.lever_arm,
                              est.time_offset)

    # --------------------------------------------------------------------------- covariance
    def information(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                    order: gtsam.Ordering) -> Array:
        lin = graph.linearize(values)
        info, _ = lin.hessian(order)
        return info

    # -------------------------------------------------------------------------------- solve
    def stages(self) -> list[str]:
        """The stages of this solve: boresight (trajectory held), joint, strip."""
        estimates_mounting = any(s.estimate_boresight or s.estimate_lever_arm
                                 for s in self.p.scanners)
        if not self.p.estimate_trajectory:
            return ["boresight"]
        if not estimates_mounting:
            return ["strip"]
        if self.p.start is not None:  # started from a solution: the boresight is there already
            return ["joint"]
        return ["boresight", "joint"] if self.cfg.solver.coarse_to_fine else ["joint"]

    def solve(self) -> Solution:
        cfg = self.cfg.solver
        if not any(s.estimate_boresight or s.estimate_lever_arm for s in self.p.scanners) \
                and not self.p.estimate_trajectory:
            raise SolverError("nothing to estimate: every boresight is held and the trajectory too")
        start = time.perf_counter()
        state = _SolveState(est=self.p.start.copy() if self.p.start is not None
                            else self.initial_estimate(), obs_variance=1.0,
                            prior_variance=np.ones((len(self.node_times), len(PRIOR_COMPONENTS))))
        stages = self.stages()
        for stage in stages:
            self.trajectory_free = stage != "boresight"
            self._run_stage(stage, state, budget=cfg.max_iterations if stage == stages[-1]
                            else cfg.first_stage_iterations)
        self._polish(state, self.ordering()[0])
        self.timings["total"] = time.perf_counter() - start
        return self._solution(state)

    def _run_stage(self, stage: str, state: _SolveState, budget: int) -> None:
        """Associate, solve, re-estimate the variance components, until all of them settle."""
        cfg = self.cfg.solver
        order, _ = self.ordering()
        # The first association of a stage starts from scratch. When the stage frees the
        # trajectory, a pair may be as far apart as the navigation errors of its runs allow
        # (the spread the previous stage ended with is the navigation's, not the noise's); the
        # observations' weight starts again from the a-priori sigmas.
        gate = state.gate
        if self.trajectory_free:
            gate = cfg.outlier_gate_min_m if gate is not None else None
            state.obs_variance = 1.0
        prev_rms = np.inf
        prev_log_var: Array | None = None
        prev_rpy = state.est.boresight_rpy.copy()
        first_stage = stage != self.stages()[-1]
        stage_rms: list[float] = []  # the last stage stops only when its last three agree
        associated_at: Estimate | None = None
        state.converged = False
        for it in range(budget):
            t_it = time.perf_counter()
            before = dict(self.timings)
            n = len(state.history) + 1
            self.progress(f"iteration {n} ({stage}): patches and correspondences",
                          min(n / (cfg.max_iterations + cfg.first_stage_iterations), 1.0))
            # Re-associate only when the estimate has moved enough to change the patches: pairs
            # and normals made again at a state with a yaw error agree with it, and the
            # re-association alone walks along the flat yaw / lateral ridge.
            if associated_at is None or self._moved(associated_at, state.est) \
                    > cfg.reassociate_m:
                patches, corr = self.associate(
                    state.est, gate, state.prior_variance if self.trajectory_free and it == 0
                    else None)
                if len(corr) < 10:
                    raise SolverError(
                        f"only {len(corr)} patch correspondences between the runs: the runs do "
                        "not overlap on planar surfaces, or the thresholds in [patches]/"
                        "[matching] are too strict (try a larger cell_size_m or max_rms_m)")
                associated_at = state.est.copy()
                t0 = time.perf_counter()
                data, corr = self.sums_in_block_order(patches, corr)
                base = self.base_sigmas(patches, corr)
                self.timings["factors"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            sigmas = base * np.sqrt(state.obs_variance)
            if state.residuals_before is None:
                state.residuals_before = self.residuals(data, self.initial_estimate())
            # the block factors of the correspondences (the linear core solves with their
            # linearisation instead, formed at each pass: none are made for it)
            obs_at = (self.observations(data, sigmas, state.est) if not self._linear_core
                      else lambda mask: None)
            obs = obs_at(None)
            priors = self.prior_factors(state.prior_variance, at=state.est)
            self.timings["factors"] += time.perf_counter() - t0

            t0 = time.perf_counter()
            self.progress(f"iteration {n} ({stage}): solving {len(corr)} observations",
                          min((n + 0.5) / (cfg.max_iterations + cfg.first_stage_iterations), 1.0))
            start = state.est
            values, est, obs = self._robust_solve(data, sigmas, priors, start, order, obs)
            res = self.residuals(data, est)
            spread = robust_std(res)
            inliers = np.abs(res) <= max(cfg.outlier_gate_k * spread, cfg.outlier_gate_min_m)
            if it == 0 and not inliers.all():
                # The first association of a stage admits mismatches (its gate is wide): solve
                # once more without the pairs the first solution leaves far out.
                values, est, obs = self._robust_solve(data, sigmas, priors, start, order,
                                                      obs_at(inliers), inliers)
                res = self.residuals(data, est)
                spread = robust_std(res[inliers])
                inliers &= np.abs(res) <= max(cfg.outlier_gate_k * spread,
                                              cfg.outlier_gate_min_m)
            state.est = est
            solve_s = time.perf_counter() - t0
            self.timings["solve"] += solve_s

            t0 = time.perf_counter()
            # the kernel's weights at the solution (the reference's factors reweight themselves)
            vce_obs = (obs_at(inliers) if cfg.factor_core == "custom"
                       else self.linearised_observations(data, sigmas, state.est)(inliers))
            sigma0 = self._estimate_variances(data, sigmas, inliers, priors, vce_obs, values,
                                              order, state, start)
            # Settled: the observations' component and each prior component's median over the
            # runs (a single run's component has few degrees of freedom and wanders with the
            # re-association).
            log_var = np.log(np.r_[state.obs_variance,
                                   np.median(state.prior_variance, axis=0)])
            self.timings["covariance"] += time.perf_counter() - t0

            rms = float(np.sqrt(np.mean(res[inliers] ** 2)))
            record = IterationRecord(
                n, rms, len(corr), sigma0, state.est.boresight_rpy.copy(),
                time.perf_counter() - t_it, solve_s, stage=stage, robust_std_m=spread,
                gate_m=gate if gate is not None else self.cfg.matching.max_normal_distance_m,
                n_outliers=int((~inliers).sum()), observation_variance=state.obs_variance,
                prior_variance=state.prior_variance.copy() if self.trajectory_free else None,
                split_s=self._split_since(before))
            state.history.append(record)
            state.last = _Last(patches, corr, data, sigmas, res, inliers, priors, obs, values,
                               base, associated_at)
            if self.on_iteration is not None:
                self.on_iteration(record, corr, patches)
            if first_stage:
                # The first stage only has to bring the boresight near the optimum: the next
                # one re-associates from scratch and re-estimates the variance components.
                moved = float(np.max(np.abs(state.est.boresight_rpy - prev_rpy)))
                if moved < np.radians(cfg.first_stage_tolerance_deg) \
                        or abs(prev_rms - rms) < cfg.min_change_m:
                    state.converged = True
                    break
            else:
                settled = (prev_log_var is not None and not state.tau_changed and float(
                    np.max(np.abs(log_var - prev_log_var))) < cfg.variance_tolerance)
                stage_rms.append(rms)
                last3 = stage_rms[-3:]
                steady = len(last3) == 3 and max(last3) <= 1.05 * min(last3)
                if abs(prev_rms - rms) < cfg.min_change_m and steady \
                        and (settled or not cfg.estimate_variance):
                    state.converged = True
                    break
            prev_rms, prev_log_var = rms, log_var
            prev_rpy = state.est.boresight_rpy.copy()
            gate = state.gate = max(cfg.outlier_gate_k * spread, cfg.outlier_gate_min_m)
        if not state.converged and not first_stage:
            state.warnings.append(
                f"{stage} stage: not converged in {budget} iterations (RMS change or variance "
                "components still moving); raise [solver] max_iterations")

    def _split_since(self, before: dict[str, float]) -> dict[str, float]:
        """The seconds of each iteration part since ``before`` (a copy of the timings): the
        association is patches + matching; the variance components exclude the correlation
        time's choice, timed inside them."""
        d = {k: self.timings[k] - before.get(k, 0.0) for k in self.timings}
        return dict(zip(ITERATION_PARTS, (
            d["patches"] + d["matching"], d["factors"], d["solve"],
            d["covariance"] - d["correlation_time"], d["correlation_time"])))

    def _robust_solve(self, data: PairSums, sigmas: Array, priors: gtsam.NonlinearFactorGraph,
                      start: Estimate, order: gtsam.Ordering,
                      obs: gtsam.NonlinearFactorGraph | None,
                      mask: NDArray[np.bool_] | None = None
                      ) -> tuple[gtsam.Values, Estimate, gtsam.NonlinearFactorGraph | None]:
        """One association's solve from ``start``, with ``obs`` the correspondences (``mask``)
        weighted at ``start``; the solution and the correspondences' graph as the last pass
        weighed them (None for the linear core: it forms their linearisation at each pass).

        The reference's factors (``factor_core = "custom"``) carry the robust kernel and weigh
        themselves again at every linearisation. The block factors carry it as IRLS weights,
        fixed in a solve, so they are made again at each solution: each pass linearises and
        weighs them at the last solution and takes one Gauss-Newton step from there (one
        elimination; they are nearly linear), until a step moves less than IRLS_TOLERANCE_M
        (at most IRLS_PASSES more). With the start's weights alone, far from the data (the first
        joint association where GNSS was weak) the pairs that carry the correction weigh
        almost nothing: the solve moved the trajectory part of the way and the next gate took
        the rest of those pairs for mismatches (the bench outage kept 50 cm of its 72, the
        reference 16.6).
        """
        est = start
        for _ in range(IRLS_PASSES + 1):
            if self._linear_core:
                # the block factors linearised and weighted at the last solution: one
                # Gauss-Newton step (they are nearly linear) with the kernel's weights there
                values = self._optimise_linear(priors, self.linear_observation_blocks(
                    data, sigmas, est, mask), est, order, max_updates=0)
            else:
                values = self._optimise(self._graph(priors, obs), start, order)
            solved = self.estimate_of(values, est)
            moved, est = self._moved(est, solved), solved
            if self.cfg.solver.factor_core == "custom" or moved < IRLS_TOLERANCE_M:
                break
            if not self._linear_core:
                obs = self.observations(data, sigmas, est)(mask)
        return values, est, obs

    @property
    def _linear_core(self) -> bool:
        """Whether the solves take the block factors linearised in numpy (iSAM2 and the block
        core; the reference's factors and batch LM linearise themselves)."""
        return self.cfg.solver.factor_core == "blocks" and self.cfg.solver.optimizer == "isam2"

    def _moved(self, a: Estimate, b: Estimate) -> float:
        """A bound on how far any point moved between two estimates, m (ranges up to 30 m)."""
        reach = 30.0
        move = reach * float(np.max(np.abs(a.boresight_rpy - b.boresight_rpy)))
        move += float(np.max(np.abs(a.lever_arm - b.lever_arm)))
        if self.trajectory_free:
            dv = np.abs(np.concatenate(a.nodes) - np.concatenate(b.nodes))
            move += float(np.max(dv[:, 3:])) + reach * float(np.max(dv[:, :3]))
        return move

    def _optimise(self, graph: gtsam.NonlinearFactorGraph, est: Estimate, order: gtsam.Ordering,
                  polish: bool = False,
                  linear: Callable[[Estimate], list[gtsam.LinearContainerFactor]] | None = None
                  ) -> gtsam.Values:
        """One iteration's solution: iSAM2 (one relinearisation) or batch LM.

        With ``linear`` (the block factors linearised at an estimate,
        :meth:`linear_observation_blocks`; iSAM2 only), ``graph`` holds the rest and each
        relinearisation forms the observations again at the new estimate: the same Gauss-Newton
        steps as iSAM2's relinearisation of the block factors, without gtsam's Python calls.
        """
        if linear is not None:
            return self._optimise_linear(graph, linear, est, order, 5 if polish else 1)
        if self.cfg.solver.optimizer == "lm":
            return gtsam.LevenbergMarquardtOptimizer(graph, self.values_of(est),
                                                     self._lm_params(graph)).optimize()
        params = self._isam_params()
        isam = gtsam.ISAM2(params)
        isam.update(graph, self.values_of(est))
        values = isam.calculateEstimate()
        return self._relinearise(isam, values, order, max_updates=5 if polish else 1)

    def _optimise_linear(self, priors: gtsam.NonlinearFactorGraph,
                         linear: Callable[[Estimate], list[gtsam.LinearContainerFactor]],
                         est: Estimate, order: gtsam.Ordering, max_updates: int,
                         tolerance: float = 1e-7) -> gtsam.Values:
        """iSAM2 on the priors and the observations linearised at ``est``, then relinearised
        at each solution, at most ``max_updates`` times, until the estimate moves less than
        ``tolerance`` (rad, m): as :meth:`_relinearise`."""
        values = self.values_of(est)
        for update in range(max_updates + 1):
            isam = gtsam.ISAM2(self._isam_params())
            isam.update(self._graph(priors, linear(est)), values)
            solved = isam.calculateEstimate()
            step = self._max_change(values, solved, order)
            values, est = solved, self.estimate_of(solved, est)
            if update > 0 and step < tolerance:
                break
        return values

    @staticmethod
    def _isam_params() -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(1e-6)  # rad and m: 6e-5 deg, 1 micrometre
        params.relinearizeSkip = 1
        # Solve the whole delta at every update: the default wildfire threshold (1e-3) leaves
        # updates of a few millimetres to later calls.
        gauss_newton = gtsam.ISAM2GaussNewtonParams()
        gauss_newton.setWildfireThreshold(0.0)
        params.setOptimizationParams(gauss_newton)
        return params

    def _polish(self, state: _SolveState, order: gtsam.Ordering) -> None:
        """The final solve: the last correspondences less their outliers, weighted with the
        final variance components, converged fully (the covariance is taken there)."""
        last = state.last
        t0 = time.perf_counter()
        last.sigmas = last.base * np.sqrt(state.obs_variance)
        last.priors = self.prior_factors(state.prior_variance, at=state.est)
        last.obs = self.observations(last.data, last.sigmas, state.est)(last.inliers)
        if not self._linear_core:
            values = self._optimise(self._graph(last.priors, last.obs), state.est, order,
                                    polish=True)
        else:
            at = state.est
            values = self._optimise(last.priors, at, order, polish=True, linear=(
                self.linear_observation_blocks(last.data, last.sigmas, at, last.inliers)))
        state.est = self.estimate_of(values, state.est)
        last.values = values
        last.residuals = self.residuals(last.data, state.est)
        self.timings["solve"] += time.perf_counter() - t0

    def _estimate_variances(self, data: PairSums, sigmas: Array, inliers: NDArray[np.bool_],
                            priors: gtsam.NonlinearFactorGraph,
                            obs: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                            order: gtsam.Ordering, state: _SolveState,
                            priors_at: Estimate) -> float:
        """Variance components by Foerstner's iteration on the problem linearised at ``values``.

        Groups: the observations (inliers), and per node group and component the navigation
        prior's chain rows. Each step solves the linear system with the current components and
        sets every component to v'Pv / r of its group (r = n - tr(N_c Q)), until they settle;
        a component whose redundancy is below 2 (the data do not see it) keeps its value.
        The linear system is exact for the priors and first-order for the observations, so the
        components converge within the outer iteration instead of oscillating with it.
        The traces need only the blocks of Q = N^-1 that the chain rows and the mounting priors
        touch ([solver] covariance: from the Bayes tree, or the reference's dense inverse).
        ``priors_at``: the estimate ``priors`` were made at (the odometry factors' mounting).
        Returns sigma0 of the observations at the weights the iteration was solved with.
        """
        cfg = self.cfg.solver
        x0 = self._vector(state.est)
        rows = self.prior_rows() if self.trajectory_free else []
        system = self._linear_system(rows, priors, obs, values, order, x0, state.prior_variance,
                                     priors_at)
        linear = LinearResiduals(data, state.est)  # every step's residuals on this system
        f_obs, prior, _, sigma0 = self._variance_iteration(system, linear, sigmas, inliers,
                                                           state.est, state.prior_variance)
        if rows and cfg.select_correlation_time and not state.tau_settled:
            # chosen again at each iteration until a choice keeps the last one
            t_select = time.perf_counter()
            full = state.tau_selections == 0
            tau, start = self._select_correlation_times(system, linear, sigmas, inliers,
                                                        state.est, f_obs, prior, full)
            state.tau_changed = bool(np.any(tau != self.tau))
            state.tau_settled = state.tau_selections > 0 and not state.tau_changed
            state.tau_selections += 1
            self.timings["correlation_time"] += time.perf_counter() - t_select
            if state.tau_changed:  # the chosen chain's components, on from the candidate's
                self.tau = tau
                system = system.with_rows(self.prior_rows())
                f_obs, prior, _, _ = self._variance_iteration(system, linear, sigmas, inliers,
                                                              state.est, start[1], start[0])
        state.obs_variance = float(np.clip(state.obs_variance * f_obs, 1e-6, 1e4))
        state.prior_variance = prior
        return sigma0

    def _linear_system(self, rows: list[PriorRows], priors: gtsam.NonlinearFactorGraph,
                       obs: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                       order: gtsam.Ordering, x0: Array, prior: Array, est: Estimate
                       ) -> _SparseVariances | _DenseVariances:
        """The problem linearised at ``values`` (``est``) ([solver] covariance: Bayes tree or
        dense)."""
        kind = _SparseVariances if self.cfg.solver.covariance == "sparse" else _DenseVariances
        fixed = self.prior_factors(chain=False, at=est)
        return kind(self, rows, priors, obs, fixed, values, order, x0, prior)

    def _select_correlation_times(self, system: _SparseVariances | _DenseVariances,
                                  linear: LinearResiduals, sigmas: Array,
                                  inliers: NDArray[np.bool_],
                                  est: Estimate, f_obs: float, prior: Array, full: bool
                                  ) -> tuple[Array, tuple[float, Array]]:
        """The correlation time of each prior component with the largest evidence, and the
        components (f_obs, prior) its evidence was taken at.

        The navigation's error process is an input, never quite the truth: a chain whose
        correlation time is too long for the errors (sums of sinusoids of 6-60 s, random-walk
        stretches) cannot follow them, and the data's lateral offsets go into the yaw. The
        evidence (marginal likelihood of the linearised observations, each candidate with its
        own variance components) chooses from [solver] correlation_time_grid_s, component by
        component: over the whole grid at a stage's first choice (``full``), afterwards among
        the neighbours of the current choice; a candidate must gain more than
        ``correlation_time_margin`` (log-likelihood) to replace it, so the choice settles.
        ``f_obs`` and ``prior`` are the components converged under the current times: the
        current choice's evidence is taken at them, and each candidate's after
        SELECTION_VCE_STEPS Foerstner steps from the best choice's so far (the evidence is flat
        at its maximum, so a component a few percent short of it costs the comparison little).
        """
        cfg = self.cfg.solver
        grid = np.asarray(cfg.correlation_time_grid_s, float)
        # The nodes are interpolated linearly: a process much faster than their spacing is not
        # what they can represent (the chain would call them independent, the interpolation
        # smooth), so the grid starts at 2.5 node intervals.
        usable = grid[grid >= MIN_TAU_NODE_INTERVALS * cfg.node_interval_s]
        grid = usable if len(usable) else grid[-1:]
        n_obs = float(inliers.sum())

        def evidence(tau: Array, start: tuple[float, Array]) -> tuple[float, tuple[float, Array]]:
            trial = system.with_rows(self._rows_for(tau))
            f, comps, _, _ = self._variance_iteration(trial, linear, sigmas, inliers, est,
                                                      start[1], start[0],
                                                      steps=SELECTION_VCE_STEPS)
            return trial.log_evidence(f, comps, n_obs), (f, comps)

        best_tau, best_at = self.tau.copy(), (f_obs, prior)
        best = system.log_evidence(f_obs, prior, n_obs)
        for c in [PRIOR_COMPONENTS.index(n) for n in cfg.correlation_time_components]:
            i = int(np.argmin(np.abs(np.log(grid / best_tau[c]))))
            for t in (grid if full else grid[max(i - 1, 0):i + 2]):
                if t == best_tau[c]:
                    continue
                cand = best_tau.copy()
                cand[c] = t
                ev, at = evidence(cand, best_at)
                if ev > best + cfg.correlation_time_margin:
                    best, best_tau, best_at = ev, cand, at
        return best_tau, best_at

    def _variance_iteration(self, system: _SparseVariances | _DenseVariances,
                            linear: LinearResiduals, sigmas: Array, inliers: NDArray[np.bool_],
                            est: Estimate, prior: Array, f_obs: float = 1.0,
                            steps: int | None = None) -> tuple[float, Array, Array, float]:
        """Foerstner's iteration on one linearised system from the components ``prior`` and
        ``f_obs`` (the observations' factor on the variance their ``sigmas`` state), the
        residuals of each step's solution from ``linear`` (the observations linearised at
        ``est``, the system's point). Where a component's last three steps shrink by one rate
        (the iteration converges linearly, slowly where a component is barely seen: 0.75 a step
        on the city's first iteration), it goes on to their limit (:func:`extrapolated_limit`).

        Returns the observations' factor on their current variance, the prior components, the
        step from the linearisation point, and sigma0 at the first step's weights.
        """
        cfg = self.cfg.solver
        rows = system.rows
        x0 = system.x0
        prior = prior.copy()
        n_obs = float(inliers.sum())
        share = inliers.mean()
        sigma0 = 1.0
        delta = np.zeros_like(x0)
        lo, hi = cfg.prior_scale_bounds
        path: list[Array] = []  # the iterates since the first step or the last extrapolation
        for step in range(steps or cfg.variance_iterations):
            delta, q, tr_obs = system.solve(f_obs, prior)
            res = linear.at(self._from_vector(x0 + delta, est))
            omega = float(np.sum((res[inliers] / sigmas[inliers]) ** 2)) / f_obs
            r_obs = n_obs - tr_obs * share
            ratio_obs = omega / max(r_obs, 1.0)
            if step == 0:
                sigma0 = float(np.sqrt(ratio_obs))
            new_prior = prior.copy()
            if cfg.estimate_prior_variance and rows:
                new_prior = self._prior_components(rows, x0 + delta, q, prior)
            new_f = f_obs * ratio_obs if cfg.estimate_variance else 1.0
            change = max(abs(np.log(new_f / f_obs)),
                         float(np.max(np.abs(np.log(new_prior / prior)))) if prior.size else 0.0)
            f_obs, prior = new_f, new_prior
            if change < VCE_STEP_SHARE * cfg.variance_tolerance:
                break
            path.append(np.log(np.r_[f_obs, prior.ravel()]))
            if len(path) == 4:  # the last three steps: on to where their geometric decay ends
                u = extrapolated_limit(*path)
                path.pop(0)
                moved = u != path[-1]
                if np.any(moved):  # within the components' bounds (the held ones stay put)
                    f_obs = float(np.exp(u[0]))
                    prior = np.where(moved[1:].reshape(prior.shape),
                                     np.clip(np.exp(u[1:]).reshape(prior.shape), lo**2, hi**2),
                                     prior)
                    path = [np.log(np.r_[f_obs, prior.ravel()])]
        return f_obs, prior, delta, sigma0

    def _prior_components(self, rows: list[PriorRows], x: Array, q: list[Array], prior: Array
                          ) -> Array:
        """One Foerstner step for the navigation prior's components (G, 5).

        ``q[g]`` holds a^T Q a of every unit row a of group g. Per run and component
        s^2 = v'Pv / r; a run has only a few dozen nodes, so its own
        estimate is shrunk towards the pooled one of all runs (``prior_pooling_dof`` pseudo
        degrees of freedom), and a component the data do not see in a run (redundancy below 2:
        e.g. the height of a run that saw only vertical facades) takes the pooled value: the
        scale the same navigation shows where it is seen, not the smrmsg's word.
        """
        G = len(rows)
        omega, red = np.zeros((G, len(PRIOR_COMPONENTS))), np.zeros((G, len(PRIOR_COMPONENTS)))
        for g, rg in enumerate(rows):
            e2 = np.einsum("lc,lc->l", rg.coef, x[rg.columns()]) ** 2
            w = 1.0 / prior[g][rg.component]
            np.add.at(omega[g], rg.component, e2 * w)
            np.add.at(red[g], rg.component, 1.0 - q[g] * w)
        seen = red >= 2.0
        # each run's own estimate, log domain; the pooled one: their redundancy-weighted mean
        own = np.log(np.maximum(prior * omega / np.maximum(red, 1e-9), 1e-12))
        weight = np.where(seen, red, 0.0)
        total = weight.sum(axis=0)
        pooled = np.where(total > 0, np.sum(weight * np.where(seen, own, 0.0), axis=0)
                          / np.maximum(total, 1e-9), np.log(prior).mean(axis=0))
        k = self.cfg.solver.prior_pooling_dof
        shrunk = np.where(seen, (weight * own + k * pooled) / (weight + k), pooled)
        lo, hi = self.cfg.solver.prior_scale_bounds
        out = np.clip(np.exp(shrunk), lo**2, hi**2)
        if not self.cfg.solver.estimate_attitude_prior_variance:
            # A constant attitude correction of a run rotates its points about the IMU as the
            # boresight does (up to the lever arm): the data cannot tell the two apart, so the
            # attitude accuracy stays the smrmsg's, and the boresight rests on it.
            out[:, :2] = prior[:, :2]
        return out

    def drop_out_boresights(self, sol: Solution, sets: list[NDArray[np.int64]]) -> Array:
        """The boresight (n, S, 3, rad) with each set of runs' correspondences left out in turn.

        One Gauss-Newton step of the final linearised problem (the final pairs, weights,
        variance components and correlation times) without the pairs that touch a run of set
        k: what those runs' observations pull the boresight by, at the cost of one elimination
        per set instead of a whole re-solve (graphcal.jackknife).
        """
        corr = sol.correspondences
        return self.drop_out_correspondences(
            sol, [np.isin(corr.run_a, left_out) | np.isin(corr.run_b, left_out)
                  for left_out in sets])[0]

    def drop_out_correspondences(self, sol: Solution, drops: list[NDArray[np.bool_]]
                                 ) -> tuple[Array, Array, Array]:
        """The boresight (n, S, 3, rad), lever arm (n, S, 3, m) and clock offsets' changes
        (n, S, s) with each mask's correspondences left out in turn (one Gauss-Newton step of
        the final linearised problem each, as drop_out_boresights)."""
        t0 = time.perf_counter()
        order, _ = self.ordering()
        est = sol.estimate
        data = (sol.sums if sol.sums is not None
                else self.pair_sums(sol.patches, sol.correspondences))
        evaluated = LinearResiduals(data, est)  # the sums' rows at est, once for every drop
        values = self.values_of(est)
        priors = self.prior_factors(sol.prior_variance, at=est)
        x0 = self._vector(est)
        rows = self.prior_rows() if self.trajectory_free else []
        prior = (sol.prior_variance if sol.prior_variance is not None
                 else np.ones((len(self.node_times), len(PRIOR_COMPONENTS))))
        rpy, lever, offset = [], [], []
        for drop in drops:
            keep = sol.inliers & ~drop
            obs = (self._graph(self.linear_observation_blocks(
                data, sol.observation_sigma, est, keep, evaluated)(est))
                if self.cfg.solver.factor_core != "custom"
                else self.linearised_observations(data, sol.observation_sigma, est)(keep))
            system = self._linear_system(rows, priors, obs, values, order, x0, prior, est)
            step = self._from_vector(x0 + system.step(1.0, prior), est)
            rpy.append(step.boresight_rpy.copy())
            lever.append(step.lever_arm.copy())
            offset.append(step.time_offset.copy())
        sol.timings["jackknife"] = sol.timings.get("jackknife", 0.0) + time.perf_counter() - t0
        return np.array(rpy), np.array(lever), np.array(offset)

    def _fixed_prior_system(self, fixed: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                            n_cols: int) -> tuple[Array, Array]:
        """Information and right-hand side of the factors whose weights the variance
        components leave alone (the mounting priors, the odometry), full-size."""
        N, eta = np.zeros((n_cols, n_cols)), np.zeros(n_cols)
        _, blocks = self.ordering()
        keys = {int(k) for i in range(fixed.size()) for k in fixed.at(i).keys()}
        touched = [b for b in blocks if variable_key(b[0], b[1]) in keys]
        if not touched:
            return N, eta
        sub = gtsam.Ordering()
        for kind, index, _, _ in touched:
            sub.push_back(variable_key(kind, index))
        N_sub, eta_sub = fixed.linearize(values).hessian(sub)
        cols = np.concatenate([np.arange(c, c + d) for _, _, c, d in touched])
        N[np.ix_(cols, cols)] = N_sub
        eta[cols] = eta_sub
        return N, eta

    def _vector(self, est: Estimate) -> Array:
        """The unknowns of the current stage as one vector in the ordering's column order."""
        parts = [np.concatenate(est.nodes).ravel()] if self.trajectory_free else []
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                parts.append(est.boresight_rpy[s])
            if sc.estimate_lever_arm:
                parts.append(est.lever_arm[s])
            if sc.estimate_time_offset:
                parts.append(est.time_offset[s:s + 1])
        return np.concatenate(parts)

    def _from_vector(self, x: Array, previous: Estimate) -> Estimate:
        est = previous.copy()
        col = 0
        if self.trajectory_free:
            for nodes in est.nodes:
                nodes[:] = x[col:col + nodes.size].reshape(nodes.shape)
                col += nodes.size
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                est.boresight_rpy[s] = x[col:col + 3]
                col += 3
            if sc.estimate_lever_arm:
                est.lever_arm[s] = x[col:col + 3]
                col += 3
            if sc.estimate_time_offset:
                est.time_offset[s] = x[col]
                col += 1
        return est

    @staticmethod
    def _dense_rows(rows: PriorRows, n_cols: int, first: int = 0) -> Array:
        """The chain rows as a dense (L, P) matrix over the columns from ``first`` on (both
        nodes of the first row are one)."""
        A = np.zeros((len(rows.nodes), n_cols))
        cols = rows.columns() - first
        np.add.at(A, (np.arange(len(cols))[:, None], cols), rows.coef)
        return A

    def _solution(self, state: _SolveState) -> Solution:
        last = state.last
        order, _ = self.ordering()
        t0 = time.perf_counter()
        # the kernel's weights at the solution (the reference's factors reweight themselves)
        obs = (last.obs if self.cfg.solver.factor_core == "custom"
               else self.linearised_observations(last.data, last.sigmas, state.est)(last.inliers))
        block, info_diagonal = self._covariance(last.priors, obs, last.values, order)
        # Sigmas of the observations as estimated, the prior components as estimated: the
        # covariance is the a-posteriori one of the final weights.
        bore_cov, bore_cond, lever_cov = [], [], []
        offset_var, offset_cond, offset_lever = [], [], []
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                bore_cov.append(block(rpy_key(s)).copy())
                bore_cond.append(1.0 / np.sqrt(info_diagonal(rpy_key(s))))
            else:
                bore_cov.append(np.zeros((3, 3)))
                bore_cond.append(np.zeros(3))
            lever_cov.append(block(lever_key(s)).copy() if sc.estimate_lever_arm else None)
            if sc.estimate_time_offset:
                offset_var.append(float(block(offset_key(s))[0, 0]))
                offset_cond.append(float(1.0 / np.sqrt(info_diagonal(offset_key(s))[0])))
                offset_lever.append(block(offset_key(s), lever_key(s))[0].copy()
                                    if sc.estimate_lever_arm else None)
            else:
                offset_var.append(None)
                offset_cond.append(None)
                offset_lever.append(None)
        if self._links_for_sigmas():
            # The estimate treats the runs' navigation errors apart ([solver] chain_runs off:
            # its correlation time, chosen within runs, need not hold between them); the
            # trajectory's sigmas take them as the one process they are, correlated from run
            # to run: apart, the block of runs seems to know its common error better than it
            # does (bench/matrix.md: error / sigma 1.45 / 1.32 / 1.16 -> 1.15 / 1.10 / 0.98).
            del block, info_diagonal  # the first covariance's cliques go before the second's
            linked = self.prior_factors(state.prior_variance, at=state.est, linked=True)
            node_block, _ = self._covariance(linked, obs, last.values, order)
        else:
            node_block = block
        node_cov = []
        for g, times in enumerate(self.node_times):
            if self.trajectory_free:
                first = int(self.node_offset[g])
                node_cov.append(np.stack([node_block(node_key(first + k))
                                          for k in range(len(times))]))
            else:
                node_cov.append(np.zeros((len(times), 6, 6)))
        node_sigma = [np.sqrt(np.maximum(np.diagonal(c, axis1=1, axis2=2), 0.0)) for c in node_cov]
        held = (None if self.trajectory_free
                else self.held_navigation_covariance(state, bore_cov))
        self.timings["covariance"] += time.perf_counter() - t0
        res = last.residuals
        predicted = float(np.sqrt(np.mean(self.patch_noise(last.patches, last.corr)[last.inliers]
                                          ** 2)))
        rms_inliers = float(np.sqrt(np.mean(res[last.inliers] ** 2)))
        warnings = list(self.p.notes) + list(state.warnings)
        ratio = self.cfg.solver.residual_warning_ratio
        if rms_inliers > ratio * predicted:
            warnings.append(
                f"the residual std {1000 * rms_inliers:.1f} mm is {rms_inliers / predicted:.1f}x "
                f"what the patch noise predicts ({1000 * predicted:.1f} mm): unmodelled errors "
                "(scanner, timing, moving objects) or a wrong fixed point; check the "
                "cross-section in the recording")
        return Solution(
            estimate=state.est, boresight_cov=bore_cov, boresight_cond_sigma=bore_cond,
            lever_cov=lever_cov, node_sigma=node_sigma, node_cov=node_cov,
            residuals_before=state.residuals_before, residuals_after=res,
            residuals_final_at_start=self.residuals(last.data, self.initial_estimate()),
            correspondences=last.corr, patches=last.patches, associated_at=last.associated_at,
            sums=last.data, variance_factor=state.obs_variance, sigma0=state.history[-1].sigma0,
            observation_sigma=last.sigmas, history=state.history, timings=dict(self.timings),
            iterations=len(state.history), graph=self._graph(last.priors, last.obs),
            initial_values=self.values_of(self.initial_estimate()),
            prior_variance=state.prior_variance if self.trajectory_free else None,
            correlation_time_s=self.tau.copy() if self.trajectory_free else None,
            predicted_std_m=predicted, residual_std_m=rms_inliers, inliers=last.inliers,
            converged=state.converged,
            warnings=warnings, time_offset_var=offset_var, time_offset_cond_sigma=offset_cond,
            time_offset_lever_cov=offset_lever, held_navigation_cov=held,
        )

    def _links_for_sigmas(self) -> bool:
        """Whether the trajectory's sigmas come from a covariance of their own, under the
        navigation prior linked across runs ([solver] trajectory_sigma_linked, where the
        estimate's prior is not linked and some run follows another)."""
        before = self.p.preceding_group
        return bool(self.trajectory_free and self.cfg.solver.trajectory_sigma_linked
                    and not self.cfg.solver.chain_runs and before is not None
                    and np.any(before >= 0))

    def held_navigation_covariance(self, state: _SolveState, boresight_cov: list[Array]
                                   ) -> list[Array]:
        """(3, 3) per scanner, rad^2: what the navigation's errors move the boresight by when
        the trajectory is held as the navigation gives it (boresight-only, the seed's method).

        The held mode takes the navigation as exact, so its covariance is the data's alone:
        on the 42 drives of bench/matrix_boresight-only.md that put 92 of 126 angles beyond 3
        sigma (errors of 50-130 mdeg RMS against sigmas of 2-3 mdeg). Yet the navigation
        states its accuracy (smrmsg, the prior chain's correlation time): an error e of the
        nodes with that covariance Sigma moves the estimate by Q J_b^T W J_n e (Q the
        boresight's covariance ``boresight_cov``, J_b and J_n the observations' Jacobians by
        the boresight and the nodes, W their final weights), which adds
        Q J_b^T W J_n Sigma J_n^T W J_b Q to it. Sigma is each node group's chain of
        PriorRows: its information is solved per group against the (3, 6K) sensitivities.
        A lever arm estimated in this mode keeps the data's sigma.
        """
        last = state.last
        est = state.est
        sums = last.data
        _, J_nodes, J_rpy, _, _ = sums.rows(np.concatenate(est.nodes), est.boresight_rpy,
                                           est.lever_arm, offset=est.time_offset)
        # the weights the covariance has: the final sigmas with the kernel's weights folded in
        weight = 1.0 / self.row_sigmas(sums, last.sigmas, est, np.flatnonzero(last.inliers))**2
        n_params = 6 * int(self.node_offset[-1] + len(self.node_times[-1]))
        valid = sums.nodes >= 0
        cols = (6 * np.where(valid, sums.nodes, 0)[:, :, None] + np.arange(6)).reshape(-1)
        rows = self.prior_rows()
        comps = (state.prior_variance if state.prior_variance is not None
                 else np.ones((len(rows), len(PRIOR_COMPONENTS))))
        out = []
        for s, sc in enumerate(self.p.scanners):
            if not sc.estimate_boresight:
                out.append(np.zeros((3, 3)))
                continue
            Q = boresight_cov[s]
            J_b = np.einsum("mka,mk->ma", J_rpy, (sums.scanners == s).astype(float))
            G = Q @ (J_b * weight[:, None]).T  # (3, M): the estimate's change per residual
            # (3, P): through the node slots (unused slots have zero Jacobians)
            contrib = G[:, :, None, None] * (J_nodes * valid[:, :, None])[None]
            B = np.stack([np.bincount(cols, weights=c.reshape(-1), minlength=n_params)
                          for c in contrib])
            cov = np.zeros((3, 3))
            for g, rg in enumerate(rows):
                first = 6 * int(self.node_offset[g])
                K = 6 * len(self.node_times[g])
                A = self._dense_rows(rg, K, first)  # the group's own columns
                N = (A.T / comps[g][rg.component]) @ A
                Bg = B[:, first:first + K]
                cov += Bg @ np.linalg.solve(N, Bg.T)
            out.append(cov)
        return out

    def _relinearise(self, isam: gtsam.ISAM2, values: gtsam.Values, order: gtsam.Ordering,
                     max_updates: int, tolerance: float = 1e-7) -> gtsam.Values:
        """Further iSAM2 updates until the estimate moves less than ``tolerance`` (rad, m)."""
        for _ in range(max_updates):
            isam.update()
            new_values = isam.calculateEstimate()
            step = self._max_change(values, new_values, order)
            values = new_values
            if step < tolerance:
                break
        return values

    def _covariance(self, priors: gtsam.NonlinearFactorGraph, obs: gtsam.NonlinearFactorGraph,
                    values: gtsam.Values, order: gtsam.Ordering
                    ) -> tuple[Callable[..., Array], Callable[[int], Array]]:
        """Covariance blocks of the whole graph at ``values`` and the information diagonal.

        Returns ``block(k1, k2=None)`` (cov of two variables that share a factor, or of one)
        and ``info_diagonal(k)``: from the Bayes tree ([solver] covariance = "sparse") or from
        the dense inverse of the information matrix (the reference).
        """
        _, blocks = self.ordering()
        keys, dims = self.variable_keys()
        graph = self._graph(priors, obs)
        if self.cfg.solver.covariance == "dense":
            info = self.information(graph, values, order)
            cov = np.linalg.inv(info)
            col = {k: c for k, (_, _, c, _) in zip(keys, blocks)}

            def block(k1: int, k2: int | None = None) -> Array:
                k2 = k1 if k2 is None else k2
                return cov[col[k1]:col[k1] + dims[k1], col[k2]:col[k2] + dims[k2]]

            return block, lambda k: np.diag(info)[col[k]:col[k] + dims[k]]
        lin, tree = self.eliminate(graph, values)
        return CliqueCovariance(tree, dims).block, lambda k: information_diagonal(lin, k, dims)

    def variable_keys(self) -> tuple[list[int], dict[int, int]]:
        """The gtsam keys of :meth:`ordering`'s blocks, in its order, and their dimensions."""
        _, blocks = self.ordering()
        keys = [variable_key(kind, i) for kind, i, _, _ in blocks]
        return keys, {k: d for k, (_, _, _, d) in zip(keys, blocks)}

    def eliminate(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
                  ) -> tuple[gtsam.GaussianFactorGraph, gtsam.GaussianBayesTree]:
        """``graph`` linearised at ``values`` and its Bayes tree (COLAMD, the mounting last)."""
        _, blocks = self.ordering()
        mounting = [variable_key(kind, i) for kind, i, _, _ in blocks if kind != "node"]
        lin = graph.linearize(values)
        return lin, lin.eliminateMultifrontal(fill_reducing_ordering(lin, mounting))

    @staticmethod
    def _graph(*parts: gtsam.NonlinearFactorGraph | list[gtsam.NonlinearFactor],
               mask: NDArray[np.bool_] | None = None) -> gtsam.NonlinearFactorGraph:
        """One graph of graphs and lists of factors (of a list, those where ``mask`` is set)."""
        graph = gtsam.NonlinearFactorGraph()
        for part in parts:
            if isinstance(part, list):
                for i, factor in enumerate(part):
                    if mask is None or mask[i]:
                        graph.add(factor)
            else:
                graph.push_back(part)
        return graph

    def batch_estimate(self, sol: Solution) -> Estimate:
        """Batch Levenberg-Marquardt on the solution's final graph, from the starting values.

        The same problem the incremental solver ended with (priors and the last
        correspondences): the two optimisers must agree on it.
        """
        values = gtsam.LevenbergMarquardtOptimizer(sol.graph, sol.initial_values,
                                                   self._lm_params(sol.graph)).optimize()
        return self.estimate_of(values, sol.estimate)

    def _lm_params(self, graph: gtsam.NonlinearFactorGraph) -> gtsam.LevenbergMarquardtParams:
        params = gtsam.LevenbergMarquardtParams()
        _, blocks = self.ordering()
        params.setOrdering(fill_reducing_ordering(
            graph, [variable_key(kind, i) for kind, i, _, _ in blocks if kind != "node"]))
        params.setRelativeErrorTol(1e-12)
        params.setAbsoluteErrorTol(1e-14)
        params.setMaxIterations(100)
        return params

    @staticmethod
    def _max_change(a: gtsam.Values, b: gtsam.Values, order: gtsam.Ordering) -> float:
        return max(float(np.max(np.abs(a.atVector(order.at(i)) - b.atVector(order.at(i)))))
                   for i in range(order.size()))


class LinearResiduals:
    """The correspondences' residuals to first order about an estimate: r0 + J (x - x0).

    The variance components iterate on the problem linearised at an estimate (the chain is
    linear, the observations to first order), so their residuals at each step's solution can
    be the linearisation's too: one evaluation of the sums with Jacobians per outer iteration
    instead of one without them per step. In the nodes the small-angle residual is linear
    already (up to its product with the boresight's change); what the first order drops is
    the residual's curvature in the boresight, below 0.01 mm over 30 m of range for a step of
    0.1 mdeg, and the steps of an iteration's variance components are smaller than that.
    """

    def __init__(self, data: PairSums, est: Estimate) -> None:
        self.est = est.copy()
        self.rows = data.rows(np.concatenate(est.nodes), est.boresight_rpy, est.lever_arm,
                              offset=est.time_offset)  # residuals and Jacobians at est
        self.r0, self.J_nodes, self.J_rpy, self.J_lever, self.J_offset = self.rows
        # unused slots have zero Jacobians: any index does for them
        self.nodes = np.where(data.nodes >= 0, data.nodes, 0)
        self.scanners = np.where(data.scanners >= 0, data.scanners, 0)

    def holds(self, est: Estimate) -> bool:
        """Whether ``est`` is the estimate these rows were evaluated at."""
        return (np.array_equal(self.est.boresight_rpy, est.boresight_rpy)
                and np.array_equal(self.est.lever_arm, est.lever_arm)
                and np.array_equal(self.est.time_offset, est.time_offset)
                and len(self.est.nodes) == len(est.nodes)
                and all(np.array_equal(a, b) for a, b in zip(self.est.nodes, est.nodes)))

    def at(self, est: Estimate) -> Array:
        """(M,) the residuals at ``est`` to first order."""
        d_nodes = np.concatenate(est.nodes) - np.concatenate(self.est.nodes)
        r = self.r0 + np.einsum("mjk,mjk->m", self.J_nodes, d_nodes[self.nodes])
        for J, d in ((self.J_rpy, est.boresight_rpy - self.est.boresight_rpy),
                     (self.J_lever, est.lever_arm - self.est.lever_arm)):
            r += np.einsum("msk,msk->m", J, d[self.scanners])
        if self.J_offset is not None:
            r += np.sum(self.J_offset * (est.time_offset - self.est.time_offset)[self.scanners],
                        axis=1)
        return r


@dataclass
class _Last:
    """What the last iteration built, for the report and the covariance."""

    patches: list[Patches]
    corr: Correspondences
    data: PairSums
    sigmas: Array
    residuals: Array
    inliers: NDArray[np.bool_]
    priors: gtsam.NonlinearFactorGraph
    obs: gtsam.NonlinearFactorGraph | None  # None until the polish (linear core)
    values: gtsam.Values
    base: Array
    associated_at: Estimate  # the estimate the patches and pairs were made under


@dataclass
class _SolveState:
    """What carries over from iteration to iteration and from stage to stage."""

    est: Estimate
    obs_variance: float
    prior_variance: Array  # (G, 5)
    history: list[IterationRecord] = field(default_factory=list)
    residuals_before: Array | None = None
    last: _Last | None = None
    converged: bool = False
    gate: float | None = None  # the residual gate the last stage ended with, m
    tau_selections: int = 0  # how often the correlation times were chosen
    tau_changed: bool = False  # whether the last choice changed them
    tau_settled: bool = False  # a later choice kept them: not chosen again
    warnings: list[str] = field(default_factory=list)


def extrapolated_limit(u0: Array, u1: Array, u2: Array, u3: Array, max_rate: float = 0.8,
                       agree: float = 0.2) -> Array:
    """The limit of a linearly converging fixed-point iteration from four of its iterates,
    component by component (Aitken's delta-squared): where the steps shrink by the same rate
    0 < rho <= ``max_rate`` twice in a row (within ``agree``), the remaining steps sum to
    d3 rho / (1 - rho). A component whose steps do not decay so (the first steps of an
    iteration, which jump as components become seen or pooled; a step that grew, turned or
    vanished) stays at ``u3``: the extrapolation is at most ``max_rate / (1 - max_rate)`` times
    the last step."""
    d1, d2, d3 = u1 - u0, u2 - u1, u3 - u2
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(np.abs(d1) > 1e-12, d2 / d1, 0.0)
        r2 = np.where(np.abs(d2) > 1e-12, d3 / d2, 0.0)
    rate = np.where((r2 > 0.0) & (r2 <= max_rate) & (np.abs(r2 - r1) <= agree), r2, 0.0)
    return u3 + d3 * rate / (1.0 - rate)


def block_keys(nodes: NDArray[np.int64], scanners: NDArray[np.int64], window: NDArray[np.int64]
               ) -> NDArray[np.int64]:
    """(M, 2 + S) what puts correspondences into one block factor: the windows (``window`` of
    every node, :meth:`Adjustment.block_windows`) of their first and last node, and their
    scanners."""
    first = np.where(nodes >= 0, nodes, np.iinfo(np.int64).max).min(axis=1)
    return np.column_stack([window[first], window[nodes.max(axis=1)], scanners])


def _joint_block(cov: CliqueCovariance, keys: list[int]) -> Array:
    """The covariance block of one or two variables (two: consecutive nodes, in one clique)."""
    if len(keys) == 1:
        return cov.block(keys[0])
    a, b = keys
    ab = cov.block(a, b)
    return np.block([[cov.block(a), ab], [ab.T, cov.block(b)]])


def _distinct_per_group(group: NDArray[np.int64], values: NDArray[np.int64], n_groups: int
                        ) -> list[NDArray[np.int64]]:
    """Per group (0 .. n_groups - 1) the sorted distinct values >= 0 of its rows of ``values``
    (rows of group g: ``group == g``), all groups at once."""
    ok = values >= 0
    size = int(values.max()) + 1 if ok.any() else 1
    pairs = np.unique(np.broadcast_to(group[:, None], values.shape)[ok] * size + values[ok])
    split = np.searchsorted(pairs // size, np.arange(1, n_groups))
    return np.split(pairs % size, split)


def _row_groups(key: NDArray[np.int64]) -> NDArray[np.int64]:
    """The group of each row of ``key`` (M, C): the rank of its distinct row in lexicographic
    order, as ``np.unique(key, axis=0, return_inverse=True)`` gives it.

    The rows are read as numbers in a mixed radix (the first column the most significant),
    one int64 each, where their spans allow: 10x faster than the rows compared as records.
    """
    if len(key) == 0:
        return np.zeros(0, np.int64)
    low = key.min(axis=0)
    span = key.max(axis=0) - low + 1
    if float(np.prod(span.astype(np.float64))) >= 2.0**62:
        return np.unique(key, axis=0, return_inverse=True)[1].ravel()
    place = np.r_[np.cumprod(span[::-1])[::-1][1:], 1]
    return np.unique((key - low) @ place, return_inverse=True)[1].ravel()


def variable_key(kind: str, index: int) -> int:
    """The gtsam key of one of :meth:`Adjustment.ordering`'s blocks."""
    return {"node": node_key, "rpy": rpy_key, "lever": lever_key, "offset": offset_key}[kind](index)


class _DenseVariances:
    """The variance-component system by the inverse of the whole information matrix (the
    reference: memory quadratic and time cubic in the drive)."""

    def __init__(self, adj: Adjustment, rows: list[PriorRows], priors: gtsam.NonlinearFactorGraph,
                 obs: gtsam.NonlinearFactorGraph, fixed: gtsam.NonlinearFactorGraph,
                 values: gtsam.Values, order: gtsam.Ordering, x0: Array,
                 prior_variance: Array) -> None:
        self.x0, self.rows = x0, rows
        self.N_m, self.eta_m = adj._fixed_prior_system(fixed, values, len(x0))
        self.A = [adj._dense_rows(r, len(x0)) for r in rows]  # (L, P) per node group
        self.comp = [r.component for r in rows]
        # The observations' system: the whole graph's (every variable in it) less the priors',
        # which are linear and known exactly.
        N_obs, eta_obs = adj._graph(priors, obs).linearize(values).hessian(order)
        N_obs, eta_obs = N_obs - self.N_m, eta_obs - self.eta_m
        for g, Ag in enumerate(self.A):
            w = 1.0 / prior_variance[g][self.comp[g]]
            N_obs -= (Ag.T * w) @ Ag
            eta_obs += (Ag.T * w) @ (Ag @ x0)
        self.N_obs, self.eta_obs = N_obs, eta_obs
        # chi2 of the observations and of the mounting priors at the linearisation point
        self.c_obs = 2.0 * obs.error(values)
        self.c_m = 2.0 * fixed.error(values)

    def with_rows(self, rows: list[PriorRows]) -> _DenseVariances:
        other = copy.copy(self)
        other.rows = rows
        other.A = [Adjustment._dense_rows(r, len(self.x0)) for r in rows]
        other.comp = [r.component for r in rows]
        return other

    def _normal_equations(self, f_obs: float, prior: Array) -> tuple[Array, Array]:
        """Information and right-hand side of the step with the components ``prior``."""
        N = self.N_obs / f_obs + self.N_m
        rhs = self.eta_obs / f_obs + self.eta_m
        for g, Ag in enumerate(self.A):
            w = 1.0 / prior[g][self.comp[g]]
            N = N + (Ag.T * w) @ Ag
            rhs = rhs - (Ag.T * w) @ (Ag @ self.x0)
        return N, rhs

    def step(self, f_obs: float, prior: Array) -> Array:
        """The solution's step alone (no covariance)."""
        return np.linalg.solve(*self._normal_equations(f_obs, prior))

    def log_evidence(self, f_obs: float, prior: Array, n_obs: float) -> float:
        """As _SparseVariances.log_evidence, from the dense information matrix."""
        N, rhs = self._normal_equations(f_obs, prior)
        delta = np.linalg.solve(N, rhs)
        # chi2 at the step relative to the linearisation point: constant + quadratic form
        chi2 = self.c_obs / f_obs + self.c_m - float(rhs @ delta)
        chi2 += sum(float(np.sum((Ag @ self.x0) ** 2 / prior[g][self.comp[g]]))
                    for g, Ag in enumerate(self.A))
        log_det_N = np.linalg.slogdet(N)[1]
        log_det_P = sum(r.log_det_information(prior[g]) for g, r in enumerate(self.rows))
        return -0.5 * (chi2 + log_det_N - log_det_P + n_obs * np.log(f_obs))

    def solve(self, f_obs: float, prior: Array) -> tuple[Array, list[Array], float]:
        """The step, a^T Q a of every chain row per group, and tr(N_obs Q) / f_obs."""
        N, rhs = self._normal_equations(f_obs, prior)
        Q = np.linalg.inv(N)
        q = [np.sum((Ag @ Q) * Ag, axis=1) for Ag in self.A]
        return Q @ rhs, q, float(np.sum(self.N_obs * Q)) / f_obs


class _SparseVariances:
    """The variance-component system by elimination and the Bayes tree's covariance blocks.

    Each step scales the priors (by the components and by f_obs, which leaves the solution as
    it is and scales the covariance by 1 / f_obs), eliminates, and takes from the cliques
    (graphcal.covariance) the blocks of consecutive nodes and of the mounting: then a^T Q a of
    every chain row, tr(N_m Q), and tr(N_obs Q) / f_obs = P - tr(N_m Q) - sum w a^T Q a.
    Time and memory are linear in the drive.
    """

    def __init__(self, adj: Adjustment, rows: list[PriorRows], priors: gtsam.NonlinearFactorGraph,
                 obs: gtsam.NonlinearFactorGraph, fixed: gtsam.NonlinearFactorGraph,
                 values: gtsam.Values, order: gtsam.Ordering, x0: Array,
                 prior_variance: Array) -> None:
        self.rows, self.x0 = rows, x0
        _, blocks = adj.ordering()
        self.keys, self.dims = adj.variable_keys()
        self.obs = obs.linearize(values)
        # the factors the components leave alone (mounting priors, odometry): keys, A, b, A^T A
        lin = fixed.linearize(values)
        self.mount_AtA = []
        for i in range(lin.size()):
            factor = lin.at(i)
            A, b = factor.jacobian()
            self.mount_AtA.append(([int(k) for k in factor.keys()], A, b, A.T @ A))
        self.pairs = [[(node_key(int(a)), node_key(int(b))) for a, b in r.nodes[::6]]
                      for r in rows]
        mounting = [k for k, (kind, _, _, _) in zip(self.keys, blocks) if kind != "node"]
        self.ordering = fill_reducing_ordering(self._system(1.0, prior_variance), mounting)

    def step(self, f_obs: float, prior: Array) -> Array:
        """The solution's step alone (no covariance)."""
        tree = self._system(f_obs, prior).eliminateMultifrontal(self.ordering)
        return np.asarray(tree.optimize().vector(self.keys)).ravel()

    def with_rows(self, rows: list[PriorRows]) -> _SparseVariances:
        """The same linearised observations under other chain rows (same nodes)."""
        other = copy.copy(self)
        other.rows = rows
        return other

    def log_evidence(self, f_obs: float, prior: Array, n_obs: float) -> float:
        """Log marginal likelihood of the observations under the linearised model, up to a
        constant that depends on neither the components nor the correlation times:
        -1/2 (chi2 + log det N - log det P + n_obs log f_obs), with N the posterior and P the
        prior information (the chain's; the mounting priors' is constant)."""
        graph = self._system(f_obs, prior)
        tree = graph.eliminateMultifrontal(self.ordering)
        chi2 = 2.0 * graph.error(tree.optimize()) / f_obs
        log_det_N = 2.0 * tree.logDeterminant() - len(self.x0) * np.log(f_obs)
        log_det_P = sum(r.log_det_information(prior[g]) for g, r in enumerate(self.rows))
        return -0.5 * (chi2 + log_det_N - log_det_P + n_obs * np.log(f_obs))

    def _system(self, f_obs: float, prior: Array) -> gtsam.GaussianFactorGraph:
        graph = gtsam.GaussianFactorGraph()
        graph.push_back(self.obs)
        root_f = np.sqrt(f_obs)
        unit = gtsam.noiseModel.Unit.Create
        for keys, A, b, _ in self.mount_AtA:
            if len(keys) == 1:
                graph.add(gtsam.JacobianFactor(keys[0], A * root_f, b * root_f, unit(len(b))))
            else:  # an odometry factor on two nodes
                d = self.dims[keys[0]]
                graph.add(gtsam.JacobianFactor(keys[0], A[:, :d] * root_f, keys[1],
                                               A[:, d:] * root_f, b * root_f, unit(len(b))))
        for g, r in enumerate(self.rows):
            for factor in Adjustment._chain_linear(r, np.sqrt(prior[g][r.component] / f_obs),
                                                   self.x0):
                graph.add(factor)
        return graph

    def solve(self, f_obs: float, prior: Array) -> tuple[Array, list[Array], float]:
        """The step, a^T Q a of every chain row per group, and tr(N_obs Q) / f_obs."""
        tree = self._system(f_obs, prior).eliminateMultifrontal(self.ordering)
        delta = np.asarray(tree.optimize().vector(self.keys)).ravel()
        cov = CliqueCovariance(tree, self.dims)
        q, weighted = [], 0.0
        for g, r in enumerate(self.rows):
            K = len(self.pairs[g])
            Qp = np.zeros((K, 12, 12))
            for k, (a, b) in enumerate(self.pairs[g]):
                Qp[k, :6, :6] = cov.block(a)
                Qp[k, 6:, 6:] = cov.block(b)
                if a != b:
                    Qp[k, :6, 6:] = cov.block(a, b)
                    Qp[k, 6:, :6] = Qp[k, :6, 6:].T
            coef = r.coef.reshape(K, 6, 12)
            q_g = f_obs * np.einsum("kri,kij,krj->kr", coef, Qp, coef).ravel()
            q.append(q_g)
            weighted += float(np.sum(q_g / prior[g][r.component]))
        tr_mount = sum(f_obs * float(np.sum(AtA * _joint_block(cov, keys))) for keys, _, _, AtA
                       in self.mount_AtA)
        return delta, q, len(self.x0) - tr_mount - weighted
