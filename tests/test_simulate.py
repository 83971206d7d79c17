"""graphcal.simulate: the synthetic survey holds what it promises, against its own truth."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from graphcal.config import load_project
from graphcal.errors import ConfigError, InputError
from graphcal.evaluation import compare_to_independent_truth, compare_to_truth
from graphcal.geodesy import LocalFrame
from graphcal.georeference import Mounting, georeference, ungeoreference
from graphcal.io.las import read_points
from graphcal.io.sbet import read_sbet, read_smrmsg
from graphcal.model import Estimate, RunGeometry
from graphcal.simulate import load_simulation_config, parse_simulation_config, simulate
from graphcal.simulate.navigation import (
    gauss_markov,
    simulate_drive,
    simulate_navigation,
    unit_error_process,
)
from graphcal.simulate.run import _describe_view, _rngs, make_world, site_frame
from graphcal.simulate.scanner import point_spacing
from graphcal.simulate.variety import (
    ERROR_MODELS,
    PROTOCOL,
    SMRMSG_SCALES,
    random_drive_config,
)
from graphcal.simulate.world import R_local_street, Surface
from graphcal.trajectory import Trajectory

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
INDEPENDENT = Path(__file__).resolve().parents[2] / "shared/data/independent/street-22"


def small_config(seed: int = 11, **overrides) -> dict:
    """A short street, coarse line scans: a six-run survey in about a second."""
    cfg = {
        "seed": seed,
        "world": {"street_length_m": 40.0},
        "drive": {"lead_m": 10.0, "wander_angle_deg": 12.5},
        "scanner": {"line_rate_hz": 50.0, "angular_step_deg": 1.0},
        "navigation": {"smrmsg_rate_hz": 5.0, "weak_gnss": [{"run": 2, "start_fraction": 0.2, "end_fraction": 0.8,
                                      "ramp_s": 0.8}]},
        "output": {"scanner_frame": True},
    }
    for key, value in overrides.items():
        cfg.setdefault(key, {}).update(value)
    return cfg


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("survey")
    return simulate(parse_simulation_config(small_config()), out_dir)


def _truth(out_dir: Path):
    truth = json.loads((out_dir / "truth.json").read_text())
    npz = np.load(out_dir / truth["trajectory"]["file"])
    lf = truth["local_frame"]
    frame = LocalFrame(np.radians(lf["lat_deg"]), np.radians(lf["lon_deg"]), lf["height_m"])
    true_traj = Trajectory(npz["time"], npz["true_lat_rad"], npz["true_lon_rad"],
                           npz["true_height_m"], npz["true_roll_rad"], npz["true_pitch_rad"],
                           npz["true_heading_rad"], source="truth")
    return truth, npz, frame, true_traj


def test_true_trajectory_and_mounting_put_the_points_on_their_planes(survey):
    truth, npz, frame, true_traj = _truth(survey.out_dir)
    project = load_project(survey.project)
    sc = project.config.scanner[0]
    nav_local = read_sbet(project.resolve(project.config.trajectory.path)).in_frame(frame)
    true_local = true_traj.in_frame(frame)
    m_nominal = Mounting.from_degrees(sc.lever_arm_m, sc.rotation, sc.boresight_rpy_deg)
    m_true = Mounting.from_degrees(sc.lever_arm_m, sc.rotation,
                                   truth["scanner"]["true_boresight_rpy_deg"])
    world = make_world(parse_simulation_config(truth["simulation_config"]))
    for run in sc.runs:
        cloud = read_points(project.resolve(run))
        p_exported = frame.ecef_to_local(cloud.crs.to_ecef(*cloud.xyz.T))
        x_scanner = ungeoreference(p_exported, cloud.gps_time, nav_local, m_nominal)
        p_true = georeference(x_scanner, cloud.gps_time, true_local, m_true)
        d_true, plane = world.plane_distance(p_true)
        d_exported, _ = world.plane_distance(p_exported)
        planar = plane >= 0
        kinds = world.plane_kind[plane[planar]]
        assert planar.mean() > 0.6
        assert {int(Surface.GROUND), int(Surface.FACADE)} <= set(kinds.tolist())
        rms_true = np.sqrt(np.nanmean(d_true**2))
        rms_exported = np.sqrt(np.nanmean(d_exported**2))
        assert 0.001 < rms_true < 0.0055, run          # 5 mm range noise, times cos(incidence)
        assert rms_exported > 2.5 * rms_true, run     # the navigation errors and boresight show


def test_scanner_frame_copies_are_the_measured_socs_points(survey):
    truth, npz, frame, _ = _truth(survey.out_dir)
    project = load_project(survey.out_dir / "project_socs.toml")
    assert project.config.scanner[0].points_frame == "scanner"
    world_project = load_project(survey.project)
    sc = world_project.config.scanner[0]
    nav_local = read_sbet(survey.sbet).in_frame(frame)
    m_nominal = Mounting.from_degrees(sc.lever_arm_m, sc.rotation, sc.boresight_rpy_deg)
    cloud = read_points(world_project.resolve(sc.runs[0]))
    socs = read_points(project.resolve(project.config.scanner[0].runs[0]))
    x_scanner = ungeoreference(frame.ecef_to_local(cloud.crs.to_ecef(*cloud.xyz.T)),
                               cloud.gps_time, nav_local, m_nominal)
    np.testing.assert_array_equal(socs.gps_time, cloud.gps_time)
    assert np.abs(socs.xyz - x_scanner).max() < 0.0015   # two mm quantisations


def test_same_seed_same_bytes_other_seed_other_files(survey, tmp_path):
    again = simulate(parse_simulation_config(small_config()), tmp_path / "again")
    files = sorted(p.name for p in survey.out_dir.iterdir())
    assert files == sorted(p.name for p in again.out_dir.iterdir())
    for name in files:
        assert (survey.out_dir / name).read_bytes() == (again.out_dir / name).read_bytes(), name
    other = simulate(parse_simulation_config(small_config(seed=12)), tmp_path / "other")
    for name in ("sbet.out", "run_1.las", "truth.npz"):
        assert (survey.out_dir / name).read_bytes() != (other.out_dir / name).read_bytes(), name


def test_paper_config_gives_the_seeds_point_spacing(tmp_path):
    cfg = load_simulation_config(CONFIGS / "paper_vz400.toml")
    s = cfg.scanner
    assert s.true_boresight_rpy_deg == [-0.032, 0.209, -0.868]
    assert [r.frame_angle_deg for r in cfg.runs] == [90, 270, 60, 240, 120, 300]
    along, across = point_spacing(cfg.drive.speed_mps, s.line_rate_hz, s.angular_step_deg, 30.0)
    assert 0.045 < along < 0.055 and 0.04 < across < 0.055
    assert abs(cfg.drive.speed_mps * 3.6 - 20.0) < 0.5

    # measure it: one run of the paper config on a short stretch, density on the facades
    data = cfg.model_dump()
    data["world"]["street_length_m"] = 40.0
    data["world"]["building_width_m"] = [14.0, 16.0]
    data["world"]["building_gap_m"] = [2.0, 3.0]
    data["world"]["turned_fraction"] = 0.0
    data["runs"] = data["runs"][:1]
    data["output"]["laz"] = False
    short = parse_simulation_config(data)
    out = simulate(short, tmp_path)
    truth, npz, frame, _ = _truth(out.out_dir)
    world = make_world(short)
    cloud = read_points(out.runs[0])
    p = frame.ecef_to_local(cloud.crs.to_ecef(*cloud.xyz.T))
    _, plane = world.plane_distance(p)
    facade = plane >= 0
    facade[facade] = world.plane_kind[plane[facade]] == Surface.FACADE
    uvz = p[facade] @ R_local_street(truth["street_azimuth_deg"])
    assert 26.0 < np.median(uvz[:, 1]) < 34.0                # about 30 m to the facades
    low = uvz[np.abs(uvz[:, 2] - 2.2) < 1.5]                 # near scanner height
    cells = np.unique(np.floor(low[:, [0, 2]] / 0.5), axis=0, return_counts=True)[1]
    spacing = 1.0 / np.sqrt(np.median(cells[cells > 0.5 * cells.max()]) / 0.25)
    assert 0.04 < spacing < 0.06, spacing


def test_error_process_has_the_smrmsg_sigma_and_correlation_time():
    rng = np.random.default_rng(5)
    tau, dt = 15.0, 0.005
    g = gauss_markov(int(4000 / dt), dt, tau, 2, rng)
    assert np.allclose(np.sqrt((g**2).mean(axis=0)), 1.0, atol=0.08)
    lag = int(tau / dt)
    rho = (g[lag:] * g[:-lag]).mean(axis=0)
    assert np.allclose(rho, np.exp(-1.0), atol=0.12)
    step = np.diff(g, axis=0).std(axis=0)
    assert np.allclose(step, np.sqrt(2 * dt / tau), rtol=0.05)   # continuous, no jumps


def test_truth_and_smrmsg_agree_with_the_injected_errors(survey):
    truth, npz, frame, true_traj = _truth(survey.out_dir)
    acc = read_smrmsg(survey.smrmsg)
    nav = read_sbet(survey.sbet)
    np.testing.assert_array_equal(nav.time, npz["time"])
    # the SBET is truth + the stored errors
    p_nav = frame.geodetic_to_local(nav.lat, nav.lon, nav.height)
    np.testing.assert_allclose(p_nav - npz["true_p_local"], npz["position_error_local_m"],
                               atol=1e-6)
    d_att = np.stack([nav.roll - true_traj.roll, nav.pitch - true_traj.pitch,
                      np.angle(np.exp(1j * (nav.heading - true_traj.heading)))], -1)
    np.testing.assert_allclose(d_att, npz["attitude_error_rad"], atol=1e-9)
    assert np.any(nav.wander != 0.0)
    # the smrmsg RMS is the sigma of the process at each time
    pos_rms, att_rms = acc.at(npz["time"])
    np.testing.assert_allclose(pos_rms, npz["position_sigma_m"], rtol=1e-9)
    np.testing.assert_allclose(att_rms, npz["attitude_sigma_rad"], rtol=1e-9)
    z = np.concatenate([npz["position_error_ned_m"] / npz["position_sigma_m"],
                        npz["attitude_error_rad"] / npz["attitude_sigma_rad"]], axis=1)
    assert 0.5 < np.sqrt((z**2).mean()) < 1.5
    # the weak segment: larger smrmsg RMS (and larger errors) inside, nominal elsewhere
    (weak,) = truth["navigation"]["weak_gnss"]
    run2 = truth["runs"][1]
    assert run2["start_time_s"] < weak["start_time_s"] < weak["end_time_s"] < run2["end_time_s"]
    mid = 0.5 * (weak["start_time_s"] + weak["end_time_s"])
    inside = np.abs(acc.time - mid) < 0.2 * (weak["end_time_s"] - weak["start_time_s"])
    outside = (acc.time < weak["start_time_s"]) | (acc.time > weak["end_time_s"])
    assert inside.sum() >= 2
    assert np.all(acc.position_rms[inside] > 5 * acc.position_rms[outside].max(axis=0))
    assert np.allclose(acc.position_rms[outside], [0.02, 0.02, 0.03], atol=1e-12)
    assert np.allclose(np.degrees(acc.attitude_rms[outside]), [0.005, 0.005, 0.015], atol=1e-12)
    in_error = np.abs(npz["time"] - mid) < 0.2 * (weak["end_time_s"] - weak["start_time_s"])
    assert np.abs(npz["position_error_ned_m"][in_error]).max() > 0.05


def test_project_file_loads_and_points_at_existing_files(survey):
    truth = json.loads(survey.truth_json.read_text())
    project = load_project(survey.project)
    cfg = project.config
    assert cfg.frame.crs == truth["crs"] == "EPSG:32633"
    assert project.resolve(cfg.trajectory.path).is_file()
    assert project.resolve(cfg.trajectory.accuracy).is_file()
    (sc,) = cfg.scanner
    assert sc.name == "VZ-400" and sc.points_frame == "world"
    assert sc.boresight_rpy_deg == [0.0, 0.0, 0.0]
    assert sc.lever_arm_m == [0.209, -0.008, -0.204]
    assert len(sc.runs) == 6 and all(project.resolve(r).is_file() for r in sc.runs)
    assert [r["points"] for r in truth["runs"]] == survey.points_per_run
    for run in truth["runs"]:
        cloud = read_points(project.resolve(run["file"]))
        assert run["start_time_s"] <= cloud.gps_time.min() < cloud.gps_time.max() <= run["end_time_s"]
        assert np.all(cloud.point_source_id == run["point_source_id"])


def test_every_run_of_the_protocol_sees_the_same_side(survey):
    cfg = load_simulation_config(CONFIGS / "demo.toml")
    views = [_describe_view(r.direction, r.frame_angle_deg) for r in cfg.runs]
    assert [v[0] for v in views] == ["left", "right", "left-forward", "right-backward",
                                     "left-backward", "right-forward"]
    assert {v[1] for v in views} == {"left"}
    truth, _, frame, _ = _truth(survey.out_dir)
    R = R_local_street(truth["street_azimuth_deg"])
    for run in truth["runs"]:
        cloud = read_points(survey.out_dir / run["file"])
        v = (frame.ecef_to_local(cloud.crs.to_ecef(*cloud.xyz.T)) @ R)[:, 1]
        assert np.mean(v > 0) > 0.9, run["name"]          # the left (+v) side of the street


def test_configs_load_and_bad_keys_are_named(tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert len(load_simulation_config(empty).runs) == 6
    for name in ("demo", "paper_vz400", "weak_gnss", "degenerate"):
        load_simulation_config(CONFIGS / f"{name}.toml")
    assert {r.direction for r in load_simulation_config(CONFIGS / "degenerate.toml").runs} == {"forward"}
    bad = tmp_path / "bad.toml"
    bad.write_text("[scanner]\nline_rat_hz = 3\n")
    with pytest.raises(ConfigError, match="scanner.line_rat_hz"):
        load_simulation_config(bad)
    bad.write_text("[[navigation.weak_gnss]]\nrun = 9\n")
    with pytest.raises(ConfigError, match="run 9"):
        load_simulation_config(bad)


def test_demo_config_size_and_time(tmp_path):
    start = time.perf_counter()
    out = simulate(load_simulation_config(CONFIGS / "demo.toml"), tmp_path)
    elapsed = time.perf_counter() - start
    assert 2_000_000 < out.n_points < 3_000_000
    assert elapsed < 30.0


# ------------------------------------------------------------------ error models and smrmsg lies

def _navigation(config: dict, **navigation):
    """The drive and navigation of a config, with navigation keys overridden (no scanning)."""
    cfg = parse_simulation_config(config)
    cfg = cfg.model_copy(update={"navigation": cfg.navigation.model_copy(update=navigation)})
    _, rng_drive, rng_nav, *_ = _rngs(cfg.seed, len(cfg.runs))
    drive = simulate_drive(cfg.drive, cfg.world, cfg.site.street_azimuth_deg, cfg.runs, rng_drive)
    nav = simulate_navigation(drive, site_frame(cfg), cfg.navigation, cfg.drive.rate_hz,
                              cfg.drive.gps_week, cfg.drive.wander_angle_deg, rng_nav)
    return drive, nav


@pytest.mark.parametrize("model", ERROR_MODELS)
def test_every_error_model_has_unit_rms_and_is_continuous(model):
    cfg = parse_simulation_config({"navigation": {"error_model": model}}).navigation
    time = np.arange(0.0, 600.0, 0.02)
    run_windows = np.array([[a, a + 20.0] for a in range(10, 590, 40)], float)
    g = np.concatenate([unit_error_process(time, cfg, run_windows, 50.0,
                                           np.random.default_rng(seed))[0]
                        for seed in range(4)])
    assert g.shape == (4 * len(time), 6)
    assert np.allclose(np.sqrt((g**2).mean(axis=0)), 1.0, atol=0.15), model
    jumps = np.abs(np.diff(g, axis=0))[np.arange(len(g) - 1) % len(time) != len(time) - 1]
    assert jumps.max() < (0.8 if model == "gauss_markov_1" else 0.15), model   # 50 Hz steps


def test_sinusoid_periods_lie_in_the_range_and_random_walks_in_their_windows():
    cfg = parse_simulation_config({"navigation": {"error_model": "sinusoids",
                                                  "sinusoid_period_s": [8.0, 20.0],
                                                  "sinusoid_count": 4}}).navigation
    time = np.arange(0.0, 100.0, 0.01)
    _, drawn = unit_error_process(time, cfg, np.array([[10.0, 30.0]]), 100.0,
                                  np.random.default_rng(3))
    periods = drawn["sinusoid_periods_s"]
    assert periods.shape == (4, 6)
    assert np.all((periods >= 8.0) & (periods <= 20.0))
    cfg = parse_simulation_config({"navigation": {
        "error_model": "random_walk",
        "random_walk_windows": [{"run": 2, "start_fraction": 0.25, "end_fraction": 0.75}]}},
    ).navigation
    plain = unit_error_process(time, cfg.model_copy(update={"error_model": "gauss_markov_2"}),
                               np.array([[10.0, 30.0], [50.0, 70.0]]), 100.0,
                               np.random.default_rng(3))[0]
    walk, drawn = unit_error_process(time, cfg, np.array([[10.0, 30.0], [50.0, 70.0]]), 100.0,
                                     np.random.default_rng(3))
    assert drawn["random_walk_windows_s"] == [(55.0, 65.0)]
    outside = (time < 55.0) | (time > 65.0)
    np.testing.assert_array_equal(walk[outside], plain[outside])
    drift = np.abs(walk[~outside] - plain[~outside]).max(axis=1)
    assert drift.max() > 0.3                                      # it drifts away inside
    assert drift[0] < 0.01 and drift[-1] < 0.01                   # continuous at the edges


def test_smrmsg_scale_heading_factor_and_weak_lies_change_only_what_they_say():
    base_cfg = small_config()
    _, base = _navigation(base_cfg)
    _, scaled = _navigation(base_cfg, smrmsg_scale=1.7)
    np.testing.assert_array_equal(scaled.error, base.error)
    np.testing.assert_array_equal(scaled.sigma, base.sigma)
    np.testing.assert_allclose(scaled.accuracy.position_rms, 1.7 * base.accuracy.position_rms)
    np.testing.assert_allclose(scaled.accuracy.attitude_rms, 1.7 * base.accuracy.attitude_rms)
    np.testing.assert_allclose(scaled.accuracy.velocity_rms, 1.7 * base.accuracy.velocity_rms)

    _, heading = _navigation(base_cfg, heading_factor=3.0)
    np.testing.assert_array_equal(heading.error[:, :5], base.error[:, :5])
    np.testing.assert_allclose(heading.error[:, 5], 3.0 * base.error[:, 5])
    np.testing.assert_array_equal(heading.accuracy.attitude_rms, base.accuracy.attitude_rms)

    _, lying = _navigation(base_cfg, smrmsg_constant_in_weak=True)
    np.testing.assert_array_equal(lying.error, base.error)
    assert base.accuracy.position_rms.max() > 0.15                  # the weak segment shows
    assert np.allclose(lying.accuracy.position_rms, [0.02, 0.02, 0.03], atol=1e-12)
    assert np.allclose(np.degrees(lying.accuracy.attitude_rms), [0.005, 0.005, 0.015],
                       atol=1e-12)


def test_zero_errors_give_the_true_trajectory_and_the_nominal_smrmsg():
    drive, base = _navigation(small_config())
    _, perfect = _navigation(small_config(), zero_errors=True)
    assert not np.any(perfect.error) and not np.any(perfect.sigma)
    nav, truth = perfect.trajectory, perfect.truth
    for key in ("lat", "lon", "roll", "pitch"):
        np.testing.assert_allclose(getattr(nav, key), getattr(truth, key), rtol=0, atol=1e-12)
    np.testing.assert_allclose(nav.height, truth.height, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (nav.heading - truth.heading))), 0.0,
                               atol=1e-12)
    assert np.abs(perfect.position_error_local).max() < 1e-9
    np.testing.assert_array_equal(perfect.accuracy.position_rms, base.accuracy.position_rms)
    np.testing.assert_array_equal(perfect.accuracy.attitude_rms, base.accuracy.attitude_rms)


def test_default_errors_are_those_of_the_code_before_the_error_models():
    """Reference values of the demo's injected errors, computed before error_model existed."""
    _, nav = _navigation(load_simulation_config(CONFIGS / "demo.toml").model_dump())
    assert len(nav.error) == 53401
    np.testing.assert_allclose(
        nav.error[1000], [0.019741677064770938, -0.0353338712929974, 0.002747554509186339,
                          5.627197149552719e-05, 0.00014575774574064268, -4.412360740515999e-05],
        rtol=1e-12)
    np.testing.assert_allclose(
        nav.error[-1], [0.016968220707439502, -0.011682924915922278, 0.019233144896480776,
                        -0.00017874812624031088, -0.0001594705012347673, 0.00017431992099080143],
        rtol=1e-12)


