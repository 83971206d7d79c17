"""The adjustment (graphcal.adjustment) on synthetic drives with known truth (tests/scene.py)."""

from __future__ import annotations


import numpy as np
import pytest

import graphcal.adjustment as adjustment
from graphcal.adjustment import (BLOCK_MAX_NODES, Adjustment, ChainLink, LinearResiduals,
                                 NodePrior, PriorRows, Problem, ScannerSetup, extrapolated_limit)
from graphcal.config import parse_config
from graphcal.errors import SolverError
from graphcal.model import RunGeometry
from graphcal.observability import observability
from graphcal.result import PRIOR_COMPONENTS

from linear_blocks import assert_linear_blocks_match, moved_estimate
from scene import LEVER, make_drive

MAX_CORR = 1500  # observations per iteration: keeps each solve at a few seconds


def _config(**solver):
    return parse_config({"trajectory": {"path": "x"},
                         "scanner": [{"name": "s", "lever_arm_m": list(LEVER), "runs": ["a"]}],
                         "matching": {"max_correspondences": MAX_CORR},
                         "solver": {"correlation_time_s": 15.0, **solver}})


def _priors(runs):
    c = np.diag(np.r_[np.radians([0.004, 0.004, 0.01]) ** 2, [0.01 ** 2] * 3])
    return [NodePrior(np.repeat(c[None], len(r.node_times), 0)) for r in runs]


def _solve(runs, rpy=np.zeros(3), estimate_trajectory=True, estimate_boresight=True, **solver):
    prob = Problem(runs, [ScannerSetup("s", np.asarray(rpy, float).copy(), LEVER.copy(),
                                       estimate_boresight=estimate_boresight)],
                   _priors(runs), _config(**solver), estimate_trajectory=estimate_trajectory)
    return Adjustment(prob).solve()


def _pos_errors(drive, sol):
    """Per run (K, 3) position error at the nodes before (nav) and after the corrections.

    make_drive: p_true = p_nav + e, and the model's corrected position is p_nav + d, so the
    remaining error is e - d.
    """
    before, after = [], []
    for i, r in enumerate(drive.runs):
        e = np.stack([np.interp(r.node_times, drive.error_times[i], drive.nav_error[i][:, k])
                      for k in range(3, 6)], -1)
        before.append(e)
        after.append(e - sol.estimate.nodes[i][:, 3:])
    return before, after


def _rms(parts):
    return float(np.sqrt(np.mean(np.concatenate(parts) ** 2)))


def _sigma_deg(sol):
    return np.degrees(np.sqrt(np.diag(sol.boresight_cov[0])))


@pytest.fixture(scope="module")
def drive():
    return make_drive()  # six runs, both directions, frame angles 90/270/60/240/120/300


@pytest.fixture(scope="module")
def joint(drive):
    return _solve(drive.runs)


@pytest.fixture(scope="module")
def joint_lm(drive):
    return _solve(drive.runs, optimizer="lm")


@pytest.fixture(scope="module")
def joint_custom(drive):
    return _solve(drive.runs, factor_core="custom", covariance="dense")  # the reference


@pytest.fixture(scope="module")
def joint_dense(drive):
    return _solve(drive.runs, covariance="dense")


def test_block_core_agrees_with_the_custom_factors(drive, joint, joint_custom):
    """The solver core (block factors, IRLS weights, sparse covariance) against the reference
    (one CustomFactor per correspondence with the robust kernel, dense inverse), two whole
    solves: the boresight within a tenth of its sigma, node positions within 1 mm, sigmas
    and the observations' variance factor within 2 %; and the core is the faster."""
    diff = np.degrees(joint.estimate.boresight_rpy[0] - joint_custom.estimate.boresight_rpy[0])
    sigma = _sigma_deg(joint_custom)
    nodes = np.concatenate(joint.estimate.nodes) - np.concatenate(joint_custom.estimate.nodes)
    print(f"blocks - custom {diff} deg ({diff / sigma} sigma), nodes {np.abs(nodes[:, 3:]).max()}"
          f" m; variance factor {joint.variance_factor} / {joint_custom.variance_factor}; "
          f"solve {joint.timings['solve']:.1f} / {joint_custom.timings['solve']:.1f} s, "
          f"covariance {joint.timings['covariance']:.1f} / "
          f"{joint_custom.timings['covariance']:.1f} s")
    assert np.all(np.abs(diff) < 0.1 * sigma)
    assert np.abs(nodes[:, 3:]).max() < 1e-3  # as iSAM2 and LM (measured 0.56 mm)
    np.testing.assert_allclose(_sigma_deg(joint), sigma, rtol=0.02)
    assert joint.variance_factor == pytest.approx(joint_custom.variance_factor, rel=0.02)
    assert joint.iterations == joint_custom.iterations
    assert joint.timings["solve"] < joint_custom.timings["solve"]


