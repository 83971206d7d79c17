"""Trajectory nodes closer together where GNSS is weak (graphcal.problem.refine_weak), and
everywhere when the residual says the nodes cannot follow the navigation's errors
([solver] refine_nodes_ratio)."""

from __future__ import annotations

import numpy as np
import pytest

from graphcal.api import calibrate
from graphcal.config import load_project
from graphcal.evaluation import compare_to_truth
from graphcal.problem import WEAK_GNSS_FACTOR, refine_weak, weak_passages_per_place
from sims import simulate_small, small_street


class Accuracy:
    """An smrmsg of 2 cm, raised to ``weak_m`` inside (start, end)."""

    def __init__(self, start: float, end: float, weak_m: float = 0.3) -> None:
        self.start, self.end, self.weak_m = start, end, weak_m

    def at(self, t):
        sigma = np.where((t > self.start) & (t < self.end), self.weak_m, 0.02)
        return np.stack([sigma, sigma, 1.5 * sigma], -1), None


def test_steps_that_touch_weak_gnss_are_split_and_no_other():
    coarse = [np.arange(0.0, 10.0), np.arange(20.0, 25.0)]
    fine, note = refine_weak(coarse, Accuracy(3.5, 5.5), 0.25)
    assert note is None
    np.testing.assert_allclose(fine[1], coarse[1])  # no weak GNSS in the second group
    t = fine[0]
    assert set(coarse[0]) <= set(t) and t[0] == 0.0 and t[-1] == 9.0
    dt = np.diff(t)
    weak = (t[:-1] >= 3.0) & (t[1:] <= 6.0)  # the steps that touch the weak nodes 4 and 5
    np.testing.assert_allclose(dt[weak], 0.25)
    np.testing.assert_allclose(dt[~weak], 1.0)


def test_uneven_steps_are_split_evenly_within_the_interval():
    fine = refine_weak([np.array([0.0, 0.9, 2.0])], Accuracy(0.5, 1.5), 0.25)[0][0]
    np.testing.assert_allclose(fine, np.r_[np.linspace(0.0, 0.9, 5), np.linspace(0.9, 2.0, 6)[1:]])


def test_kept_without_an_accuracy_or_a_fine_interval_or_a_raised_smrmsg():
    coarse = [np.arange(0.0, 10.0)]
    for accuracy, fine_s in ((None, 0.25), (Accuracy(3.5, 5.5), 0.0),
                             (Accuracy(3.5, 5.5, weak_m=0.9 * WEAK_GNSS_FACTOR * 0.02), 0.25)):
        np.testing.assert_array_equal(refine_weak(coarse, accuracy, fine_s)[0][0], coarse[0])


def test_the_budget_bounds_the_added_nodes_and_says_so():
    """31 s of weak GNSS: 0.1 s steps would add 279 nodes; a budget of 100 splits every weak
    step evenly as far as it allows (into 4: 93 nodes), and the note names the key."""
    coarse = [np.arange(0.0, 51.0), np.arange(60.0, 101.0)]
    accuracy = Accuracy(19.5, 49.5)  # weak nodes 20..49: the steps 19-20 .. 49-50
    unbounded, note = refine_weak(coarse, accuracy, 0.1, budget=1000)
    assert note is None and sum(len(t) for t in unbounded) - 92 == 279
    bounded, note = refine_weak(coarse, accuracy, 0.1, budget=100)
    assert sum(len(t) for t in bounded) - 92 == 93
    assert note is not None and "weak_node_budget (100)" in note and "279" in note
    np.testing.assert_allclose(bounded[1], coarse[1])
    t = bounded[0]
    assert set(coarse[0]) <= set(t)  # the coarse nodes stay
    dt = np.diff(t)
    weak = (t[:-1] >= 19.0) & (t[1:] <= 50.0)
    np.testing.assert_allclose(dt[weak], 0.25)
    np.testing.assert_allclose(dt[~weak], 1.0)


def _calibrated(sim, **solver):
    """The joint calibration of a simulated drive, its residual / prediction and its truth."""
    project = load_project(sim.out_dir / "project.toml",
                           {"output": {"rerun": False}, "solver": solver})
    calib = calibrate(project, "joint")
    noise = calib.result.noise_model
    return calib, compare_to_truth(calib, sim.out_dir / "truth.json"), noise


@pytest.fixture(scope="module")
def rough(tmp_path_factory):
    """Good GNSS with first-order Gauss-Markov errors: rough at short times."""
    return simulate_small(tmp_path_factory, "rough", small_street(
        31, (0.3, -0.2, 0.4), 'error_model = "gauss_markov_1"\ncorrelation_time_s = 15.0'))


@pytest.fixture(scope="module")
def smooth(tmp_path_factory):
    """The same street with the default, smooth (second-order) errors."""
    return simulate_small(tmp_path_factory, "smooth", small_street(31, (0.3, -0.2, 0.4)))