# ------------------------------------------------------------------------ randomised drives

def test_random_drive_configs_are_deterministic_valid_and_varied():
    configs = [random_drive_config(seed) for seed in range(40)]
    assert random_drive_config(7) == configs[7]
    assert random_drive_config(7).model_dump() != configs[8].model_dump()
    for cfg in configs:
        assert 120.0 <= cfg.world.street_length_m <= 200.0
        assert cfg.world.setback_m[0] >= cfg.world.sidewalk_offset_m + 1.0
        assert cfg.world.building_sides in ("left", "both")
        assert 5.0 <= cfg.drive.speed_mps <= 12.0
        assert all(0.05 <= a <= 0.3 for a in cfg.drive.suspension_deg)
        assert max(map(abs, cfg.scanner.true_boresight_rpy_deg)) <= 1.5
        assert cfg.scanner.nominal_boresight_rpy_deg == [0.0, 0.0, 0.0]
        assert [(r.frame_angle_deg, r.direction) for r in cfg.runs] == list(PROTOCOL)
        nav = cfg.navigation
        assert nav.error_model in ERROR_MODELS and nav.smrmsg_scale in SMRMSG_SCALES
        weak_runs = [s.run for s in nav.weak_gnss]
        assert len(weak_runs) <= 3 and len(set(weak_runs)) == len(weak_runs)
        assert all(0.1 <= s.position_sigma_m[0] <= 0.3 for s in nav.weak_gnss)
        run_s = cfg.world.street_length_m / cfg.drive.speed_mps
        lines = 6 * run_s * cfg.scanner.line_rate_hz
        assert 7_000 < lines < 12_000            # 1.5-2.5 M points at about 213 hits per line
    assert len({c.navigation.error_model for c in configs}) == 4
    assert len({c.navigation.smrmsg_scale for c in configs}) == 3
    assert {bool(c.navigation.weak_gnss) for c in configs} == {True, False}