def test_sparse_covariance_agrees_with_the_dense_inverse(joint, joint_dense):
    """The same factors, the linear algebra alone differs (Bayes-tree blocks against inv(N)):
    boresight to 1e-9 deg, its sigmas and the node sigmas to 1e-6, the variance factor and
    the prior components to 1e-8, relative."""
    np.testing.assert_allclose(np.degrees(joint.estimate.boresight_rpy),
                               np.degrees(joint_dense.estimate.boresight_rpy), rtol=0, atol=1e-9)
    np.testing.assert_allclose(joint.boresight_cov[0], joint_dense.boresight_cov[0], rtol=1e-6)
    np.testing.assert_allclose(joint.boresight_cond_sigma[0], joint_dense.boresight_cond_sigma[0],
                               rtol=1e-6)
    for a, b in zip(joint.node_sigma, joint_dense.node_sigma):
        assert np.all(a > 0)
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert joint.variance_factor == pytest.approx(joint_dense.variance_factor, rel=1e-8)
    np.testing.assert_allclose(joint.prior_variance, joint_dense.prior_variance, rtol=1e-8)
    np.testing.assert_array_equal(joint.correlation_time_s, joint_dense.correlation_time_s)
    assert [h.sigma0 for h in joint.history] == pytest.approx(
        [h.sigma0 for h in joint_dense.history], rel=1e-8)


def test_block_windows_group_rows_without_changing_the_solution(drive, joint):
    """How many nodes a block factor's window spans changes only how the rows are grouped
    into factors (fewer, larger ones at fine node spacing: Adjustment.block_nodes), not the
    least-squares problem: the same boresight to 1e-9 deg, nodes to a micrometre, sigmas to
    1e-6, in the same iterations."""
    prob = Problem(drive.runs, [ScannerSetup("s", np.zeros(3), LEVER.copy())], _priors(drive.runs),
                   _config(), estimate_trajectory=True)
    adj = Adjustment(prob)
    assert adj.block_nodes == 2  # the fewest, at the scene's 2 s nodes
    adj.block_nodes = 6
    wide = adj.solve()
    np.testing.assert_allclose(np.degrees(wide.estimate.boresight_rpy),
                               np.degrees(joint.estimate.boresight_rpy), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.concatenate(wide.estimate.nodes),
                               np.concatenate(joint.estimate.nodes), rtol=0, atol=1e-6)
    np.testing.assert_allclose(wide.boresight_cov[0], joint.boresight_cov[0], rtol=1e-6)
    assert wide.iterations == joint.iterations


def test_block_windows_span_two_usual_steps_and_hold_at_most_eight_nodes(drive):
    """Where the nodes are closer together than usual (0.1 s apart where GNSS is weak) a
    block factor's window still spans at most BLOCK_SECONDS but holds at most BLOCK_MAX_NODES
    nodes; at the usual spacing it holds block_nodes; no window joins two node groups."""
    prob = Problem(drive.runs, [ScannerSetup("s", np.zeros(3), LEVER.copy())], _priors(drive.runs),
                   _config(), estimate_trajectory=True)
    adj = Adjustment(prob)
    fine = np.round(np.arange(22.0, 24.0, 0.1), 6)
    adj.node_times = [np.arange(0.0, 10.0), np.r_[20.0, 21.0, fine, 24.0, 25.0, 26.0]]
    adj.node_step, adj.block_nodes = 1.0, 2
    window = adj.block_windows()
    times = np.concatenate(adj.node_times)
    group = np.repeat([0, 1], [len(t) for t in adj.node_times])
    assert len(window) == len(times) and np.all(np.diff(window) >= 0)
    np.testing.assert_array_equal(window[:10], np.repeat(np.arange(5), 2))  # usual: 2 nodes
    for w in np.unique(window):
        inside = window == w
        assert len(np.unique(group[inside])) == 1
        assert inside.sum() <= BLOCK_MAX_NODES
        assert np.ptp(times[inside]) < 2.0
    sizes = np.bincount(window)
    assert sizes.max() == BLOCK_MAX_NODES  # the fine stretch: 8 nodes a window, not 2
    assert len(sizes) < 5 + (len(adj.node_times[1]) + 1) // 2  # fewer windows than 2 a node


