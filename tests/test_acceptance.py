"""Acceptance on the simulator's configs: what graphcal promises a surveyor, measured against truth.

Slow-ish (a full demo drive is simulated and calibrated); figures are printed with -s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from graphcal.adjustment import Adjustment
from graphcal.config import load_project
from graphcal.evaluation import compare_to_truth
from graphcal.pipeline import calibrate
from graphcal.simulate.config import load_simulation_config
from graphcal.simulate.run import simulate

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


_CALIBRATED: dict[tuple[Path, str, str], tuple] = {}


def run(config: str, tmp: Path, mode: str = "joint"):
    """Simulate ``config`` once and calibrate it once per mode (several tests share the result)."""
    key = (tmp, config, mode)
    if key not in _CALIBRATED:
        data = tmp / config
        if not (data / "project.toml").exists():
            simulate(load_simulation_config(CONFIGS / f"{config}.toml"), data)
        calib = calibrate(load_project(data / "project.toml"), mode)
        _CALIBRATED[key] = calib, compare_to_truth(calib, data / "truth.json")
    return _CALIBRATED[key]


@pytest.fixture(scope="module")
def sims(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("acceptance")


def test_demo_recovers_the_boresight_within_its_sigma(sims):
    calib, cmp = run("demo", sims)
    err = cmp.boresight_error_deg["VZ-400"]
    print("demo error", err, "sigma ratio", cmp.sigma_ratio["VZ-400"],
          "trajectory", cmp.trajectory_rms_before_m, "->", cmp.trajectory_rms_after_m)
    assert np.all(np.abs(err[:2]) <= 0.005), err
    assert abs(err[2]) <= 0.02, err
    assert np.all(cmp.sigma_ratio["VZ-400"] <= 3.0), cmp.sigma_ratio
    # where GNSS was good the corrected trajectory is no worse than the navigation solution
    assert cmp.trajectory_rms_after_m <= cmp.trajectory_rms_before_m
    assert calib.result.residual_std_after_m < 0.25 * calib.result.residual_std_before_m
    # batch Levenberg-Marquardt on the same final graph agrees with iSAM2
    lm = Adjustment(calib.problem).batch_estimate(calib.solution)
    gap = np.degrees(np.abs(calib.solution.estimate.boresight_rpy[0] - lm.boresight_rpy[0]))
    print("iSAM2 - LM [deg]", gap)
    assert np.all(gap < 0.0005), gap
    # both driving directions: no angle is "not determined"
    assert all(o.verdict != "not determined"
               for o in calib.result.scanners["VZ-400"].observability)


def test_corrected_trajectorys_sigma_covers_its_error(sims):
    """smrmsg_adjusted.out's promise: the corrected trajectory's error against the truth, per
    axis over the runs, about within its a-posteriori sigma (measured RMS error / sigma east /
    north / up 0.94 / 0.35 / 0.13, the prior linked across runs; 1.29 / 0.50 / 0.27 apart; over
    the 42-drive matrix 1.15 / 1.10 / 0.98), and that sigma below the navigation's smrmsg
    (2 / 2 / 3 cm) where the patches see the trajectory."""
    calib, cmp = run("demo", sims)
    z = np.array([r.z_after for r in cmp.runs])
    sigma = np.array([r.sigma_after_m for r in cmp.runs])
    print("demo trajectory error / sigma E/N/U", np.sqrt(np.mean(z**2, axis=0)), "sigma", sigma)
    assert np.all(np.sqrt(np.mean(z**2, axis=0)) < 2.0), z
    assert np.all(sigma < np.sqrt(0.02**2 + 0.02**2 + 0.03**2)), sigma


def test_degenerate_geometry_is_flagged(sims):
    calib, cmp = run("degenerate", sims)
    print("degenerate error", cmp.boresight_error_deg["VZ-400"], "ratio", cmp.sigma_ratio["VZ-400"])
    assert cmp.sigma_ratio["VZ-400"][2] <= 3.0  # yaw is still inside 3 sigma
    assert cmp.good_rms_after_m <= cmp.good_rms_before_m
    roll = calib.result.scanners["VZ-400"].observability[0]
    assert roll.angle == "roll" and roll.verdict == "not determined", roll
    assert any("roll" in w for w in calib.result.warnings)


def test_degenerate_geometry_skips_the_held_first_stage(sims):
    """With the trajectory held, lateral navigation errors between one-way runs pass for a roll
    boresight: that first stage took roll 1.53 deg off. Started from the nominal, the joint stays
    near it (measured -0.052 deg), though the data cannot pin it (see the prior's sigma below)."""
    calib, cmp = run("degenerate", sims)
    assert calib.problem.config.solver.coarse_to_fine is False
    assert [h.stage for h in calib.solution.history] == ["joint"] * len(calib.solution.history)
    assert abs(cmp.boresight_error_deg["VZ-400"][0]) < 0.2, cmp.boresight_error_deg


def test_degenerate_roll_sigma_grows_against_both_directions(sims):
    """The covariance does see the geometry, if far too little: the one-direction drive's roll
    sigma against the two-direction demo's (measured 0.0106 vs 0.0019 deg, 5.5x)."""
    one_way, _ = run("degenerate", sims)
    both, _ = run("demo", sims)
    roll = [np.degrees(np.sqrt(c.solution.boresight_cov[0][0, 0])) for c in (one_way, both)]
    print("roll sigma one direction / both directions [deg]", roll)
    assert roll[0] > 3 * roll[1]


def test_degenerate_roll_reports_the_prior_sigma(sims):
    """Every run one way: the reported roll sigma is the prior's and covers the roll error; the
    covariance's own stays beside it (formal_sigma_deg, and in the verdict's note).

    The covariance does not show the degeneracy: it said 0.011 deg (pitch 0.0045, yaw 0.0102)
    where the roll came out -0.052 deg off (4.7 formal sigma). A roll about the track turns all
    runs alike; what the covariance separates it by is the vehicle's sway, second order. From
    the coarse-to-fine first stage (trajectory held, no longer used on such drives) roll ended
    1.53 deg off with the same 0.011 deg and an RMS only 3 % higher (0.695 against 0.675 mm).
    """
    calib, cmp = run("degenerate", sims)
    sc = calib.result.scanners["VZ-400"]
    prior = calib.problem.config.solver.boresight_prior_sigma_deg
    formal = np.degrees(np.sqrt(np.diag(calib.solution.boresight_cov[0])))
    print("degenerate roll error", cmp.boresight_error_deg["VZ-400"][0], "reported sigma",
          sc.boresight_sigma_deg, "formal", formal)
    assert sc.boresight_sigma_deg[0] == pytest.approx(prior)
    assert cmp.sigma_ratio["VZ-400"][0] <= 3.0
    assert formal[0] < 0.1 * prior  # the covariance alone would have called it determined
    np.testing.assert_allclose(sc.formal_sigma_deg, formal, rtol=1e-12)
    assert f"{formal[0]:.4f} deg" in sc.observability[0].note
    # pitch and yaw keep sigmas of their own: at least the covariance's, far below the prior
    assert np.all(sc.boresight_sigma_deg[1:] >= formal[1:] - 1e-12)
    assert np.all(sc.boresight_sigma_deg[1:] < 0.1 * prior)


def test_weak_gnss_joint_beats_the_seeds_boresight_only(sims):
    _, joint = run("weak_gnss", sims, "joint")
    _, seed = run("weak_gnss", sims, "boresight-only")
    ej, es = np.abs(joint.boresight_error_deg["VZ-400"]), np.abs(seed.boresight_error_deg["VZ-400"])
    print("weak joint", ej, "boresight-only", es)
    assert np.all(ej < es), (ej, es)
    assert np.all(ej <= 0.02), ej
    print("weak segments", joint.weak_rms_before_m, "->", joint.weak_rms_after_m,
          "good", joint.good_rms_before_m, "->", joint.good_rms_after_m)
    assert joint.weak_rms_after_m <= 0.5 * joint.weak_rms_before_m
    assert joint.good_rms_after_m <= joint.good_rms_before_m


def test_boresight_only_sigma_counts_the_held_navigation(sims):
    """The seed's method takes the navigation as exact; its stated errors (smrmsg, the prior
    chain) still move the boresight, and the reported sigma says by how much: it covers the
    error that the data-only sigma puts at many sigmas, and the verdicts name the cause."""
    calib, cmp = run("weak_gnss", sims, "boresight-only")
    s = calib.result.scanners["VZ-400"]
    ratio = np.abs(cmp.boresight_error_deg["VZ-400"]) / s.formal_sigma_deg
    print("boresight-only error", cmp.boresight_error_deg["VZ-400"], "sigma",
          s.boresight_sigma_deg, "data alone", s.formal_sigma_deg, "error / data-alone", ratio)
    assert np.all(cmp.sigma_ratio["VZ-400"] <= 3.0), cmp.sigma_ratio
    assert ratio.max() > 3.0  # what the data-only sigma claimed
    assert all(o.verdict != "determined" and "navigation" in o.note for o in s.observability)


def test_nodes_closer_together_where_gnss_is_weak(sims):
    """By default ([solver] weak_node_interval_s = 0.1) the nodes are 0.1 s apart where the
    smrmsg is raised (above 1.5x its median) and node_interval_s (1 s) elsewhere, 0.125 s where
    the three weak runs overlap (weak_node_density 24: 3 / 24 s), and the weak stretches come
    out closer to the truth than with 1 s nodes everywhere."""
    calib, cmp = run("weak_gnss", sims)
    data = sims / "weak_gnss"
    even_calib = calibrate(load_project(data / "project.toml",
                                        {"solver": {"weak_node_interval_s": 0.0}}))
    even = compare_to_truth(even_calib, data / "truth.json")
    assert all(np.diff(r.node_times).min() > 0.5 for r in even_calib.problem.runs)
    runs = calib.problem.runs

    def horizontal(t):
        return np.hypot(*calib.drive.accuracy.at(t)[0][:, :2].T)

    # weak as graphcal.problem.refine_weak has it: against the median over the 1 s nodes
    limit = 1.5 * np.median(horizontal(np.concatenate([r.node_times
                                                       for r in even_calib.problem.runs])))
    for r in runs:
        t = r.node_times
        weak = horizontal(t) > limit
        short = np.diff(t) < 0.3
        assert np.all(short[weak[:-1] & weak[1:]]), r.name  # inside weak GNSS: short steps
        assert np.all(np.diff(t)[short] <= 0.125 + 1e-9), r.name  # 0.1 s, or 3 / density
        if short.any():  # and short steps only within one node interval of weak GNSS
            mid = 0.5 * (t[:-1] + t[1:])[short]
            assert np.abs(mid[:, None] - t[weak][None, :]).min(axis=1).max() < 1.0, r.name
    assert any(np.diff(r.node_times).min() < 0.3 for r in runs)
    steps = np.concatenate([np.diff(r.node_times) for r in runs])
    assert np.isclose(steps, 0.1, atol=1e-3).any() and np.isclose(steps, 0.125, atol=1e-3).any()
    print("weak stretches: navigation", cmp.weak_rms_before_m, "with 0.1 s nodes there",
          cmp.weak_rms_after_m, "with 1 s nodes", even.weak_rms_after_m)
    assert cmp.weak_rms_after_m < 0.9 * even.weak_rms_after_m


def test_an_outage_is_corrected_as_the_reference_factors_correct_it(sims):
    """configs/bench_outage.toml: a 0.5 m smrmsg over most of one run. The block factors weigh
    the pairs again at each solution of an association (IRLS), as the reference's robust
    factors do at each linearisation: the outage comes out at most 0.3 of the navigation's
    error (measured 0.14; with the start's weights alone 0.71, the reference 0.23 in strip)."""
    calib, cmp = run("bench_outage", sims)
    print("outage", cmp.weak_rms_before_m, "->", cmp.weak_rms_after_m, "good",
          cmp.good_rms_before_m, "->", cmp.good_rms_after_m)
    assert cmp.weak_rms_after_m <= 0.3 * cmp.weak_rms_before_m
    assert cmp.good_rms_after_m <= cmp.good_rms_before_m
