"""graphcal.covariance's dense kernels against numpy (the Bayes-tree recursion itself is checked
against the dense inverse in tests/test_factors.py)."""

from __future__ import annotations

import numpy as np
import pytest

from graphcal.covariance import upper_triangular_inverse


@pytest.mark.parametrize("n", [1, 7, 64, 65, 200, 513])
def test_upper_triangular_inverse_equals_numpy_inverse(n):
    """Sizes around the leaf (64 rows) and several levels of halving, a triangle conditioned
    like a clique's R (diagonal well above the off-diagonal scatter)."""
    rng = np.random.default_rng(n)
    R = np.triu(rng.normal(size=(n, n))) + np.diag(3.0 + rng.random(n) * np.sqrt(n))
    inv = upper_triangular_inverse(R)
    assert np.all(np.tril(inv, -1) == 0.0)  # upper triangular as its input
    np.testing.assert_allclose(inv, np.linalg.inv(R), rtol=0, atol=1e-12 * np.abs(inv).max())
    np.testing.assert_allclose(R @ inv, np.eye(n), rtol=0, atol=1e-12)