def _joint_blocks(drive):
    """A joint adjustment of ``drive`` at its start: the estimate, the sums in block order and
    their sigmas."""
    prob = Problem(drive.runs, [ScannerSetup("s", np.zeros(3), LEVER.copy())], _priors(drive.runs),
                   _config(), estimate_trajectory=True)
    adj = Adjustment(prob)
    est = adj.initial_estimate()
    patches, corr = adj.associate(est)
    data, corr = adj.sums_in_block_order(patches, corr)
    return adj, est, data, adj.base_sigmas(patches, corr)


def test_linear_blocks_are_the_block_factors_linearised(drive):
    """The solves take the block factors linearised in numpy (no gtsam callback, which
    copies every value of the graph at each call): at a point away from where the robust
    weights were made, their information matrix, information vector and error are the
    block factors' own to 1e-9, relative."""
    adj, est, data, sigmas = _joint_blocks(drive)
    assert_linear_blocks_match(adj, data, sigmas, est, moved_estimate(est, seed=3))


def test_linear_blocks_from_rows_evaluated_once_are_those_evaluated_per_mask(drive):
    """The drop-outs build the blocks of many masks at one estimate from the sums' rows
    evaluated once there (LinearResiduals): the same linear system as evaluating per mask,
    and a moved estimate is evaluated afresh, not taken from the stored rows."""
    adj, est, data, sigmas = _joint_blocks(drive)
    evaluated = LinearResiduals(data, est)
    order, _ = adj.ordering()
    moved = moved_estimate(est, seed=5)
    assert evaluated.holds(est) and not evaluated.holds(moved)
    for drop in (np.arange(len(data)) % 5 == 0, np.arange(len(data)) < len(data) // 3):
        for at in (est, moved):
            values = adj.values_of(at)
            once = adj._graph(adj.linear_observation_blocks(data, sigmas, est, ~drop,
                                                            evaluated)(at))
            fresh = adj._graph(adj.linear_observation_blocks(data, sigmas, est, ~drop)(at))
            info_o, eta_o = once.linearize(values).hessian(order)
            info_f, eta_f = fresh.linearize(values).hessian(order)
            np.testing.assert_array_equal(info_o, info_f)
            np.testing.assert_array_equal(eta_o, eta_f)


def test_joint_recovers_the_boresight(drive, joint):
    err = np.degrees(joint.estimate.boresight_rpy[0] - drive.true_rpy)
    sigma = _sigma_deg(joint)
    print(f"joint error {err} deg, sigma {sigma} deg, {err / sigma} sigma, "
          f"{joint.iterations} iterations, {joint.timings['total']:.1f} s")
    assert abs(err[0]) < 0.005 and abs(err[1]) < 0.005
    assert abs(err[2]) < 0.02
    assert np.all(np.abs(err) < 3 * sigma)
    # the nominal (zero) was far from the truth: the solver moved it
    assert np.all(np.abs(np.degrees(drive.true_rpy)) > 5 * np.abs(err))
    assert joint.residuals_after.std() < 0.2 * joint.residuals_before.std()


def test_joint_trajectory_corrections_improve_positions(drive, joint):
    before, after = _pos_errors(drive, joint)
    rb, ra = _rms(before), _rms(after)
    per_run = [(_rms([b]), _rms([a])) for b, a in zip(before, after)]
    print(f"position rms before {rb * 1e3:.2f} mm, after {ra * 1e3:.2f} mm; per run "
          + ", ".join(f"{b * 1e3:.1f}->{a * 1e3:.1f}" for b, a in per_run))
    assert ra < 0.75 * rb
    for b, a in per_run:  # never worse, run by run
        assert a <= b


def test_isam2_and_lm_agree(joint, joint_lm):
    """Two whole solves, each re-associating on its own path: roll and pitch agree to 0.5
    mdeg; yaw, the weak angle, to a tenth of its sigma (the same graph: test_acceptance)."""
    diff = np.degrees(joint.estimate.boresight_rpy[0] - joint_lm.estimate.boresight_rpy[0])
    print(f"isam2 - lm {diff} deg, yaw sigma {_sigma_deg(joint)[2]:.4f}")
    assert np.all(np.abs(diff[:2]) < 0.0005)
    assert abs(diff[2]) < 0.1 * _sigma_deg(joint)[2]
    nodes = np.concatenate(joint.estimate.nodes) - np.concatenate(joint_lm.estimate.nodes)
    assert np.abs(nodes[:, 3:]).max() < 1e-3


def test_linear_residuals_are_the_residuals_to_first_order(drive):
    """The variance iterations take the residuals of each step from the linearisation: exact
    in the nodes (the small-angle model is linear in them), first order in the boresight."""
    prob = Problem(drive.runs, [ScannerSetup("s", np.zeros(3), LEVER.copy())],
                   _priors(drive.runs), _config())
    adj = Adjustment(prob)
    est = adj.initial_estimate()
    patches, corr = adj.associate(est)
    data, _ = adj.sums_in_block_order(patches, corr)
    at = moved_estimate(est, seed=3)
    linear = LinearResiduals(data, at)
    nodes_only = at.copy()
    for a, b in zip(nodes_only.nodes, moved_estimate(est, seed=4).nodes):
        a[:] = b
    exact = adj.residuals(data, nodes_only)
    assert np.abs(linear.at(nodes_only) - exact).max() < 1e-9 * np.abs(exact).max()
    # a step of 0.1 mdeg in each angle: the dropped curvature is far below the patch noise
    step = nodes_only.copy()
    step.boresight_rpy += np.radians(1e-4)
    gap = np.abs(linear.at(step) - adj.residuals(data, step)).max()
    moved = np.abs(adj.residuals(data, step) - exact).max()
    print(f"first-order gap {gap * 1e6:.3f} um for a step moving residuals {moved * 1e3:.3f} mm")
    assert gap < 1e-6 and gap < 0.01 * moved


def test_boresight_only_sigma_is_far_too_small(drive):
    """The design's warning: with the trajectory held, the formal sigma ignores the nav errors.

    Both modes with the same fixed a-priori observation weights (no variance estimation), so
    their formal sigmas are comparable.
    """
    bo = _solve(drive.runs, estimate_trajectory=False, estimate_variance=False)
    jt = _solve(drive.runs, estimate_variance=False)
    s_bo, s_jt = _sigma_deg(bo), _sigma_deg(jt)
    err_bo = np.degrees(bo.estimate.boresight_rpy[0] - drive.true_rpy)
    err_jt = np.degrees(jt.estimate.boresight_rpy[0] - drive.true_rpy)
    print(f"boresight-only error {err_bo} sigma {s_bo}; joint error {err_jt} sigma {s_jt} (deg)")
    assert np.all(bo.node_sigma[0] == 0)
    assert np.all(s_bo < s_jt)
    assert s_bo[2] < s_jt[2] / 5  # yaw: the angle that trades with the trajectory
    # its real error exceeds its own formal sigma many times over, and the joint's error
    assert np.max(np.abs(err_bo) / s_bo) > 4
    # larger than the joint error (measured 1.9x to 2.4x as the solver changed)
    assert np.abs(err_bo[:2]).max() > 1.5 * np.abs(err_jt[:2]).max()
    # residuals: the nav errors stay in them
    assert bo.residuals_after.std() > 5 * jt.residuals_after.std()
    # what the result reports: the held navigation's stated errors counted too, which covers
    held = np.degrees(np.sqrt(np.diag(bo.boresight_cov[0] + bo.held_navigation_cov[0])))
    print(f"boresight-only sigma with the held navigation {held} deg")
    assert np.all(np.abs(err_bo) <= 3 * held)
    assert np.all(held > 3 * s_bo)
    assert jt.held_navigation_cov is None  # the joint estimates the trajectory instead


def test_one_driving_direction_flags_roll(joint):
    one_way = make_drive(directions=[1, 1, 1], frame_angles=(90, 60, 120), step_deg=1.0)
    sol = _solve(one_way.runs)
    prior = _config().solver.boresight_prior_sigma_deg
    sigma, sigma_normal = _sigma_deg(sol), _sigma_deg(joint)
    verdict = {o.angle: o.verdict for o in observability(
        sigma, np.degrees(sol.boresight_cond_sigma[0]), prior, "joint")}
    normal = {o.angle: o.verdict for o in observability(
        sigma_normal, np.degrees(joint.boresight_cond_sigma[0]), prior, "joint")}
    print(f"one direction: sigma {sigma} deg, verdicts {verdict}; six runs: sigma {sigma_normal}, "
          f"verdicts {normal}")
    assert "not determined" not in normal.values()
    assert sigma[0] > 10 * sigma_normal[0]
    assert verdict["roll"] != "determined"


def test_strip_mode_holds_the_boresight(drive):
    sol = _solve(drive.runs, rpy=drive.true_rpy, estimate_boresight=False)
    assert np.array_equal(sol.estimate.boresight_rpy[0], drive.true_rpy)
    assert np.all(sol.boresight_cov[0] == 0)
    assert all(np.array_equal(h.boresight_rpy[0], drive.true_rpy) for h in sol.history)
    before, after = _pos_errors(drive, sol)
    rb, ra = _rms(before), _rms(after)
    print(f"strip: position rms before {rb * 1e3:.2f} mm, after {ra * 1e3:.2f} mm")
    assert ra < 0.75 * rb


def test_no_correspondences_is_a_solver_error():
    d = make_drive(frame_angles=(90, 270), step_deg=1.0, line_rate=20.0)
    r = d.runs[1]
    far = RunGeometry(r.name, r.group, r.scanner, r.t, r.u, r.p_nav + [0.0, 500.0, 0.0], r.R_nav,
                      r.node_times)
    with pytest.raises(SolverError, match="correspondences"):
        _solve([d.runs[0], far])
    # the same runs in place do overlap: it is the separation that failed
    prob = Problem(d.runs, [ScannerSetup("s", np.zeros(3), LEVER.copy())], _priors(d.runs),
                   _config())
    adj = Adjustment(prob)
    assert len(adj.associate(adj.initial_estimate())[1]) >= 10


def test_lever_arm_estimated_from_a_wrong_nominal(drive):
    """Horizontal lever-arm components come back from 3 cm off; the vertical one stays near its
    prior (it trades with the nodes' vertical shifts) and its sigma says so."""
    wrong = LEVER + np.array([0.03, -0.02, 0.02])
    prob = Problem(drive.runs, [ScannerSetup("s", np.zeros(3), wrong, estimate_lever_arm=True)],
                   _priors(drive.runs), _config(estimate_lever_arm=True))
    sol = Adjustment(prob).solve()
    err = sol.estimate.lever_arm[0] - LEVER
    sigma = np.sqrt(np.diag(sol.lever_cov[0]))
    print("lever error", err, "sigma", sigma)
    assert np.all(np.abs(err[:2]) < 0.005) and np.all(np.abs(err[:2]) < 3 * sigma[:2] + 1e-3)
    assert sigma[2] > 5 * sigma[:2].max()  # vertical: not determined by the patches
    assert np.all(np.abs(np.degrees(sol.estimate.boresight_rpy[0] - drive.true_rpy)[:2]) < 0.005)


def test_chain_log_determinant_is_that_of_its_dense_information():
    """PriorRows.log_det_information (the evidence's prior term) against slogdet of A^T A / v."""
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.5, 1.5, 7))
    whitening = np.linalg.inv(np.linalg.cholesky(
        np.stack([np.cov(rng.normal(size=(6, 20))) for _ in times])))
    rows = PriorRows.chain(4, times, whitening, np.array([2.0, 5.0, 15.0, 60.0, 240.0]))
    variance = np.array([1.0, 0.5, 2.0, 0.3, 1.7])
    A = Adjustment._dense_rows(rows, 6 * (4 + len(times)))[:, 24:]
    _, expected = np.linalg.slogdet((A.T / variance[rows.component]) @ A)
    assert rows.log_det_information(variance) == pytest.approx(expected, rel=1e-10)