def test_random_drive_overrides_change_only_their_keys():
    base = random_drive_config(3).model_dump()
    slow = random_drive_config(3, drive={"speed_mps": 5.0},
                               navigation={"weak_gnss": [], "zero_errors": True}).model_dump()
    assert slow["drive"]["speed_mps"] == 5.0 and slow["navigation"]["zero_errors"]
    assert slow["navigation"]["weak_gnss"] == []
    # the line rate follows the speed, so that the point count stays
    assert slow["scanner"]["line_rate_hz"] / base["scanner"]["line_rate_hz"] == pytest.approx(
        5.0 / base["drive"]["speed_mps"], rel=0.01)
    for section in ("site", "world", "output", "runs"):
        assert slow[section] == base[section], section
    assert slow["scanner"]["true_boresight_rpy_deg"] == base["scanner"]["true_boresight_rpy_deg"]
    assert slow["navigation"]["error_model"] == base["navigation"]["error_model"]
    with pytest.raises(ConfigError, match="speed_mps"):
        random_drive_config(3, drive={"speed_mps": -1.0})


# ----------------------------------------------------------------- evaluation against truth

def _fake_calibration(truth_runs: list[tuple[float, float]], d: list[float], error_deg):
    """A Calibration-like object: one scanner, constant corrections d over each run's span."""
    runs = []
    for i, (t0, t1) in enumerate(truth_runs):
        t = np.linspace(t0 + 0.1, t1 - 0.1, 50)
        zeros = np.zeros((len(t), 3))
        runs.append(RunGeometry(f"run_{i + 1}", i, 0, t, zeros, zeros,
                                np.broadcast_to(np.eye(3), (len(t), 3, 3)),
                                np.linspace(t0, t1, 10)))
    nodes = [np.tile(np.r_[0.0, 0.0, 0.0, d], (10, 1)) for _ in runs]
    scanner = SimpleNamespace(boresight_rpy_deg=np.asarray(error_deg, float),
                              boresight_sigma_deg=np.array([0.01, 0.01, 0.02]))
    # no covariance: the trajectory's sigmas are not compared (RunRms.sigma_after_m None)
    return SimpleNamespace(result=SimpleNamespace(scanners={"VZ-400": scanner}),
                           problem=SimpleNamespace(runs=runs, estimate_trajectory=True),
                           solution=SimpleNamespace(estimate=Estimate(
                               np.zeros((1, 3)), np.zeros((1, 3)), nodes), node_cov=[]))


