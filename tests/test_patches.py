"""Plane patches (graphcal.patches) and their matching (graphcal.matching) on synthetic planes."""

from __future__ import annotations

import numpy as np
import pytest

from graphcal.config import MatchingConfig, PatchConfig
from graphcal.matching import match_patches, symmetric_distance
from graphcal.patches import cell_keys, extract_patches


def plane_points(rng, origin, e1, e2, n, noise):
    """n points uniform on the parallelogram origin + s e1 + u e2, isotropic noise per axis."""
    s, u = rng.uniform(0, 1, (2, n))
    p = np.asarray(origin) + s[:, None] * np.asarray(e1) + u[:, None] * np.asarray(e2)
    return p + rng.normal(0, noise, p.shape)


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def tilted(rng, noise=0.003, z0=0.5, x=(0.0, 4.0), y=(0.0, 4.0), n=6400):
    """Points of z = z0 + 0.05 (x - x0) - 0.03 (y - y0): stays within z cell 0, far from faces."""
    pts = plane_points(rng, [x[0], y[0], z0], [x[1] - x[0], 0, 0.05 * (x[1] - x[0])],
                       [0, y[1] - y[0], -0.03 * (y[1] - y[0])], n, noise)
    return pts, unit([-0.05, 0.03, 1.0])


def test_plane_normal_centroid_and_rms_recovered():
    rng = np.random.default_rng(0)
    noise = 0.003
    pts, n_true = tilted(rng, noise)
    t = np.arange(len(pts)) * 1e-3
    cfg = PatchConfig()
    p = extract_patches(pts, t, cfg, run=3)
    assert p.run == 3
    assert len(p) == 16  # 4 x 4 one-metre cells, all flat
    angle = np.degrees(np.arccos(np.clip(np.abs(p.normal @ n_true), 0, 1)))
    assert angle.max() < 0.3
    np.testing.assert_allclose(np.linalg.norm(p.normal, axis=1), 1.0, atol=1e-12)
    # centroid: the mean of the cell's points (computed here independently) and on the plane
    keys = cell_keys(pts, cfg.cell_size_m)
    for k, c, cnt, tmin, tmax in zip(p.key, p.centroid, p.count, p.t_min, p.t_max):
        members = keys == k
        assert cnt == members.sum()
        np.testing.assert_allclose(c, pts[members].mean(axis=0), atol=1e-9)
        assert tmin == t[members].min() and tmax == t[members].max()
    dist = (p.centroid - [0.0, 0.0, 0.5]) @ n_true
    assert np.abs(dist).max() < 5 * noise / np.sqrt(p.count.min())
    # rms ~ the noise along the normal
    assert np.all(np.abs(p.rms / noise - 1.0) < 0.15)
    assert np.all(p.flatness < 0.05)


def test_sample_indices_point_into_the_patch_cell():
    rng = np.random.default_rng(1)
    pts, _ = tilted(rng, n=3000)
    # one sparse cell (fewer points than the sample) to exercise the mask
    extra = plane_points(rng, [10.0, 0.0, 0.5], [1, 0, 0], [0, 1, 0], 40, 0.002)
    extra[:, 0] = 10.0 + np.linspace(0.05, 0.95, 40)
    extra[:, 1] = 0.05 + 0.9 * rng.uniform(0, 1, 40)
    pts = np.r_[pts, extra]
    cfg = PatchConfig(sample_points=48)
    p = extract_patches(pts, np.zeros(len(pts)), cfg)
    keys = cell_keys(pts, cfg.cell_size_m)
    assert p.sample.shape == (len(p), 48) and p.sample_mask.shape == (len(p), 48)
    assert (p.count < 48).any() and (p.count >= 48).any()
    for i in range(len(p)):
        idx = p.sample[i][p.sample_mask[i]]
        assert len(idx) == min(p.count[i], 48)
        assert len(np.unique(idx)) == len(idx)
        assert np.all(keys[idx] == p.key[i])


def test_single_scan_line_rejected_by_extent_ratio():
    rng = np.random.default_rng(2)
    # one scan line across a cell: a 1 m long, 5 cm wide strip on a wall, sub-mm noise
    pts = plane_points(rng, [0.0, 0.5, 0.1], [0, 0, 0.0], [0, 0, 0], 400, 0.0)
    pts[:, 0] = 0.2 + 0.05 * rng.uniform(0, 1, 400)
    pts[:, 2] = 0.02 + 0.96 * rng.uniform(0, 1, 400)
    pts[:, 1] = 0.5 + rng.normal(0, 0.0003, 400)
    cfg = PatchConfig()
    assert len(extract_patches(pts, np.zeros(400), cfg)) == 0
    # the same points pass every other test: only the extent ratio rejected them
    loose = PatchConfig(min_extent_ratio=0.01)
    p = extract_patches(pts, np.zeros(400), loose)
    assert len(p) == 1
    assert abs(p.normal[0] @ [0, 1, 0]) > 0.999