def test_runs_chained_in_time_are_one_gauss_markov_process_of_the_position():
    """[solver] chain_runs: the second run's chain continues from the first run's last node.
    The two runs' rows together are then the stationary first-order Gauss-Markov process of the
    position across the gap between them (covariance sigma^2 exp(-|dt| / tau) between any two
    nodes, either run), the attitude of the second run independent of the first's; and the
    log-determinant (the evidence's prior term) is still that of the dense information."""
    sigma = np.array([1e-4, 2e-4, 3e-4, 0.02, 0.03, 0.05])  # roll, pitch, heading, E, N, U
    tau = np.array([60.0, 60.0, 15.0, 40.0, 240.0])  # tilt, heading, along, cross, vertical
    first, second = np.arange(0.0, 5.0), np.arange(13.0, 19.0)  # an 8 s turn between
    # heading east (along = east, cross = -north): whitening of a level vehicle, see node_priors
    R = np.diag([1.0, -1.0, -1.0])
    Q = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    W = np.zeros((6, 6))
    W[:3, :3] = R.T / sigma[:3, None]
    W[3:, 3:] = Q / sigma[None, 3:]
    rows_a = PriorRows.chain(0, first, np.tile(W, (5, 1, 1)), tau)
    link = ChainLink(4, float(first[-1]), W)
    rows_b = PriorRows.chain(5, second, np.tile(W, (6, 1, 1)), tau, before=link)
    A = np.vstack([Adjustment._dense_rows(r, 66) for r in (rows_a, rows_b)])
    cov = np.linalg.inv(A.T @ A).reshape(11, 6, 11, 6)
    t = np.r_[first, second]
    dt = np.abs(t[:, None] - t[None, :])
    # east is along-track (tau 15 s), north cross-track (40 s), up vertical (240 s)
    for axis, tau_axis in ((3, 15.0), (4, 40.0), (5, 240.0)):
        np.testing.assert_allclose(cov[:, axis, :, axis],
                                   sigma[axis] ** 2 * np.exp(-dt / tau_axis), rtol=1e-9)
    np.testing.assert_allclose(cov[:5, :3, 5:, :3], 0.0, atol=1e-18)  # attitude starts afresh
    np.testing.assert_allclose(cov[5:, 0, 5:, 0], sigma[0] ** 2 * np.exp(-dt[5:, 5:] / 60.0),
                               rtol=1e-9)
    variance = np.array([1.0, 0.5, 2.0, 0.3, 1.7])
    rows = [rows_a, rows_b]
    scaled = np.vstack([Adjustment._dense_rows(r, 66) / np.sqrt(variance[r.component])[:, None]
                        for r in rows])
    _, expected = np.linalg.slogdet(scaled.T @ scaled)
    got = sum(r.log_det_information(variance) for r in rows)
    assert got == pytest.approx(expected, rel=1e-10)