def test_compare_to_truth_lists_every_run_good_or_weak(survey):
    truth = json.loads(survey.truth_json.read_text())
    calib = _fake_calibration([(r["start_time_s"], r["end_time_s"]) for r in truth["runs"]],
                              [0.0, 0.0, 0.0], truth["scanner"]["true_boresight_rpy_deg"])
    cmp = compare_to_truth(calib, survey.truth_json)
    assert [r.name for r in cmp.runs] == [f"run_{k}" for k in range(1, 7)]
    assert [r.kind for r in cmp.runs] == ["good", "weak", "good", "good", "good", "good"]
    for r in cmp.runs:
        assert r.rms_after_m == pytest.approx(r.rms_before_m) and r.rms_before_m > 0.005
        assert r.sigma_after_m is None and r.z_after is None
    assert cmp.weak_rms_before_m > cmp.good_rms_before_m
    np.testing.assert_allclose(cmp.boresight_error_deg["VZ-400"], 0.0, atol=1e-12)


@pytest.mark.skipif(not INDEPENDENT.is_dir(), reason="../shared/data/independent not here")
def test_compare_to_independent_truth_reads_its_truth_json(tmp_path):
    truth = json.loads((INDEPENDENT / "truth.json").read_text())
    true_rpy = np.asarray(truth["boresight_rpy_deg"])
    calib = _fake_calibration([(r["t0"], r["t1"]) for r in truth["runs"]], [0.003, -0.004, 0.0],
                              true_rpy + [0.01, 0.0, -0.04])
    cmp = compare_to_independent_truth(calib, INDEPENDENT / "truth.json")
    np.testing.assert_allclose(cmp.boresight_error_deg["VZ-400"], [0.01, 0.0, -0.04], atol=1e-12)
    np.testing.assert_allclose(cmp.sigma_ratio["VZ-400"], [1.0, 0.0, 2.0], atol=1e-9)
    assert [r.kind for r in cmp.runs] == ["good"] * 6
    assert all(r.rms_before_m == 0.0 and r.rms_after_m == pytest.approx(0.005) for r in cmp.runs)
    assert cmp.trajectory_rms_after_m == pytest.approx(0.005)
    (tmp_path / "truth.json").write_text(json.dumps({"runs": []}))
    with pytest.raises(InputError, match="boresight_rpy_deg"):
        compare_to_independent_truth(calib, tmp_path / "truth.json")