def test_a_rough_navigation_error_is_solved_again_with_finer_nodes(rough):
    coarse, coarse_truth, _ = _calibrated(rough, refine_nodes_ratio=0.0)
    fine, fine_truth, noise = _calibrated(rough)
    # the premise: at 1 s nodes the residual is far above what the patch noise predicts
    ratio = coarse.result.residual_std_after_m / noise.predicted_residual_std_m
    assert ratio > 2.0, ratio
    assert coarse.result.settings["node_interval_s"] == 1.0
    assert not any(w.startswith("trajectory nodes") for w in coarse.result.warnings)
    assert fine.result.settings["node_interval_s"] == 0.25
    note = [w for w in fine.result.warnings if w.startswith("trajectory nodes 0.25 s apart")]
    assert len(note) == 1 and "instead of 1: at 1 s the residual std was" in note[0], note
    assert len(fine.problem.runs[0].node_times) > 3 * len(coarse.problem.runs[0].node_times)
    # finer nodes follow the error: a smaller residual, and the trajectory nearer the truth
    assert fine.result.residual_std_after_m < 0.7 * coarse.result.residual_std_after_m
    assert fine_truth.trajectory_rms_after_m < coarse_truth.trajectory_rms_after_m


def test_a_smooth_navigation_error_keeps_its_nodes(smooth):
    calib, _, noise = _calibrated(smooth)
    assert calib.result.residual_std_after_m < 2.0 * noise.predicted_residual_std_m
    assert calib.result.settings["node_interval_s"] == 1.0
    assert not any(w.startswith("trajectory nodes") for w in calib.result.warnings)


def _street(t):
    """A street driven along x at 10 m/s out (0-20 s), back (30-50 s) and out again (60-80 s)."""
    x = np.interp(t, [0.0, 20.0, 30.0, 50.0, 60.0, 80.0], [0.0, 200.0, 200.0, 0.0, 0.0, 200.0])
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1)


def test_passages_over_one_weak_place_are_counted_across_groups():
    """Three passages of one street, two in one node group and one in another: where all three
    are weak each step counts 3, where only one is weak it counts 1, elsewhere 0."""
    coarse = [np.arange(0.0, 51.0), np.arange(60.0, 81.0)]
    weak = [((t[:-1] >= 5) & (t[1:] <= 15)) | ((t[:-1] >= 35) & (t[1:] <= 45)) for t in coarse[:1]]
    weak.append((coarse[1][:-1] >= 65) & (coarse[1][1:] <= 75))  # x 50-150 on every passage
    weak[0] |= (coarse[0][:-1] >= 0) & (coarse[0][1:] <= 2)  # x 0-20: weak on the first only
    passages = weak_passages_per_place(coarse, weak, _street)
    for p, w in zip(passages, weak):
        assert np.all(p[~w] == 0)
    t = coarse[0][:-1]
    np.testing.assert_array_equal(passages[0][(t >= 7) & (t < 13)], 3)
    np.testing.assert_array_equal(passages[0][t < 2], 1)
    np.testing.assert_array_equal(passages[1][(coarse[1][:-1] >= 67) & (coarse[1][:-1] < 73)], 3)


def test_the_density_spreads_the_nodes_where_passages_share_a_weak_place():
    """The same street weak on all three passages (x 50-150): at 10 nodes a second of one place
    and 0.1 s nodes, three passages get steps of 0.3 s and the note names the key; one weak
    passage elsewhere keeps 0.1 s; without positions or density nothing changes."""

    class Weak:
        def at(self, t):
            x = _street(t)[:, 0]
            sigma = np.where((x > 50) & (x < 150) & ((t < 20) | (t > 30)), 0.3, 0.02)
            sigma = np.where((t > 30) & (t < 50) & (x > 50) & (x < 150), 0.3, sigma)
            sigma = np.where((t > 0.5) & (t < 1.5), 0.3, sigma)  # x 5-15: the first only
            return np.stack([sigma, sigma, 1.5 * sigma], -1), None

    coarse = [np.arange(0.0, 51.0), np.arange(60.0, 81.0)]
    plain, note = refine_weak(coarse, Weak(), 0.1)
    assert note is None
    spread, note = refine_weak(coarse, Weak(), 0.1, position=_street, density=10.0)
    assert note is not None and "weak_node_density 10" in note and "3 passages" in note
    t = spread[0]
    dt = np.diff(t)
    middle = (t[:-1] >= 7) & (t[1:] <= 13)  # x 70-130 out: all three passages weak
    np.testing.assert_allclose(dt[middle], 1 / 3)  # 0.3 s at least: each second into 3
    alone = (t[:-1] >= 0) & (t[1:] <= 2)  # x 0-20: one passage
    np.testing.assert_allclose(dt[alone], 0.1)
    np.testing.assert_array_equal(spread[0][np.isin(spread[0], coarse[0])], coarse[0])
    for a, b in zip(refine_weak(coarse, Weak(), 0.1, density=10.0)[0], plain):
        np.testing.assert_array_equal(a, b)  # without positions: no place to count