def test_chain_runs_links_each_run_to_the_one_before_it_in_time():
    """The problem's preceding groups (by time, whatever their order) reach the rows only with
    [solver] chain_runs: then each later run's first rows pair its first node with the last node
    of the run before it."""
    from graphcal.problem import preceding_groups

    times = [np.arange(20.0, 25.0), np.arange(0.0, 6.0), np.arange(40.0, 44.0)]
    before = preceding_groups(times)
    assert before.tolist() == [1, -1, 0]
    runs = [RunGeometry(f"r{g}", g, 0, t.copy(), np.zeros((len(t), 3)), np.zeros((len(t), 3)),
                        np.repeat(np.eye(3)[None], len(t), 0), t) for g, t in enumerate(times)]
    for chain, expected in ((False, [(0, 0), (5, 5), (11, 11)]), (True, [(10, 0), (5, 5), (4, 11)])):
        prob = Problem(runs, [ScannerSetup("s", np.zeros(3), LEVER.copy())], _priors(runs),
                       _config(chain_runs=chain), preceding_group=before)
        rows = Adjustment(prob).prior_rows()
        assert [tuple(r.nodes[0]) for r in rows] == expected, chain


def test_trajectory_sigmas_linked_across_runs_leave_the_estimate_alone(drive, joint):
    """[solver] trajectory_sigma_linked: the node sigmas come from the prior chained from run to
    run (the navigation's errors one process), wider than the runs apart say, and the estimate
    is the same to the bit (only the covariance is made again)."""
    from graphcal.problem import preceding_groups

    runs = drive.runs
    prob = Problem(runs, [ScannerSetup("s", np.zeros(3), LEVER.copy())], _priors(runs),
                   _config(), preceding_group=preceding_groups([r.node_times for r in runs]))
    linked = Adjustment(prob).solve()
    for a, b in zip(linked.estimate.nodes, joint.estimate.nodes):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(linked.estimate.boresight_rpy, joint.estimate.boresight_rpy)
    np.testing.assert_array_equal(linked.boresight_cov[0], joint.boresight_cov[0])
    wide = np.sqrt(np.mean(np.concatenate(linked.node_sigma)[:, 3:] ** 2, axis=0))
    apart = np.sqrt(np.mean(np.concatenate(joint.node_sigma)[:, 3:] ** 2, axis=0))
    print("node position sigma E/N/U linked", wide, "apart", apart)
    assert np.all(wide > apart), (wide, apart)