def test_bench_matrix_quick_runs_two_drives_and_reports_them(tmp_path):
    """Smoke test of scripts/bench_matrix.py --quick (two short drives, about 20 s)."""
    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_matrix.py"
    proc = subprocess.run([sys.executable, str(script), "--quick", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    assert "of 2 drives pass" in proc.stdout
    doc = json.loads((tmp_path / "matrix_quick.json").read_text())
    assert set(doc["drives"]) == {"quick_good_gm2", "quick_perfect_a"}
    for name, drive in doc["drives"].items():
        c = drive["calibrate"]
        assert len(c["boresight_error_deg"]) == 3 and len(c["observability"]) == 3, name
        assert c["peak_rss_mb"] > 50 and c["iterations"] >= len(c["rms_history_m"]) >= 3, name
        assert len(c["runs"]) == 6 and {r["kind"] for r in c["runs"]} == {"good"}, name
        assert "boresight" in drive["checks"], name
        # the verdict follows from the figures, and flips when a figure is wrong
        judge = bench_matrix().judge
        assert drive["pass"] is all(drive["checks"].values()), name
        err = np.abs(c["boresight_error_deg"])
        assert drive["checks"]["boresight"] is bool(np.all(err <= [0.005, 0.005, 0.02])), name
        assert drive["checks"]["within 3 sigma"] is bool(np.all(np.asarray(
            c["error_over_sigma"]) <= 3.0)), name
        right = dict(c, boresight_error_deg=[0.001, -0.001, 0.004],
                     error_over_sigma=[0.5, 0.5, 0.5], rms_history_m=[0.002, 0.002, 0.002])
        assert judge(right, drive["config"])["checks"]["boresight"] is True, name
        assert judge(right, drive["config"])["checks"]["converged"] is True, name
        wrong = dict(right, boresight_error_deg=[0.001, -0.001, 0.025])
        assert judge(wrong, drive["config"])["pass"] is False, name
        assert "boresight" in judge(wrong, drive["config"])["failed"], name
        wobbly = dict(right, rms_history_m=[0.002, 0.0025, 0.002])
        assert "converged" in judge(wobbly, drive["config"])["failed"], name
    assert doc["drives"]["quick_perfect_a"]["perfect_deviation_cm"] is not None
    assert (tmp_path / "out" / "matrix" / "quick_good_gm2" / "truth.json").is_file()
    assert "| quick_perfect_a |" in (tmp_path / "matrix_quick.md").read_text()


def bench_matrix():
    """scripts/bench_matrix.py as a module (it imports scripts/bench.py as ``bench``)."""
    import importlib

    scripts = str(Path(__file__).resolve().parents[1] / "scripts")
    if scripts not in sys.path:
        sys.path.insert(0, scripts)
    return importlib.import_module("bench_matrix")


def test_bench_matrix_oracle_tells_the_estimator_the_truth(survey):
    """--oracle's second calibration runs with the truth's correlation time and no variance
    components of the prior, and its table sets the two calibrations side by side."""
    bm = bench_matrix()
    truth = json.loads((survey.out_dir / "truth.json").read_text())
    project = load_project(survey.out_dir / "project.toml", bm.told_the_truth(survey.out_dir))
    solver = project.config.solver
    assert solver.correlation_time_s == truth["navigation"]["correlation_time_s"]
    assert solver.select_correlation_time is False and solver.estimate_prior_variance is False
    assert all(case["oracle"] for case in bm.ORACLE_CASES.values())
    assert len(bm.ORACLE_CASES) == 12

    config = {"zero_errors": False}

    def calibration(yaw_deg, good_ratio):
        runs = [{"kind": "good", "rms_before_m": 0.02, "rms_after_m": 0.02 * good_ratio}]
        return {"boresight_error_deg": [0.001, -0.001, yaw_deg],
                "boresight_sigma_deg": [0.002, 0.002, 0.01],
                "formal_sigma_deg": [0.002, 0.002, 0.008], "error_over_sigma": [0.5, 0.5, 1.0],
                "runs": runs, "good_rms_before_m": 0.02, "good_rms_after_m": 0.02 * good_ratio,
                "weak_rms_before_m": None, "rms_history_m": [0.002] * 3}

    drives = {}
    for name, (default, told) in {"a": ((0.03, 1.2), (0.01, 0.8)),
                                  "b": ((0.005, 0.9), (0.025, 0.9))}.items():
        d, t = calibration(*default), calibration(*told)
        drives[name] = {"calibrate": t, **bm.judge(t, config),
                        "default": {"calibrate": d, **bm.judge(d, config)}}
    md = bm.oracle_markdown({"meta": {"date": "today", "machine": "here", "commit": "abc"},
                             "drives": drives})
    assert "**As the matrix:** 1 of 2 pass" in md and "**Told the truth:** 1 of 2 pass" in md
    assert "a good run worse than the navigation on 1." in md
    assert "| a | +30.0 (10.0) | +10.0 (10.0; 8.0) |" in md
    assert "| FAIL: boresight, good runs / PASS |" in md and "| PASS / FAIL: boresight |" in md