@pytest.mark.parametrize("z0, noise", [(1.03, 0.003), (1.005, 0.01)])
def test_plane_near_a_parallel_cell_face_is_dropped(z0, noise):
    rng = np.random.default_rng(3)
    pts = plane_points(rng, [0.0, 0.0, z0], [3, 0, 0], [0, 3, 0], 5000, noise)
    assert len(extract_patches(pts, np.zeros(len(pts)), PatchConfig())) == 0
    # without the margin they are kept; in the middle of the cells they are kept with it
    assert len(extract_patches(pts, np.zeros(len(pts)), PatchConfig(face_margin_m=0.0))) >= 9
    mid = pts + [0, 0, 0.5 - (z0 - 1.0)]
    assert len(extract_patches(mid, np.zeros(len(pts)), PatchConfig())) == 9


@pytest.mark.parametrize("z0, noise", [(1.03, 0.003), (1.005, 0.01)])
def test_plane_near_a_parallel_cell_face_comes_from_the_shifted_grid(z0, noise):
    """A plane at a cell face is cut in two there, each half's centroid pulled into its cell;
    with [patches] level_shifted_grid it is taken whole from the grid shifted half a cell
    instead: unbiased, keyed by the primary cell of its centroid, and its sample points are its
    own."""
    rng = np.random.default_rng(3)
    pts = plane_points(rng, [0.0, 0.0, z0], [3, 0, 0], [0, 3, 0], 5000, noise)
    shifted = PatchConfig(level_shifted_grid=True)
    p = extract_patches(pts, np.zeros(len(pts)), shifted)
    assert len(p) == 9
    np.testing.assert_allclose(p.centroid[:, 2], z0, atol=0.002)
    assert np.all(np.abs(p.normal[:, 2]) > 0.999)
    assert np.array_equal(p.key, cell_keys(p.centroid, 1.0))
    assert len(np.unique(p.key)) == 9
    for i in range(len(p)):
        idx = p.sample[i][p.sample_mask[i]]
        assert np.all(np.floor(pts[idx, :2]) == np.floor(p.centroid[i, :2]))
    # without the margin the cut halves are kept, their centroids biased along the normal
    cut = extract_patches(pts, np.zeros(len(pts)), PatchConfig(face_margin_m=0.0))
    assert len(cut) >= 9
    if noise > 0.005:
        assert np.max(np.abs(cut.centroid[:, 2] - z0)) > 0.004
    # in the middle of the cells the primary grid keeps them
    mid = pts + [0, 0, 0.5 - (z0 - 1.0)]
    q = extract_patches(mid, np.zeros(len(pts)), shifted)
    assert len(q) == 9 and np.array_equal(q.key, cell_keys(mid, 1.0)[q.sample[:, 0]])


def test_patches_of_both_grids_match_each_other():
    """Two runs of one floor, one 12 cm above a face (primary grid) and one 5 cm (shifted):
    every cell pairs up, with the 7 cm between them as the residual."""
    rng = np.random.default_rng(6)
    runs = [plane_points(rng, [0.0, 0.0, z], [3, 0, 0], [0, 3, 0], 5000, 0.003)
            for z in (1.12, 1.05)]
    patches = [extract_patches(p, np.zeros(len(p)), PatchConfig(level_shifted_grid=True), run=i)
               for i, p in enumerate(runs)]
    assert [len(p) for p in patches] == [9, 9]
    corr = match_patches(patches, MatchingConfig())
    assert len(corr) == 9
    np.testing.assert_allclose(np.abs(corr.residual), 0.07, atol=0.002)


def test_oblique_plane_near_a_face_is_not_dropped():
    """The margin concerns planes parallel to a face; an oblique plane is not cut along it."""
    rng = np.random.default_rng(4)
    n = unit([1, 1, 0])  # component 0.707 on x and y: not axis-aligned
    pts = plane_points(rng, [0.3, -0.3, 0.1], [0.6, -0.6, 0], [0, 0, 0.8], 500, 0.002)
    p = extract_patches(pts, np.zeros(len(pts)), PatchConfig())
    assert len(p) >= 1 and np.all(np.abs(p.normal @ n) > 0.999)


