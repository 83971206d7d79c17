"""Trajectory nodes closer together where GNSS is weak (graphcal.problem.refine_weak)."""

from __future__ import annotations

import numpy as np

from graphcal.problem import WEAK_GNSS_FACTOR, refine_weak


class Accuracy:
    """An smrmsg of 2 cm, raised to ``weak_m`` inside (start, end)."""

    def __init__(self, start: float, end: float, weak_m: float = 0.3) -> None:
        self.start, self.end, self.weak_m = start, end, weak_m

    def at(self, t):
        sigma = np.where((t > self.start) & (t < self.end), self.weak_m, 0.02)
        return np.stack([sigma, sigma, 1.5 * sigma], -1), None


def test_steps_that_touch_weak_gnss_are_split_and_no_other():
    coarse = [np.arange(0.0, 10.0), np.arange(20.0, 25.0)]
    fine = refine_weak(coarse, Accuracy(3.5, 5.5), 0.25)
    np.testing.assert_allclose(fine[1], coarse[1])  # no weak GNSS in the second group
    t = fine[0]
    assert set(coarse[0]) <= set(t) and t[0] == 0.0 and t[-1] == 9.0
    dt = np.diff(t)
    weak = (t[:-1] >= 3.0) & (t[1:] <= 6.0)  # the steps that touch the weak nodes 4 and 5
    np.testing.assert_allclose(dt[weak], 0.25)
    np.testing.assert_allclose(dt[~weak], 1.0)


def test_uneven_steps_are_split_evenly_within_the_interval():
    fine = refine_weak([np.array([0.0, 0.9, 2.0])], Accuracy(0.5, 1.5), 0.25)[0]
    np.testing.assert_allclose(fine, np.r_[np.linspace(0.0, 0.9, 5), np.linspace(0.9, 2.0, 6)[1:]])


def test_kept_without_an_accuracy_or_a_fine_interval_or_a_raised_smrmsg():
    coarse = [np.arange(0.0, 10.0)]
    for accuracy, fine_s in ((None, 0.25), (Accuracy(3.5, 5.5), 0.0),
                             (Accuracy(3.5, 5.5, weak_m=0.9 * WEAK_GNSS_FACTOR * 0.02), 0.25)):
        np.testing.assert_array_equal(refine_weak(coarse, accuracy, fine_s)[0], coarse[0])