def test_extrapolated_limit_of_geometric_steps():
    """Components whose steps shrink geometrically go to their limit in one extrapolation; a
    component whose steps grew, turned, vanished, changed their rate or decay slower than the
    bound stays where the last step left it."""
    limit = np.array([0.0, 1.0, -2.0, 0.5, 0.3, 0.0])
    rate = np.array([0.3, 0.75, 0.5, 1.5, -0.5, 0.9])
    first = np.array([1.0, -0.4, 0.8, 0.1, 0.2, 0.5])
    u = [limit - first * rate**k / (1.0 - rate) for k in range(4)]
    got = extrapolated_limit(*u)
    assert got[:3] == pytest.approx(limit[:3], abs=1e-12)
    assert got[3:] == pytest.approx(u[3][3:], abs=1e-12)  # grew, turned, beyond 0.8
    assert extrapolated_limit(*[u[0]] * 4) == pytest.approx(u[0])  # no step: nothing to extend
    jump = [u[0] - 5.0 * first, *u[1:]]  # the first step no part of the decay: rates disagree
    assert extrapolated_limit(*jump)[:3] == pytest.approx(u[3][:3], abs=1e-12)


def test_extrapolated_variance_components_settle_where_the_plain_steps_do(monkeypatch):
    """The extrapolation changes how fast the Foerstner iteration settles, never where: on a
    joint's last linearised system, from components far off (the prior at 1/20, the
    observations at 20x), the iteration with it (which here extrapolates some components) and
    without it end at the same components, the extrapolated one in no more steps. (The synthetic
    drives settle within five steps, too few to gain from it: the city's first iteration, 12
    steps at a rate of 0.75, is where it pays.)"""
    calls = []
    iterate = Adjustment._variance_iteration
    monkeypatch.setattr(Adjustment, "_variance_iteration",
                        lambda self, *a, **k: calls.append((self, a, k)) or iterate(self, *a, **k))
    _solve(make_drive(node_interval=0.5).runs)
    adj, (system, linear, sigmas, inliers, est, prior), _ = [c for c in calls if not c[2]][-1]
    monkeypatch.undo()
    steps, moved = [], []
    solve, extrapolate = type(system).solve, adjustment.extrapolated_limit
    monkeypatch.setattr(type(system), "solve",
                        lambda self, *a: steps.append(1) or solve(self, *a))

    def settle(limit):
        monkeypatch.setattr(adjustment, "extrapolated_limit", limit)
        steps.clear()
        f, comps, _, _ = adj._variance_iteration(system, linear, sigmas, inliers, est,
                                                 0.05 * prior, 20.0)
        return f, comps, len(steps)

    def counted(*u):
        out = extrapolate(*u)
        moved.append(int(np.sum(out != u[-1])))
        return out

    f_fast, comps_fast, n_fast = settle(counted)
    f_plain, comps_plain, n_plain = settle(lambda *u: u[-1])
    print(f"steps: {n_fast} extrapolated ({moved} components moved), {n_plain} plain")
    assert sum(moved) > 0 and n_fast <= n_plain
    assert np.log(comps_fast / comps_plain) == pytest.approx(0.0, abs=0.05)
    assert np.log(f_fast / f_plain) == pytest.approx(0.0, abs=0.05)
    assert abs(np.log(f_fast / 20.0)) > 2.0  # it left the start


