"""The factor graph and its solution: boresight(s) and trajectory corrections from patch pairs.

Variables (graphcal.model): one 6-vector correction per trajectory node of each run, one roll/pitch/
yaw vector per scanner (and a lever arm when asked). Factors:

- the navigation error process at the nodes of each run, as an exact first-order Gauss-Markov chain
  in the navigation's own accuracy: the first node has the smrmsg covariance, each next node is
  tied to its predecessor with correlation exp(-dt / tau) -- so every node's marginal is the
  navigation accuracy (weak GNSS, weak prior) and consecutive nodes move together;
- a weak prior on each boresight around the nominal (and on each estimated lever arm);
- one CustomFactor per patch correspondence (graphcal.factors) with a Huber or Cauchy kernel.

The outer loop re-georeferences with the current estimate, re-extracts patches, re-associates,
replaces the correspondence factors (iSAM2 removeFactorIndices, or a fresh batch
Levenberg-Marquardt graph), and re-estimates the observations' variance component from the
residuals (Foerstner's estimator with redundancy numbers from the dense information matrix), until
the RMS changes by less than ``min_change``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import NDArray

from graphcal.config import ProjectConfig
from graphcal.errors import SolverError
from graphcal.factors import (
    FactorKeys,
    PairFactorData,
    PairSums,
    make_custom_factor,
    pair_sums,
)
from graphcal.matching import Correspondences, match_patches
from graphcal.model import Estimate, RunGeometry, georeference_run
from graphcal.patches import Patches, extract_patches

Array = NDArray[np.float64]


@dataclass
class ScannerSetup:
    """One scanner in the adjustment: its nominal mounting and what is estimated."""

    name: str
    boresight_rpy: Array  # (3,) radians, the starting (nominal) value
    lever_arm: Array  # (3,) metres
    estimate_boresight: bool = True
    estimate_lever_arm: bool = False


@dataclass
class NodePrior:
    """Navigation accuracy at one node group's nodes: (K, 6, 6) covariances of [theta, d]."""

    covariance: Array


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

    @property
    def node_times(self) -> list[Array]:
        """Node times of each group (the runs of a group share them)."""
        groups: dict[int, Array] = {}
        for run in self.runs:
            groups.setdefault(run.group, run.node_times)
        return [groups[g] for g in range(len(groups))]


@dataclass
class IterationRecord:
    iteration: int
    rms_m: float
    n_correspondences: int
    sigma0: float
    boresight_rpy: Array
    runtime_s: float
    solve_s: float = 0.0  # the solver alone: graph update and relinearisation


@dataclass
class Solution:
    estimate: Estimate
    boresight_cov: list[Array]  # (3, 3) per scanner, rad^2
    boresight_cond_sigma: list[Array]  # (3,) sigma if every other unknown were known, rad
    lever_cov: list[Array | None]
    node_sigma: list[Array]  # (K, 6) per run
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


def node_key(offset: int) -> int:
    return gtsam.symbol("n", offset)


def rpy_key(s: int) -> int:
    return gtsam.symbol("b", s)


def lever_key(s: int) -> int:
    return gtsam.symbol("l", s)


