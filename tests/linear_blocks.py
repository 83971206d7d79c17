"""Shared checks of the numpy-linearised block factors (graphcal.adjustment.linear_observation_blocks)
against the block factors' own gtsam linearisation, for the line-scanner and spinning-lidar tests."""

from __future__ import annotations

import numpy as np
import pytest

from graphcal.adjustment import Adjustment
from graphcal.factors import PairSums
from graphcal.model import Estimate


def moved_estimate(est: Estimate, seed: int) -> Estimate:
    """``est`` moved away from where the robust weights are made: the boresight by 0.02 / -0.01 /
    0.05 deg, every node by 0.2 mrad and 1 cm (1 sigma)."""
    rng = np.random.default_rng(seed)
    at = est.copy()
    at.boresight_rpy += np.radians([0.02, -0.01, 0.05])
    for nodes in at.nodes:
        nodes += rng.normal(0.0, [2e-4, 2e-4, 2e-4, 0.01, 0.01, 0.01], nodes.shape)
    return at


def assert_linear_blocks_match(adj: Adjustment, data: PairSums, sigmas: np.ndarray,
                               est: Estimate, at: Estimate) -> None:
    """Weights at ``est``, linearised at ``at``, every seventh pair left out: the linear blocks'
    information matrix, information vector and error are the block factors' own to 1e-9."""
    mask = np.arange(len(data)) % 7 != 0
    values = adj.values_of(at)
    order, _ = adj.ordering()
    custom = adj._graph(adj.observation_blocks(data, sigmas, est, mask))
    linear = adj._graph(adj.linear_observation_blocks(data, sigmas, est, mask)(at))
    assert linear.size() == custom.size()
    info_c, eta_c = custom.linearize(values).hessian(order)
    info_l, eta_l = linear.linearize(values).hessian(order)
    np.testing.assert_allclose(info_l, info_c, rtol=0, atol=1e-9 * np.abs(info_c).max())
    np.testing.assert_allclose(eta_l, eta_c, rtol=0, atol=1e-9 * np.abs(eta_c).max())
    assert linear.error(values) == pytest.approx(custom.error(values), rel=1e-9)
