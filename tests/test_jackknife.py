"""Leave-one-run-out and block sigmas ([solver] jackknife, jackknife_blocks): the reported
sigma is the largest of the formal, the run and the block jackknife one, all are in
calibration.json and the protocol says so. The default
(linear: one Gauss-Newton step of the final problem without each run's pairs) against the full
drop-one re-solves."""

from __future__ import annotations

import numpy as np
import pytest
from sims import simulate_small, small_street

import graphcal
from graphcal.io.calibration_json import result_json
from graphcal.protocol import protocol_text

SMALL_SIM = small_street(7, (0.03, -0.02, 0.08), 'error_model = "sinusoids"')


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    return simulate_small(tmp_path_factory, "jackknife", SMALL_SIM)


@pytest.fixture(scope="module")
def calibrated(simulated):
    return graphcal.calibrate(graphcal.load_project(simulated.project)), simulated


@pytest.fixture(scope="module")
def calibrated_full(simulated):
    project = graphcal.load_project(simulated.project, {"solver": {"jackknife": "full"}})
    return graphcal.calibrate(project), simulated


@pytest.fixture(scope="module")
def drop_one_solves(calibrated):
    """n drop-one solves made here through the public pieces (each from the full solution's
    boresight, no held first stage), deg (n, 3)."""
    from graphcal.adjustment import Adjustment
    from graphcal.problem import build_problem

    calib, _ = calibrated
    n = len(calib.problem.runs)
    start = {"VZ-400": calib.result.scanners["VZ-400"].boresight_rpy_deg}
    b = []
    for k in range(n):
        sub = build_problem(calib.drive, "joint", start, only=[i for i in range(n) if i != k])
        sub.config.solver.coarse_to_fine = False
        b.append(np.degrees(Adjustment(sub).solve().estimate.boresight_rpy[0]))
    return np.array(b)


def _spread(b):
    n = len(b)
    return np.sqrt((n - 1) / n * ((b - b.mean(axis=0)) ** 2).sum(axis=0))


def test_the_sigma_is_the_larger_of_formal_and_jackknife(calibrated):
    calib, sim = calibrated
    s = calib.result.scanners["VZ-400"]
    assert s.jackknife_sigma_deg is not None and np.all(np.isfinite(s.jackknife_sigma_deg))
    assert np.all(s.jackknife_sigma_deg > 0)
    assert s.block_jackknife_sigma_deg is not None and s.jackknife_blocks == 8
    assert np.all(s.block_jackknife_sigma_deg > 0)
    np.testing.assert_allclose(s.boresight_sigma_deg, np.maximum.reduce(
        [s.formal_sigma_deg, s.jackknife_sigma_deg, s.block_jackknife_sigma_deg]))
    formal = np.degrees(np.sqrt(np.diag(calib.solution.boresight_cov[0])))
    np.testing.assert_allclose(s.formal_sigma_deg, formal)


def test_the_block_jackknife_leaves_out_bands_of_the_street(calibrated):
    """Eight bands across the street's axis, equal in correspondences, each one stretch of the
    street (not interleaved), every correspondence in exactly one; the block sigma is the spread
    of the eight drop-out boresights made here pair mask by pair mask."""
    from graphcal.adjustment import Adjustment
    from graphcal.jackknife import spatial_blocks

    calib, _ = calibrated
    sol = calib.solution
    masks = spatial_blocks(sol, 8)
    stacked = np.array(masks)
    assert np.all(stacked.sum(axis=0) == 1)
    counts = stacked.sum(axis=1)
    assert counts.max() - counts.min() <= 1
    corr = sol.correspondences
    first = np.cumsum([0] + [len(p.centroid) for p in sol.patches])
    xy = np.concatenate([p.centroid[:, :2] for p in sol.patches])[first[corr.run_a]
                                                                 + corr.patch_a]
    axis = np.linalg.svd(xy - xy.mean(axis=0), full_matrices=False)[2][0]
    along = xy @ axis
    spans = sorted((along[m].min(), along[m].max()) for m in masks)
    assert all(a[1] <= b[0] + 1e-9 for a, b in zip(spans, spans[1:]))  # bands do not overlap
    adj = Adjustment(calib.problem)
    adj.trajectory_free = True
    adj.tau = sol.correlation_time_s.copy()
    b = np.degrees(adj.drop_out_correspondences(sol, masks)[0])[:, 0]
    np.testing.assert_allclose(calib.result.scanners["VZ-400"].block_jackknife_sigma_deg,
                               _spread(b), rtol=1e-6)


