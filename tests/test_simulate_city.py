"""The city simulator (configs/city_small.toml): a street grid whose runs cross at right angles,
loops driven both ways, a GNSS outage in a street canyon, and a calibration that runs through it."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

import graphcal
from graphcal.errors import ConfigError
from graphcal.evaluation import compare_to_truth
from graphcal.io.las import read_points
from graphcal.io.sbet import read_smrmsg
from graphcal.simulate import load_simulation_config, parse_simulation_config, simulate
from graphcal.simulate.city import street_placements
from graphcal.simulate.run import make_world

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

# What the joint estimator reached on city_small (2.07 M points, six runs, seed 3) when this test
# was written: error -0.0014 / +0.0049 / -0.0095 deg (0.7, 2.0, 1.1 sigma). The tolerance is
# twice the bench matrix's (0.005 / 0.005 / 0.02 deg): a city has no street the protocol was
# designed for, and one of its six runs lies in the canyon.
TOLERANCE_DEG = np.array([0.01, 0.01, 0.03])


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    out = simulate(load_simulation_config(CONFIGS / "city_small.toml"),
                   tmp_path_factory.mktemp("city"))
    truth = json.loads(out.truth_json.read_text())
    npz = np.load(out.truth_npz)
    return out, truth, npz


def _run_samples(truth: dict, npz, run: dict):
    sel = (npz["time"] >= run["start_time_s"]) & (npz["time"] <= run["end_time_s"])
    return npz["true_p_local"][sel, :2], np.degrees(npz["true_heading_rad"][sel]), sel


def _straight_crossings(truth: dict, npz) -> dict[tuple[int, int], list[tuple[str, float]]]:
    """Per intersection, the runs that drive straight through it: (run name, heading deg)."""
    out: dict = {}
    for run in truth["runs"]:
        p, heading, _ = _run_samples(truth, npz, run)
        for node in truth["city"]["intersections"]:
            near = np.linalg.norm(p - node["east_north_m"], axis=1) < 6.0
            if near.sum() < 10:
                continue
            h = np.degrees(np.unwrap(np.radians(heading[near])))
            if np.ptp(h) < 2.0:                       # straight on, not turning
                out.setdefault(tuple(node["node"]), []).append((run["name"], float(h.mean())))
    return out


def test_every_street_has_buildings_on_both_sides_and_the_canyon_is_tall():
    cfg = load_simulation_config(CONFIGS / "city_small.toml")
    world = make_world(cfg)
    streets = {p.name for p in street_placements(cfg.world, cfg.city)}
    assert streets == {"u0", "u1", "u2", "v0", "v1", "v2"}
    for name in streets:
        rows = [b for b in world.buildings if b.street == name]
        assert {b.side for b in rows} == {1, -1}, name
        assert len(rows) >= 8, name                       # two segments, two rows each
        height = np.array([b.z_eave - b.z_bottom for b in rows])
        if name == "u2":
            assert height.min() > 16.0, name              # the canyon: 16-26 m walls
        else:
            assert height.max() < 12.0, name              # 4-10 m walls


def test_runs_cross_at_right_angles_at_intersections(city):
    _, truth, npz = city
    crossings = _straight_crossings(truth, npz)
    right_angles = set()
    for node, passes in crossings.items():
        for name_a, h_a in passes:
            for name_b, h_b in passes:
                d = abs((h_a - h_b + 90.0) % 180.0 - 90.0)         # 0: parallel, 90: crossing
                if abs(d - 90.0) < 2.0:
                    right_angles.add((node, *sorted([name_a, name_b])))
    # u1 (runs 1 and 4) and v1 (run 3) cross at the middle intersection
    assert ((1, 1), "run_1", "run_3") in right_angles
    assert ((1, 1), "run_3", "run_4") in right_angles
    assert ((1, 1), "run_1", "run_4") not in right_angles    # u1 both ways: parallel


def test_loops_are_driven_both_ways(city):
    _, truth, npz = city
    block_m2 = np.prod(truth["city"]["block_size_m"])
    turning = {}
    for run in truth["runs"]:
        if run["kind"] != "loop":
            continue
        p, heading, _ = _run_samples(truth, npz, run)
        # signed area enclosed by the driven path (east, north: counter-clockwise positive)
        area = 0.5 * np.sum(p[:-1, 0] * p[1:, 1] - p[1:, 0] * p[:-1, 1])
        assert 0.7 * block_m2 < abs(area) < 1.1 * block_m2, (run["name"], area)
        # heading (clockwise from north) turns through the loop's three inner corners at least
        total = np.degrees(np.unwrap(np.radians(heading)))
        assert abs(total[-1] - total[0]) > 250.0
        assert np.sign(total[-1] - total[0]) == -np.sign(area)
        turning[run["turning"]] = "counter-clockwise" if area > 0 else "clockwise"
        assert run["looks_at"] == "block"
    assert turning == {"clockwise": "clockwise", "counter-clockwise": "counter-clockwise"}


def test_the_canyon_outage_is_in_the_truth_and_the_smrmsg(city):
    out, truth, npz = city
    weak = truth["navigation"]["weak_gnss"]
    assert weak and {w["where"] for w in weak} == {"canyon u2"}
    canyon_run = [w for w in weak if w["run"] is not None]
    assert [w["run"] for w in canyon_run] == [2]           # the run along u2; the rest transits
    nodes = {tuple(n["node"]): np.array(n["east_north_m"]) for n in truth["city"]["intersections"]}
    a, b = nodes[(0, 2)], nodes[(2, 2)]
    e = (b - a) / np.linalg.norm(b - a)
    acc = read_smrmsg(out.smrmsg)
    for w in weak:
        sel = (npz["time"] >= w["start_time_s"]) & (npz["time"] <= w["end_time_s"])
        off = npz["true_p_local"][sel, :2] - a
        lateral = off[:, 0] * e[1] - off[:, 1] * e[0]
        assert np.abs(lateral).max() < 2.6                 # on u2, in its lane
        mid = 0.5 * (w["start_time_s"] + w["end_time_s"])
        pos, _ = acc.at(np.array([mid]))
        assert pos[0, 0] > 0.2 and pos[0, 2] > 0.3         # decimetres inside
        err = np.linalg.norm(npz["position_error_ned_m"][sel], axis=1)
        assert err.max() > 0.1
    inside = np.zeros(len(npz["time"]), bool)
    for w in weak:
        inside |= (npz["time"] >= w["start_time_s"] - 1) & (npz["time"] <= w["end_time_s"] + 1)
    assert np.allclose(npz["position_sigma_m"][~inside], [0.02, 0.02, 0.03], atol=1e-12)


def test_each_run_is_one_las_of_its_own_stretch(city):
    out, truth, _ = city
    assert 1_800_000 < out.n_points < 3_000_000
    assert [r["points"] for r in truth["runs"]] == out.points_per_run
    legs = truth["city"]["legs"]
    assert [leg["run"] for leg in legs if leg["run"] is not None] == list(range(1, 7))
    for prev, nxt in itertools.pairwise(legs):            # contiguous, never turning back
        assert prev["nodes"][-1] == nxt["nodes"][0]
        d0 = np.subtract(prev["nodes"][-1], prev["nodes"][-2])
        d1 = np.subtract(nxt["nodes"][1], nxt["nodes"][0])
        assert np.dot(d0, d1) >= 0
    for run, path in zip(truth["runs"], out.runs):
        cloud = read_points(path)
        assert len(cloud.gps_time) == run["points"]
        assert run["start_time_s"] <= cloud.gps_time.min() < cloud.gps_time.max() <= run["end_time_s"]


def test_calibrate_recovers_the_boresight_in_the_city(city):
    out, _, _ = city
    calib = graphcal.calibrate(graphcal.load_project(out.project))
    cmp = compare_to_truth(calib, out.truth_json)
    err = cmp.boresight_error_deg["VZ-400"]
    assert np.all(np.abs(err) <= TOLERANCE_DEG), err
    assert np.all(cmp.sigma_ratio["VZ-400"] <= 3.0), cmp.sigma_ratio
    assert cmp.good_rms_after_m < cmp.good_rms_before_m     # the good runs' trajectory improves


@pytest.mark.parametrize("change, message", [
    ({"runs": [{"direction": "forward", "frame_angle_deg": 90.0}]}, r"\[\[runs\]\]"),
    ({"city": {"runs": [{"nodes": [[0, 0], [3, 0]], "frame_angle_deg": 90.0}]}}, "outside the grid"),
    ({"city": {"runs": [{"nodes": [[0, 0], [1, 1]], "frame_angle_deg": 90.0}]}}, "not on one street"),
    ({"city": {"runs": [{"nodes": [[0, 0], [2, 0], [1, 0]], "frame_angle_deg": 90.0}]}}, "turns back"),
    ({"city": {"canyon": {"street": "u7"}}}, "canyon.street"),
    ({"world": {"street_length_m": 300.0}}, "world.street_length_m"),
])
def test_bad_city_configs_are_named(change, message):
    base = {"city": {"blocks": [2, 2], "block_size_m": [80.0, 80.0],
                     "runs": [{"nodes": [[0, 0], [2, 0]], "frame_angle_deg": 90.0}]}}
    for key, value in change.items():
        base[key] = base.get(key, {}) | value if isinstance(value, dict) else value
    with pytest.raises(ConfigError, match=message):
        parse_simulation_config(base)