def test_match_pairs_different_runs_in_the_same_cell():
    rng = np.random.default_rng(5)
    cfg = PatchConfig()
    noise = 0.003
    # runs 0 and 1 scan the same plane; run 2 the plane lifted by 2 cm (z0 0.6 at x = 2 would
    # continue it exactly), i.e. 2 cm x n_z along the true normal
    lift = 0.02
    runs = [tilted(rng, noise, x=(0, 4), y=(0, 2), n=3200)[0],
            tilted(rng, noise, x=(0, 4), y=(0, 2), n=3200)[0],
            tilted(rng, noise, x=(2, 6), y=(0, 2), n=3200, z0=0.6 + lift)[0]]
    n_true = tilted(rng, n=1)[1]
    offset = np.array([0.0, 0.0, lift * n_true[2]])  # each run's plane along n_true
    patches = [extract_patches(p, np.zeros(len(p)), cfg, run=i) for i, p in enumerate(runs)]
    assert [len(p) for p in patches] == [8, 8, 8]
    corr = match_patches(patches, MatchingConfig())
    # 8 shared cells of runs 0/1, 4 of runs 0/2 and 4 of runs 1/2
    pairs = sorted(zip(corr.run_a.tolist(), corr.run_b.tolist()))
    counts = {k: pairs.count(k) for k in set(pairs)}
    assert {tuple(sorted(k)): v for k, v in counts.items()} == {(0, 1): 8, (0, 2): 4, (1, 2): 4}
    assert np.all(corr.run_a != corr.run_b)
    for ra, pa, rb, pb in zip(corr.run_a, corr.patch_a, corr.run_b, corr.patch_b):
        assert patches[ra].key[pa] == patches[rb].key[pb]
    np.testing.assert_allclose(np.linalg.norm(corr.normal, axis=1), 1.0, atol=1e-3)
    # the residual is the planes' separation along the normal, from b to a, signed by n_a: here
    # known from the geometry. Centroid noise along the normal: 3 mm / sqrt(~400) per patch.
    sign = np.sign(corr.normal @ n_true)
    expect = (offset[corr.run_b] - offset[corr.run_a]) * sign
    sigma = noise * np.sqrt(2.0 / 400)
    np.testing.assert_allclose(corr.residual, expect, atol=5 * sigma + 2e-4)
    assert np.abs(expect).max() > 20 * sigma  # the lifted run is told apart from the noise
    # a pair of runs excluded by ``allowed`` is not matched
    allowed = np.ones((3, 3), bool)
    allowed[0, 1] = allowed[1, 0] = False
    corr = match_patches(patches, MatchingConfig(), allowed=allowed)
    assert len(corr) == 8 and not np.any((corr.run_a + corr.run_b) == 1)


def _one_cell(rng, normal, offset=0.0, noise=0.002):
    """A plane through the cell centre (0.5, 0.5, 0.5) + offset along the normal."""
    normal = unit(normal)
    e1 = unit(np.cross(normal, [0, 1, 0]))
    e2 = np.cross(normal, e1)
    centre = np.array([0.5, 0.5, 0.5]) + offset * normal
    return plane_points(rng, centre - 0.45 * (e1 + e2), 0.9 * e1, 0.9 * e2, 600, noise)


@pytest.mark.parametrize("tilt_deg, tolerance_deg, matched", [(3.0, 5.0, True),
                                                              (3.0, 2.0, False)])
def test_match_honours_angle_tolerance(tilt_deg, tolerance_deg, matched):
    rng = np.random.default_rng(6)
    a = np.radians(tilt_deg)
    runs = [_one_cell(rng, [0, 0, 1]), _one_cell(rng, [0, np.sin(a), np.cos(a)])]
    patches = [extract_patches(p, np.zeros(len(p)), PatchConfig(), run=i)
               for i, p in enumerate(runs)]
    assert [len(p) for p in patches] == [1, 1]
    corr = match_patches(patches, MatchingConfig(angle_tolerance_deg=tolerance_deg))
    assert len(corr) == (1 if matched else 0)


@pytest.mark.parametrize("max_distance, matched", [(0.1, True), (0.03, False)])
def test_match_honours_max_normal_distance(max_distance, matched):
    rng = np.random.default_rng(7)
    runs = [_one_cell(rng, [0, 0, 1]), _one_cell(rng, [0, 0, 1], offset=0.05)]
    patches = [extract_patches(p, np.zeros(len(p)), PatchConfig(), run=i)
               for i, p in enumerate(runs)]
    corr = match_patches(patches, MatchingConfig(max_normal_distance_m=max_distance))
    assert len(corr) == (1 if matched else 0)
    if matched:
        assert abs(corr.residual[0]) == pytest.approx(0.05, abs=0.002)


@pytest.mark.parametrize("flip_b", [1.0, -1.0])
def test_symmetric_distance_of_parallel_planes(flip_b):
    rng = np.random.default_rng(8)
    n = unit(rng.normal(size=(5, 3)))
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    c_a = rng.normal(0, 10, (5, 3))
    lateral = rng.normal(0, 0.5, (5, 3))
    lateral -= np.sum(lateral * n, axis=1, keepdims=True) * n  # in-plane shift: no effect
    c_b = c_a + 0.03 * n + lateral
    d = symmetric_distance(c_a, n, c_b, flip_b * n)
    np.testing.assert_allclose(d, 0.03, atol=1e-12)
    # the sign follows n_a
    np.testing.assert_allclose(symmetric_distance(c_a, -n, c_b, flip_b * n), -0.03, atol=1e-12)