@pytest.mark.parametrize("periods, fast", [((3.0, 5.0), True), ((400.0, 800.0), False)])
def test_the_evidence_tells_fast_navigation_errors_from_slow_ones(periods, fast):
    """The correlation time of the cross-track and vertical prior comes from the data: errors
    of 3-5 s periods choose a short one (2 or 5 s), errors of 400-800 s (a constant and a slope
    per run) a long one (60 s or more), whatever the configured start (15 s)."""
    drive = make_drive(error_periods_s=periods, node_interval=1.0, seed=4)
    sol = _solve(drive.runs)
    tau = dict(zip(PRIOR_COMPONENTS, sol.correlation_time_s))
    print(f"periods {periods}: correlation times {tau}")
    for name in ("cross", "vertical"):
        assert (tau[name] <= 5.0) if fast else (tau[name] >= 60.0)
    assert tau["along"] == tau["tilt"] == tau["heading"] == 15.0  # not chosen by default


def test_a_world_fixed_position_error_costs_the_same_through_a_u_turn():
    """The position channels are along- and cross-track of the vehicle: the chain's increments
    compare two nodes in the later node's channels, so a navigation error fixed in the world
    (a GNSS bias) is as likely through a U-turn as on a straight. In each node's own channels
    the turn made it a jump from +along to -along: the prior fought the error, and a spinning
    lidar's forward lever arm, which an along-track offset mimics, took the difference."""
    from graphcal.adjustment import PriorRows
    from graphcal.problem import node_priors
    from graphcal.trajectory import LocalTrajectory

    def cost(heading_deg: np.ndarray) -> float:
        time = np.linspace(0.0, 20.0, 401)
        yaw = np.radians(np.interp(time, np.linspace(0.0, 20.0, len(heading_deg)), heading_deg))
        R = np.zeros((len(time), 3, 3))  # body to local ENU, x forward
        R[:, 0, 0], R[:, 1, 0] = np.cos(yaw), np.sin(yaw)
        R[:, 0, 1], R[:, 1, 1] = np.sin(yaw), -np.cos(yaw)
        R[:, 2, 2] = -1.0
        local = LocalTrajectory(time, np.zeros((len(time), 3)), R)
        nodes = np.arange(0.0, 20.5, 1.0)
        prior = node_priors(local, None, nodes, [0.02, 0.02, 0.03], [0.005, 0.005, 0.015])
        rows = PriorRows.chain(0, nodes, prior.whitening, 15.0, prior.whitening_previous)
        v = np.zeros((len(nodes), 6))
        v[:, 3:] = [0.03, -0.02, 0.01]  # the same offset in east, north, up at every node
        e = np.einsum("lc,lc->l", rows.coef, v.ravel()[rows.columns()])
        return float(e @ e)

    straight = cost(np.array([90.0, 90.0]))
    u_turn = cost(np.array([90.0, 90.0, 90.0, 270.0, 270.0, 270.0]))
    assert u_turn == pytest.approx(straight, rel=1e-9)