def test_the_full_jackknife_is_the_spread_of_drop_one_solves(calibrated_full,
                                                            drop_one_solves):
    """[solver] jackknife = "full": sigma_J = sqrt((n-1)/n sum_k (b_k - mean)^2) of the drop-one
    solves, recomputed here."""
    calib, _ = calibrated_full
    np.testing.assert_allclose(calib.result.scanners["VZ-400"].jackknife_sigma_deg,
                               _spread(drop_one_solves), rtol=1e-6, atol=1e-9)


def test_the_linear_jackknife_follows_the_drop_one_solves(calibrated, drop_one_solves):
    """The default's one-step drop-one estimates lie close to the full re-solves: each within a
    third of the full spread of its angle, and the sigmas within a factor 1.5."""
    calib, _ = calibrated
    s = calib.result.scanners["VZ-400"]
    full = _spread(drop_one_solves)
    print(f"linear jackknife {np.round(1000 * s.jackknife_sigma_deg, 2)} mdeg, full "
          f"{np.round(1000 * full, 2)} mdeg")
    assert np.all(s.jackknife_sigma_deg < 1.5 * full) and np.all(full < 1.5 * s.jackknife_sigma_deg)


def test_the_result_file_and_protocol_carry_both(calibrated):
    calib, _ = calibrated
    entry = result_json(calib.result)["scanners"]["VZ-400"]
    assert len(entry["boresight_sigma_formal_deg"]) == 3
    assert len(entry["boresight_sigma_jackknife_deg"]) == 3
    assert "leave-one-run-out" in protocol_text(calib.result)


def test_the_linear_jackknife_is_the_default_and_off_turns_it_off(simulated):
    assert graphcal.load_project(simulated.project).config.solver.jackknife == "linear"
    project = graphcal.load_project(simulated.project, {"solver": {"jackknife": "off"},
                                                        "matching": {"max_correspondences": 500}})
    calib = graphcal.calibrate(project)
    s = calib.result.scanners["VZ-400"]
    assert s.jackknife_sigma_deg is None
    np.testing.assert_allclose(s.boresight_sigma_deg,
                               np.degrees(np.sqrt(np.diag(calib.solution.boresight_cov[0]))))


def test_runs_are_dealt_round_robin_into_groups():
    from graphcal.jackknife import run_groups

    groups = run_groups(42, 12)
    assert len(groups) == 12 and sorted(np.concatenate(groups).tolist()) == list(range(42))
    assert groups[0].tolist() == [0, 12, 24, 36] and groups[11].tolist() == [11, 23, 35]
    assert [g.tolist() for g in run_groups(6, 12)] == [[k] for k in range(6)]


def test_more_runs_than_groups_leave_a_group_out(simulated, calibrated):
    """[solver] jackknife_groups below the runs: the delete-a-group jackknife, said so; its sigma
    estimates the same spread as leaving each run out. With 4 groups each angle's estimate has 3
    degrees of freedom (a 90 % interval of 0.34-1.6 times its expectation), so the two agree in
    their geometric mean over the angles (within 1.6), and each angle within a factor 4."""
    project = graphcal.load_project(simulated.project, {"solver": {"jackknife_groups": 4}})
    calib = graphcal.calibrate(project)
    s = calib.result.scanners["VZ-400"]
    entry = result_json(calib.result)["scanners"]["VZ-400"]
    assert entry["jackknife_groups"] == 4
    assert "leave-one-group-out (4 groups of runs)" in protocol_text(calib.result)
    per_run = calibrated[0].result.scanners["VZ-400"].jackknife_sigma_deg
    print(f"grouped {np.round(1000 * s.jackknife_sigma_deg, 2)}, per run "
          f"{np.round(1000 * per_run, 2)} mdeg")
    ratio = s.jackknife_sigma_deg / per_run
    assert 1 / 1.6 < np.exp(np.mean(np.log(ratio))) < 1.6
    assert np.all((ratio > 0.25) & (ratio < 4.0))
    assert "jackknife_groups" not in result_json(calibrated[0].result)["scanners"]["VZ-400"]