class Adjustment:
    """Builds and solves the graph; one instance per calibration or strip adjustment."""

    def __init__(self, problem: Problem, progress: Callable[[str, float], None] | None = None,
                 on_iteration: Callable[[IterationRecord, Correspondences, list[Patches]], None]
                 | None = None) -> None:
        self.p = problem
        self.cfg = problem.config
        self.progress = progress or (lambda msg, frac: None)
        self.on_iteration = on_iteration
        self.node_times = problem.node_times
        self.node_offset = np.cumsum([0] + [len(t) for t in self.node_times])
        self.run_node_offset = self.node_offset[[r.group for r in problem.runs]]
        self.timings: dict[str, float] = {"patches": 0.0, "matching": 0.0, "factors": 0.0,
                                          "solve": 0.0, "covariance": 0.0}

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
        if self.p.estimate_trajectory:
            for i, nodes in enumerate(est.nodes):
                for k, value in enumerate(nodes):
                    v.insert(node_key(self.node_offset[i] + k), value)
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                v.insert(rpy_key(s), est.boresight_rpy[s])
            if sc.estimate_lever_arm:
                v.insert(lever_key(s), est.lever_arm[s])
        return v

    def estimate_of(self, values: gtsam.Values, previous: Estimate) -> Estimate:
        est = previous.copy()
        if self.p.estimate_trajectory:
            for i, nodes in enumerate(est.nodes):
                for k in range(len(nodes)):
                    nodes[k] = values.atVector(node_key(self.node_offset[i] + k))
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                est.boresight_rpy[s] = values.atVector(rpy_key(s))
            if sc.estimate_lever_arm:
                est.lever_arm[s] = values.atVector(lever_key(s))
        return est

    def ordering(self) -> tuple[gtsam.Ordering, list[tuple[str, int, int, int]]]:
        """A fixed ordering of all variables and (kind, index, column, dim) blocks."""
        order = gtsam.Ordering()
        blocks: list[tuple[str, int, int, int]] = []
        col = 0
        if self.p.estimate_trajectory:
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
        return order, blocks

    # ------------------------------------------------------------------------------- priors
    def prior_factors(self) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        solver = self.cfg.solver
        if self.p.estimate_trajectory:
            for g, (times, prior) in enumerate(zip(self.node_times, self.p.node_priors)):
                self._gauss_markov_chain(graph, g, times, prior.covariance,
                                         solver.correlation_time_s)
        for s, sc in enumerate(self.p.scanners):
            if sc.estimate_boresight:
                graph.add(gtsam.PriorFactorVector(
                    rpy_key(s), sc.boresight_rpy,
                    gtsam.noiseModel.Isotropic.Sigma(3, np.radians(solver.boresight_prior_sigma_deg))))
            if sc.estimate_lever_arm:
                graph.add(gtsam.PriorFactorVector(
                    lever_key(s), sc.lever_arm,
                    gtsam.noiseModel.Isotropic.Sigma(3, solver.lever_arm_prior_sigma_m)))
        return graph

    def _gauss_markov_chain(self, graph: gtsam.NonlinearFactorGraph, run: int, times: Array,
                            cov: Array, tau: float) -> None:
        """Exact first-order Gauss-Markov prior over one run's nodes.

        With L_k L_k^T = Sigma_k, e_k = L_k^-1 v_k is a unit process: e_0 ~ N(0, I) and
        e_{k+1} - rho_k e_k ~ N(0, (1 - rho_k^2) I), rho_k = exp(-(t_{k+1} - t_k) / tau).
        """
        L_inv = np.linalg.inv(np.linalg.cholesky(cov))  # (K, 6, 6)
        first = node_key(self.node_offset[run])
        graph.add(gtsam.PriorFactorVector(first, np.zeros(6),
                                          gtsam.noiseModel.Gaussian.Covariance(cov[0])))
        rho = np.exp(-np.diff(times) / tau)
        for k in range(len(times) - 1):
            A0, A1 = -rho[k] * L_inv[k], L_inv[k + 1].copy()
            k0, k1 = node_key(self.node_offset[run] + k), node_key(self.node_offset[run] + k + 1)

            def error(_, values, H, A0=A0, A1=A1, k0=k0, k1=k1):
                if H is not None:
                    H[0], H[1] = A0, A1
                return A0 @ values.atVector(k0) + A1 @ values.atVector(k1)

            sigma = float(np.sqrt(max(1.0 - rho[k] ** 2, 1e-12)))
            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(6, sigma), [k0, k1],
                                         error))

    # ------------------------------------------------------------------------- observations
    def associate(self, est: Estimate) -> tuple[list[Patches], Correspondences]:
        t0 = time.perf_counter()
        patches = [extract_patches(georeference_run(r, est), r.t, self.cfg.patches, i)
                   for i, r in enumerate(self.p.runs)]
        t1 = time.perf_counter()
        corr = match_patches(patches, self.cfg.matching, allowed=self.p.run_pairs)
        self.timings["patches"] += t1 - t0
        self.timings["matching"] += time.perf_counter() - t1
        return patches, corr

    def pair_sums(self, patches: list[Patches], corr: Correspondences) -> PairSums:
        """Gather every correspondence's points (both patches) and form the factor sums."""
        R = len(self.p.runs)
        index, coef, factor = [[] for _ in range(R)], [[] for _ in range(R)], [[] for _ in range(R)]
        ids = np.arange(len(corr))
        for run_col, patch_col, sign in ((corr.run_a, corr.patch_a, -1.0),
                                         (corr.run_b, corr.patch_b, 1.0)):
            for r in range(R):
                sel = run_col == r
                if not sel.any():
                    continue
                pt = patches[r]
                rows = patch_col[sel]
                mask = pt.sample_mask[rows]
                n = mask.sum(axis=1)
                index[r].append(pt.sample[rows][mask])
                coef[r].append(np.repeat(sign / n, n))
                factor[r].append(np.repeat(ids[sel], n))
        def join(parts: list[list[np.ndarray]], dtype: type) -> list[np.ndarray]:
            return [np.concatenate(p) if p else np.zeros(0, dtype) for p in parts]

        return pair_sums(self.p.runs, self.run_node_offset, int(self.node_offset[-1]),
                         join(index, np.int64),
                         join(coef, np.float64), join(factor, np.int64), corr.normal)

    def factor_keys(self, data: PairFactorData, est: Estimate) -> FactorKeys:
        if self.p.estimate_trajectory:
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

    def base_sigmas(self, patches: list[Patches], corr: Correspondences) -> Array:
        """A-priori sigma of each observation: patch-fit noise of both centroids and a floor."""
        fit = np.zeros(len(corr))
        for run_col, patch_col in ((corr.run_a, corr.patch_a), (corr.run_b, corr.patch_b)):
            rms = np.concatenate([patches[r].rms for r in range(len(patches))])
            count = np.concatenate([patches[r].count for r in range(len(patches))])
            offset = np.cumsum([0] + [len(p) for p in patches])
            g = offset[run_col] + patch_col
            fit += rms[g] ** 2 / count[g]
        return np.sqrt(fit + self.cfg.solver.observation_sigma_floor_m ** 2)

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
                            ) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        for c, sigma in enumerate(sigmas):
            data = sums.factor(c)
            keys = self.factor_keys(data, est)
            if keys.ordered():
                graph.add(make_custom_factor(data, keys, self.noise(float(sigma))))
        return graph

    def residuals(self, sums: PairSums, est: Estimate) -> Array:
        return sums.residuals(np.concatenate(est.nodes), est.boresight_rpy, est.lever_arm)

    # --------------------------------------------------------------------------- covariance
    def information(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                    order: gtsam.Ordering) -> Array:
        lin = graph.linearize(values)
        info, _ = lin.hessian(order)
        return info

    # -------------------------------------------------------------------------------- solve
    def solve(self) -> Solution:
        cfg = self.cfg.solver
        est = self.initial_estimate()
        if not any(s.estimate_boresight or s.estimate_lever_arm for s in self.p.scanners) \
                and not self.p.estimate_trajectory:
            raise SolverError("nothing to estimate: every boresight is held and the trajectory too")
        priors = self.prior_factors()
        order, blocks = self.ordering()
        variance_factor = 1.0
        isam: gtsam.ISAM2 | None = None
        obs_indices: list[int] = []
        history: list[IterationRecord] = []
        residuals_before = np.zeros(0)
        prev_rms = np.inf
        sigma0 = 1.0
        info_priors = self.information(priors, self.values_of(est), order)
        start = time.perf_counter()
        for it in range(cfg.max_iterations):
            t_it = time.perf_counter()
            self.progress(f"iteration {it + 1}: patches and correspondences", it / cfg.max_iterations)
            patches, corr = self.associate(est)
            if len(corr) < 10:
                raise SolverError(
                    f"only {len(corr)} patch correspondences between the runs: the runs do not "
                    "overlap on planar surfaces, or the thresholds in [patches]/[matching] are too "
                    "strict (try a larger cell_size_m or max_rms_m)")
            t0 = time.perf_counter()
            data = self.pair_sums(patches, corr)
            base = self.base_sigmas(patches, corr)
            sigmas = base * np.sqrt(variance_factor)
            if it == 0:
                residuals_before = self.residuals(data, est)
            obs = self.observation_factors(data, sigmas, est)
            self.timings["factors"] += time.perf_counter() - t0

            t0 = time.perf_counter()
            self.progress(f"iteration {it + 1}: solving {len(corr)} observations",
                          (it + 0.5) / cfg.max_iterations)
            if cfg.optimizer == "isam2":
                if isam is None:
                    params = gtsam.ISAM2Params()
                    params.setRelinearizeThreshold(1e-6)  # rad and m: 6e-5 deg, 1 micrometre
                    params.relinearizeSkip = 1
                    # Solve the whole delta at every update: the default wildfire threshold
                    # (1e-3) leaves updates of a few millimetres to later calls.
                    gauss_newton = gtsam.ISAM2GaussNewtonParams()
                    gauss_newton.setWildfireThreshold(0.0)
                    params.setOptimizationParams(gauss_newton)
                    isam = gtsam.ISAM2(params)
                    graph = gtsam.NonlinearFactorGraph()
                    graph.push_back(priors)
                    n_prior = graph.size()
                    graph.push_back(obs)
                    result = isam.update(graph, self.values_of(est))
                    obs_indices = list(result.getNewFactorsIndices())[n_prior:]
                else:
                    result = isam.update(obs, gtsam.Values(), obs_indices)
                    obs_indices = list(result.getNewFactorsIndices())
                values = isam.calculateEstimate()
                # One relinearisation per outer iteration; the next re-association carries on
                # from here, and the last iteration is polished below.
                values = self._relinearise(isam, values, order, max_updates=1)
            else:
                values = gtsam.LevenbergMarquardtOptimizer(
                    self._graph(priors, obs), self.values_of(est), self._lm_params()).optimize()
            est = self.estimate_of(values, est)
            solve_s = time.perf_counter() - t0
            self.timings["solve"] += solve_s

            # Variance component of the observations (Foerstner): s^2 <- s^2 v'Pv / r_obs.
            t0 = time.perf_counter()
            res = self.residuals(data, est)
            info_full, cov = self._covariance(priors, obs, values, order)
            info_obs = info_full - info_priors  # the priors are linear: their information is fixed
            redundancy = len(res) - float(np.sum(info_obs * cov))
            omega = float(np.sum((res / sigmas) ** 2))
            sigma0 = float(np.sqrt(omega / max(redundancy, 1.0)))
            if cfg.estimate_variance:
                variance_factor *= sigma0 ** 2
            self.timings["covariance"] += time.perf_counter() - t0

            rms = float(np.sqrt(np.mean(res ** 2)))
            record = IterationRecord(it + 1, rms, len(corr), sigma0, est.boresight_rpy.copy(),
                                     time.perf_counter() - t_it, solve_s)
            history.append(record)
            if self.on_iteration is not None:
                self.on_iteration(record, corr, patches)
            converged = abs(prev_rms - rms) < cfg.min_change_m and (
                not cfg.estimate_variance or abs(sigma0 - 1.0) < 0.05)
            prev_rms = rms
            if converged:
                break

        if isam is not None:  # converge the last linearisation fully before reporting
            t0 = time.perf_counter()
            values = self._relinearise(isam, values, order, max_updates=5)
            est = self.estimate_of(values, est)
            res = self.residuals(data, est)
            self.timings["solve"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            info_full, cov = self._covariance(priors, obs, values, order)
            self.timings["covariance"] += time.perf_counter() - t0

        bore_cov, bore_cond, lever_cov = [], [], []
        for s, sc in enumerate(self.p.scanners):
            blk = [b for b in blocks if b[0] == "rpy" and b[1] == s]
            if blk:
                c = blk[0][2]
                bore_cov.append(cov[c:c + 3, c:c + 3])
                bore_cond.append(1.0 / np.sqrt(np.diag(info_full)[c:c + 3]))
            else:
                bore_cov.append(np.zeros((3, 3)))
                bore_cond.append(np.zeros(3))
            blk = [b for b in blocks if b[0] == "lever" and b[1] == s]
            lever_cov.append(cov[blk[0][2]:blk[0][2] + 3, blk[0][2]:blk[0][2] + 3] if blk else None)
        node_sigma = []
        diag = np.sqrt(np.diag(cov))
        for g, times in enumerate(self.node_times):
            if self.p.estimate_trajectory:
                c0 = int(self.node_offset[g]) * 6
                node_sigma.append(diag[c0:c0 + 6 * len(times)].reshape(-1, 6))
            else:
                node_sigma.append(np.zeros((len(times), 6)))
        self.timings["total"] = time.perf_counter() - start
        return Solution(
            estimate=est, boresight_cov=bore_cov, boresight_cond_sigma=bore_cond,
            lever_cov=lever_cov, node_sigma=node_sigma, residuals_before=residuals_before,
            residuals_after=res, residuals_final_at_start=self.residuals(
                data, self.initial_estimate()), correspondences=corr, patches=patches,
            variance_factor=variance_factor, sigma0=sigma0, observation_sigma=sigmas,
            history=history, timings=dict(self.timings), iterations=len(history),
            graph=self._graph(priors, obs), initial_values=self.values_of(self.initial_estimate()),
        )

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
                    values: gtsam.Values, order: gtsam.Ordering) -> tuple[Array, Array]:
        """Information matrix of the whole graph at ``values`` and its inverse (dense)."""
        info = self.information(self._graph(priors, obs), values, order)
        return info, np.linalg.inv(info)

    @staticmethod
    def _graph(*parts: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        for part in parts:
            graph.push_back(part)
        return graph

    def batch_estimate(self, sol: Solution) -> Estimate:
        """Batch Levenberg-Marquardt on the solution's final graph, from the starting values.

        The same problem the incremental solver ended with (priors and the last
        correspondences): the two optimisers must agree on it.
        """
        values = gtsam.LevenbergMarquardtOptimizer(sol.graph, sol.initial_values,
                                                   self._lm_params()).optimize()
        return self.estimate_of(values, sol.estimate)

    @staticmethod
    def _lm_params() -> gtsam.LevenbergMarquardtParams:
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-12)
        params.setAbsoluteErrorTol(1e-14)
        params.setMaxIterations(100)
        return params

    @staticmethod
    def _max_change(a: gtsam.Values, b: gtsam.Values, order: gtsam.Ordering) -> float:
        return max(float(np.max(np.abs(a.atVector(order.at(i)) - b.atVector(order.at(i)))))
                   for i in range(order.size()))
