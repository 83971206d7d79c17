"""The correspondence factor (graphcal.factors) on correspondences from a real scene.

Every check compares the factor with something computed independently: its Jacobians with central
differences of itself, its small-angle residual with the rigorous georeferencing of the patch
points (graphcal.model, exact Exp), the vectorised residuals with the per-factor ones, the gtsam
CustomFactor's linearisation with evaluate, and the residuals at the scene's truth with the noise.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from graphcal.adjustment import Adjustment, NodePrior, Problem, ScannerSetup, lever_key, node_key, \
    rpy_key
from graphcal.config import parse_config
from graphcal.factors import FactorKeys, make_custom_factor
from graphcal.model import Estimate, georeference_run

from scene import LEVER, make_drive

NOISE = 0.005  # make_drive's range noise, m


@pytest.fixture(scope="module")
def drive():
    # Two opposite runs and a forward-tilted one, coarse scans; nodes every 0.5 s so the linear
    # interpolation of the (8-30 s period) true errors between nodes is accurate to ~0.2 mm.
    return make_drive(frame_angles=(90, 270, 60), step_deg=0.75, line_rate=30.0,
                      node_interval=0.5, noise=NOISE)


def _adjustment(drive) -> Adjustment:
    cfg = parse_config({"trajectory": {"path": "x"},
                        "scanner": [{"name": "s", "lever_arm_m": list(LEVER), "runs": ["a"]}],
                        "matching": {"max_correspondences": 800}})
    c = np.diag(np.r_[np.radians([0.004, 0.004, 0.01]) ** 2, [0.01 ** 2] * 3])
    priors = [NodePrior(np.repeat(c[None], len(r.node_times), 0)) for r in drive.runs]
    return Adjustment(Problem(drive.runs, [ScannerSetup("s", np.zeros(3), LEVER.copy())], priors,
                              cfg))


def _true_estimate(drive) -> Estimate:
    """true = Exp(theta) nav, p_true = p_nav + d: the node values are the errors at node times."""
    nodes = [np.stack([np.interp(r.node_times, drive.error_times[i], drive.nav_error[i][:, k])
                       for k in range(6)], -1) for i, r in enumerate(drive.runs)]
    return Estimate(drive.true_rpy[None].copy(), LEVER[None].copy(), nodes)


def _random_estimate(adj: Adjustment, seed: int = 7) -> Estimate:
    """A non-zero point of realistic size: theta ~1e-4 rad, d ~2 cm, rpy ~0.5 deg, lever ~0.2 m."""
    rng = np.random.default_rng(seed)
    nodes = [np.c_[rng.normal(0, 1e-4, (len(r.node_times), 3)),
                   rng.normal(0, 0.02, (len(r.node_times), 3))] for r in adj.p.runs]
    rpy = np.radians(rng.normal(0, 0.5, (1, 3)))
    lever = LEVER[None] + rng.normal(0, 0.2, (1, 3))
    return Estimate(rpy, lever, nodes)


@pytest.fixture(scope="module")
def assoc(drive):
    adj = _adjustment(drive)
    est0 = adj.initial_estimate()
    patches, corr = adj.associate(est0)
    sums = adj.pair_sums(patches, corr, reference=True)  # factor(c) too
    return adj, patches, corr, sums


def _picks(sums, n=12):
    """Correspondences with the most node slots (J > 1 nodes, points of both patches)."""
    J = (sums.nodes >= 0).sum(axis=1)
    order = np.argsort(-J, kind="stable")
    return [int(c) for c in order[:n]]


def test_scene_gives_correspondences_with_several_nodes(assoc):
    adj, patches, corr, sums = assoc
    assert len(corr) >= 200
    J = (sums.nodes >= 0).sum(axis=1)
    assert J.min() >= 2 and J.max() >= 4
    assert np.all(corr.run_a != corr.run_b)


def test_analytic_jacobians_match_central_differences(assoc):
    adj, _, _, sums = assoc
    est = _random_estimate(adj)
    all_nodes = np.concatenate(est.nodes)
    checked = 0
    for c in _picks(sums):
        data = sums.factor(c)
        assert len(data.nodes) >= 4 and len(data.scanners) == 1
        nodes = all_nodes[data.nodes].copy()
        rpy, lever = est.boresight_rpy.copy(), est.lever_arm.copy()
        r, J_nodes, J_rpy, J_lever = data.evaluate(nodes, rpy, lever, jacobians=True)
        assert r == pytest.approx(data.evaluate(nodes, rpy, lever)[0], abs=1e-15)

        def numeric(x, h, f):
            out = np.zeros_like(x)
            for idx in np.ndindex(x.shape):
                xp, xm = x.copy(), x.copy()
                xp[idx] += h
                xm[idx] -= h
                out[idx] = (f(xp) - f(xm)) / (2 * h)
            return out

        N_nodes = np.zeros_like(nodes)
        N_nodes[:, :3] = numeric(nodes, 1e-6, lambda x: data.evaluate(x, rpy, lever)[0])[:, :3]
        N_nodes[:, 3:] = numeric(nodes, 1e-4, lambda x: data.evaluate(x, rpy, lever)[0])[:, 3:]
        N_rpy = numeric(rpy, 1e-6, lambda x: data.evaluate(nodes, x, lever)[0])
        N_lever = numeric(lever, 1e-4, lambda x: data.evaluate(nodes, rpy, x)[0])
        for A, N in ((J_nodes, N_nodes), (J_rpy, N_rpy), (J_lever, N_lever)):
            assert A.shape == N.shape
            scale = np.max(np.abs(N))
            assert scale > 1e-4  # the derivatives are not all zero (the lever arm's can be small)
            np.testing.assert_allclose(A, N, rtol=1e-6, atol=1e-6 * scale)
        checked += 1
    assert checked >= 10


def test_small_angle_residual_matches_rigorous_georeferencing(assoc):
    """m . (mean of B's sample points - mean of A's), points from georeference_run (exact Exp)."""
    adj, patches, corr, sums = assoc
    est = _random_estimate(adj, seed=11)
    pts = [georeference_run(r, est) for r in adj.p.runs]
    pts0 = [georeference_run(r, adj.initial_estimate()) for r in adj.p.runs]

    def centroid_residual(points):
        out = np.zeros(len(corr))
        for c in range(len(corr)):
            means = []
            for run, patch in ((corr.run_a[c], corr.patch_a[c]), (corr.run_b[c], corr.patch_b[c])):
                pt = patches[run]
                idx = pt.sample[patch][pt.sample_mask[patch]]
                means.append(points[run][idx].mean(axis=0))
            out[c] = corr.normal[c] @ (means[1] - means[0])
        return out

    rigorous = centroid_residual(pts)
    factor = adj.residuals(sums, est)
    per_factor = np.array([sums.factor(c).evaluate(np.concatenate(est.nodes)[sums.factor(c).nodes],
                                                   est.boresight_rpy, est.lever_arm)[0]
                           for c in range(0, len(corr), 10)])
    np.testing.assert_allclose(factor, rigorous, rtol=0, atol=2e-5)
    np.testing.assert_allclose(per_factor, rigorous[::10], rtol=0, atol=2e-5)
    # not trivially equal: the estimate moved the residuals by far more than the tolerance
    assert np.median(np.abs(rigorous - centroid_residual(pts0))) > 1e-3
    # and at the zero estimate the factor reproduces the patch centroids' residual too
    np.testing.assert_allclose(adj.residuals(sums, adj.initial_estimate()),
                               centroid_residual(pts0), rtol=0, atol=1e-9)


def test_vectorised_residuals_equal_per_factor_evaluate(assoc):
    adj, _, corr, sums = assoc
    est = _random_estimate(adj, seed=3)
    all_nodes = np.concatenate(est.nodes)
    vec = sums.residuals(all_nodes, est.boresight_rpy, est.lever_arm)
    assert vec.shape == (len(corr),)
    single = np.array([sums.factor(c).evaluate(all_nodes[sums.factor(c).nodes],
                                               est.boresight_rpy, est.lever_arm)[0]
                       for c in range(len(sums))])
    np.testing.assert_allclose(vec, single, rtol=0, atol=1e-12)
    assert np.std(vec) > 1e-3


def test_custom_factor_linearizes_to_evaluate_jacobians(assoc):
    adj, _, _, sums = assoc
    est = _random_estimate(adj, seed=5)
    all_nodes = np.concatenate(est.nodes)
    unit = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    for c in _picks(sums, 3):
        data = sums.factor(c)
        nodes = all_nodes[data.nodes]
        r, J_nodes, J_rpy, J_lever = data.evaluate(nodes, est.boresight_rpy, est.lever_arm,
                                                   jacobians=True)
        values = gtsam.Values()
        nkeys = [node_key(int(g)) for g in data.nodes]
        for k, v in zip(nkeys, nodes):
            values.insert(k, v)
        values.insert(rpy_key(0), est.boresight_rpy[0])
        values.insert(lever_key(0), est.lever_arm[0])

        # every quantity a variable: nodes, then rpy, then lever
        keys = FactorKeys(nkeys, np.zeros((0, 6)), [rpy_key(0)], est.boresight_rpy,
                          [lever_key(0)], est.lever_arm)
        factor = make_custom_factor(data, keys, unit)
        assert list(factor.keys()) == nkeys + [rpy_key(0), lever_key(0)]
        assert factor.error(values) == pytest.approx(0.5 * r * r, rel=1e-12)
        lin = factor.linearize(values)
        assert list(lin.keys()) == keys.ordered()
        A, b = lin.jacobian()
        expected = np.concatenate([J_nodes.ravel(), J_rpy[0], J_lever[0]])[None]
        np.testing.assert_allclose(A, expected, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(b, [-r], rtol=1e-12, atol=1e-15)

        # trajectory held (constants), lever held: one key, the boresight
        held = FactorKeys(None, nodes, [rpy_key(0)], est.boresight_rpy, [None], est.lever_arm)
        factor = make_custom_factor(data, held, unit)
        assert list(factor.keys()) == [rpy_key(0)]
        A, b = factor.linearize(values).jacobian()
        np.testing.assert_allclose(A, J_rpy, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(b, [-r], rtol=1e-12, atol=1e-15)

        # boresight held, lever estimated: nodes then lever
        no_rpy = FactorKeys(nkeys, np.zeros((0, 6)), [None], est.boresight_rpy,
                            [lever_key(0)], est.lever_arm)
        lin = make_custom_factor(data, no_rpy, unit).linearize(values)
        assert list(lin.keys()) == nkeys + [lever_key(0)]
        A, _ = lin.jacobian()
        np.testing.assert_allclose(A, np.concatenate([J_nodes.ravel(), J_lever[0]])[None],
                                   rtol=1e-12, atol=1e-14)


def test_residuals_at_truth_are_at_the_noise_level(drive):
    adj = _adjustment(drive)
    truth = _true_estimate(drive)
    patches, corr = adj.associate(truth)
    sums = adj.pair_sums(patches, corr)
    assert len(corr) >= 200
    at_truth = adj.residuals(sums, truth)
    at_zero = adj.residuals(sums, adj.initial_estimate())
    # range noise on the sample means of the two patches (an upper bound: incidence angles only
    # shrink the noise along the normal)
    n_a = np.array([patches[r].sample_mask[p].sum() for r, p in zip(corr.run_a, corr.patch_a)])
    n_b = np.array([patches[r].sample_mask[p].sum() for r, p in zip(corr.run_b, corr.patch_b)])
    noise_rms = NOISE * np.sqrt(np.mean(1.0 / n_a + 1.0 / n_b))
    rms_truth = np.sqrt(np.mean(at_truth ** 2))
    rms_zero = np.sqrt(np.mean(at_zero ** 2))
    print(f"residual rms at truth {rms_truth * 1e3:.2f} mm, noise {noise_rms * 1e3:.2f} mm, "
          f"at zero {rms_zero * 1e3:.2f} mm, median |r| truth "
          f"{np.median(np.abs(at_truth)) * 1e3:.2f} mm")
    assert rms_truth < 1.5 * noise_rms
    assert rms_zero > 5 * rms_truth


def test_vectorised_jacobians_equal_per_factor_evaluate(assoc):
    """PairSums.rows (every correspondence at once) against evaluate (checked numerically)."""
    adj, _, _, sums = assoc
    est = _random_estimate(adj, seed=13)
    all_nodes = np.concatenate(est.nodes)
    r, J_nodes, J_rpy, J_lever, _ = sums.rows(all_nodes, est.boresight_rpy, est.lever_arm)
    for c in range(0, len(sums), 7):
        data = sums.factor(c)
        J = len(data.nodes)
        r1, Jn1, Jr1, Jl1 = data.evaluate(all_nodes[data.nodes], est.boresight_rpy,
                                          est.lever_arm, jacobians=True)
        assert r[c] == pytest.approx(r1, abs=1e-12)
        np.testing.assert_allclose(J_nodes[c, :J], Jn1, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(J_rpy[c, :1], Jr1, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(J_lever[c, :1], Jl1, rtol=1e-10, atol=1e-12)
        assert np.all(J_nodes[c, J:] == 0)  # unused slots carry nothing
    assert np.abs(J_rpy).max() > 1.0  # metres per radian: the Jacobians are not trivially zero


def _hessians(adj, graph_a, graph_b, est):
    values = adj.values_of(est)
    order, _ = adj.ordering()
    Na, ea = graph_a.linearize(values).hessian(order)
    Nb, eb = graph_b.linearize(values).hessian(order)
    return Na, ea, Nb, eb


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_block_factors_linearise_like_the_custom_factors(assoc, kernel):
    """The block core's linearised system equals the reference's (one CustomFactor per pair with
    the robust kernel) at the point its IRLS weights come from: information matrix and
    gradient to 1e-9 of their largest entry, every variable free and with the trajectory held."""
    adj, patches, corr, sums = assoc
    adj.cfg.solver.robust_kernel = kernel
    try:
        est = _random_estimate(adj, seed=17)
        sigmas = adj.base_sigmas(patches, corr)
        u = adj.residuals(sums, est) / sigmas
        assert np.mean(np.abs(u) > adj.cfg.solver.robust_k) > 0.2  # the kernel is at work
        mask = np.ones(len(corr), bool)
        mask[::5] = False  # a subset, as the inlier refit has it
        for free in (True, False):
            adj.trajectory_free = free
            blocks = adj.observation_blocks(sums, sigmas, est, mask)
            custom = [f for f, keep in zip(adj.observation_factors(sums, sigmas, est), mask)
                      if keep]
            assert len(blocks) < len(custom) / 4  # fewer Python callbacks (134 for 640 here)
            Na, ea, Nb, eb = _hessians(adj, adj._graph(blocks), adj._graph(custom), est)
            assert Na.shape == Nb.shape and np.abs(Nb).max() > 0
            np.testing.assert_allclose(Na, Nb, rtol=0, atol=1e-9 * np.abs(Nb).max())
            np.testing.assert_allclose(ea, eb, rtol=0, atol=1e-9 * np.abs(eb).max())
    finally:
        adj.trajectory_free = True
        adj.cfg.solver.robust_kernel = "huber"


def test_clique_covariance_equals_the_dense_inverse(assoc):
    """Covariance blocks from the Bayes tree (graphcal.covariance) against inv(N): every node's
    diagonal block, every consecutive pair and the boresight, to 1e-9 relative; and the
    boresight block against gtsam.Marginals."""
    from graphcal.adjustment import variable_key
    from graphcal.covariance import CliqueCovariance, fill_reducing_ordering

    adj, patches, corr, sums = assoc
    est = _random_estimate(adj, seed=19)
    graph = adj._graph(adj.prior_factors(), adj.observation_blocks(
        sums, adj.base_sigmas(patches, corr), est))
    values = adj.values_of(est)
    order, blocks = adj.ordering()
    lin = graph.linearize(values)
    Q = np.linalg.inv(lin.hessian(order)[0])
    dims = {variable_key(k, i): d for k, i, _, d in blocks}
    tree = lin.eliminateMultifrontal(fill_reducing_ordering(lin, [rpy_key(0)]))
    cov = CliqueCovariance(tree, dims)
    col = {variable_key(k, i): c for k, i, c, _ in blocks}
    n_nodes = int(adj.node_offset[-1])
    pairs = [(node_key(g), node_key(g)) for g in range(n_nodes)]
    pairs += [(node_key(g), node_key(g + 1)) for g in range(n_nodes - 1)
              if g + 1 not in adj.node_offset]
    pairs += [(rpy_key(0), rpy_key(0)), (rpy_key(0), node_key(0))]
    for a, b in pairs:
        dense = Q[col[a]:col[a] + dims[a], col[b]:col[b] + dims[b]]
        scale = np.sqrt(np.outer(np.diag(Q)[col[a]:col[a] + dims[a]],
                                 np.diag(Q)[col[b]:col[b] + dims[b]]))
        np.testing.assert_allclose(cov.block(a, b), dense, rtol=0, atol=1e-9 * scale.max())
    marginal = gtsam.Marginals(graph, values).marginalCovariance(rpy_key(0))
    np.testing.assert_allclose(cov.block(rpy_key(0)), marginal, rtol=1e-8)


@pytest.mark.parametrize("sorted_keys", [True, False])
def test_slot_sums_equal_the_sums_point_by_point(monkeypatch, sorted_keys):
    """The per-slot sums, formed as runs of columns chunk by chunk, equal each point added into
    slots key (weight 1 - alpha) and key + 1 (weight alpha) one at a time, keys in order or not,
    a slot's points split across chunks."""
    import graphcal.factors as factors

    monkeypatch.setattr(factors, "_SLOT_CHUNK", 64)
    rng = np.random.default_rng(3)
    n, size = 1_000, 120
    key = np.sort(rng.integers(0, size - 1, n))
    if not sorted_keys:
        key = rng.permutation(key)
    alpha = rng.uniform(0, 1, n)
    R = rng.normal(size=(n, 3, 3)).astype(np.float32)
    u = rng.normal(0, 20, (n, 3))
    T, b, W = factors._slot_sums(key, alpha, R, u, size)
    T_ref, b_ref, W_ref = np.zeros((size, 3, 3, 3)), np.zeros((size, 3, 3)), np.zeros(size)
    R64 = R.astype(np.float64)
    for slot, w in ((key, 1.0 - alpha), (key + 1, alpha)):
        np.add.at(T_ref, slot, w[:, None, None, None] * R64[:, :, :, None] * u[:, None, None, :])
        np.add.at(b_ref, slot, w[:, None, None] * R64)
        np.add.at(W_ref, slot, w)
    np.testing.assert_allclose(T, T_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(b, b_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(W, W_ref, rtol=0, atol=1e-12)