@pytest.mark.parametrize("high", [40, 2**40])
def test_row_groups_are_numpys_distinct_rows(high):
    """Rows grouped as mixed-radix numbers, or compared as records where their spans are too
    wide for one int64, are np.unique's distinct rows in its order; each group's distinct
    node values (the -1 of an empty slot left out) are those of its rows."""
    from graphcal.adjustment import _distinct_per_group, _row_groups

    rng = np.random.default_rng(4)
    key = rng.integers(-1, high, (3_000, 3))
    key[::7] = key[3::7][: len(key[::7])]  # repeated rows
    expected = np.unique(key, axis=0, return_inverse=True)[1].ravel()
    group = _row_groups(key)
    assert np.array_equal(group, expected)
    n = int(group.max()) + 1
    values = rng.integers(-1, 30, (3_000, 4))
    got = _distinct_per_group(group, values, n)
    assert len(got) == n
    for g in (0, n // 2, n - 1):
        rows = values[group == g]
        assert np.array_equal(got[g], np.unique(rows[rows >= 0]))


def test_patches_on_several_cores_are_those_made_one_run_after_another(drive, monkeypatch):
    """The association's runs side by side on threads give the same patches to the bit as one
    after the other, in run order; as many threads as the cores and SHOTS_IN_FLIGHT allow."""
    from concurrent.futures import ThreadPoolExecutor

    import graphcal.adjustment as adjustment
    from graphcal.model import Estimate

    cfg = _config().patches
    rng = np.random.default_rng(9)
    est = Estimate(np.radians([[0.02, -0.01, 0.05]]), LEVER[None].copy(),
                   [np.c_[rng.normal(0, 1e-4, (len(r.node_times), 3)),
                          rng.normal(0, 0.02, (len(r.node_times), 3))] for r in drive.runs])
    monkeypatch.setattr(adjustment, "_cores", lambda: 3)
    threaded = adjustment.run_patches(drive.runs, est, cfg)
    used = []
    monkeypatch.setattr(adjustment, "ThreadPoolExecutor",
                        lambda n: used.append(n) or ThreadPoolExecutor(n))
    longest = max(len(r) for r in drive.runs)
    monkeypatch.setattr(adjustment, "SHOTS_IN_FLIGHT", 2 * longest)  # two runs fit, not three
    adjustment.run_patches(drive.runs, est, cfg)
    monkeypatch.setattr(adjustment, "SHOTS_IN_FLIGHT", longest)  # one run at a time
    adjustment.run_patches(drive.runs, est, cfg)
    assert used == [2]
    monkeypatch.setattr(adjustment, "_cores", lambda: 1)
    serial = adjustment.run_patches(drive.runs, est, cfg)
    assert [p.run for p in threaded] == list(range(len(drive.runs)))
    for a, b in zip(threaded, serial, strict=True):
        assert len(a) > 50
        for name in ("key", "centroid", "normal", "sample", "sample_mask"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
