"""The spinning-lidar simulator against the scan reader: truth puts every point on its wall."""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from graphcal.config import load_project
from graphcal.io.scans import Scan, read_scanner_scans, read_scans
from graphcal.rotations import matrix_to_rpy
from graphcal.simulate import (
    SimulationConfig,
    SimulationOutput,
    load_simulation_config,
    parse_simulation_config,
    simulate,
)
from graphcal.simulate.spinning import lidar_truth, spinning_project_toml, true_drive
from graphcal.simulate.world import World
from graphcal.trajectory import LocalTrajectory

REPO = Path(__file__).resolve().parents[1]


def _config(range_noise_m: float, **lidar) -> dict:
    return {
        "seed": 4,
        "world": {"street_length_m": 40.0, "building_sides": "both", "setback_m": [8.0, 12.0]},
        "drive": {"speed_mps": 5.0, "turn_speed_mps": 3.0, "lead_m": 8.0, "uturn_radius_m": 5.0,
                  "imu_height_m": 1.2, "lane_changes": 1, "lane_change_length_m": 15.0},
        "runs": [{"direction": "forward", "frame_angle_deg": 90.0},
                 {"direction": "reverse", "frame_angle_deg": 270.0}],
        "lidar": {"rings": 16, "columns": 360, "scan_stride": 10, "range_noise_m": range_noise_m,
                  "time_offset_s": 0.008, **lidar},
    }


class SimulatedDrive(NamedTuple):
    cfg: SimulationConfig
    out: SimulationOutput
    world: World
    trajectory: LocalTrajectory
    scans: list[Scan]


_DRIVES: dict[float, SimulatedDrive] = {}


def _drive(range_noise_m: float, tmp_path_factory) -> SimulatedDrive:
    """The small drive simulated and read back, once per range noise."""
    if range_noise_m not in _DRIVES:
        cfg = parse_simulation_config(_config(range_noise_m))
        out = simulate(cfg, tmp_path_factory.mktemp("spinning"))
        world, truth_drive = true_drive(cfg)
        scans = list(read_scans(out.out_dir / "scans"))
        _DRIVES[range_noise_m] = SimulatedDrive(cfg, out, world, truth_drive.local_trajectory(),
                                                scans)
    return _DRIVES[range_noise_m]


@pytest.fixture(scope="module", params=[0.0, 0.02], ids=["noise-free", "noise-2cm"])
def drive(request, tmp_path_factory):
    return _drive(request.param, tmp_path_factory)


@pytest.fixture(scope="module")
def noise_free(tmp_path_factory):
    return _drive(0.0, tmp_path_factory)


def _georeference(scans, trajectory, R_body_lidar, lever_arm, time_offset_s):
    """Points (N, 3) local ENU and unit beam directions (N, 3) local ENU."""
    x = np.concatenate([s.x_lidar for s in scans])
    t = np.concatenate([s.t for s in scans]) - time_offset_s
    p, R = trajectory.interpolate(t)
    x_body = x @ R_body_lidar.T
    beam = np.einsum("nij,nj->ni", R, x_body / np.linalg.norm(x, axis=1, keepdims=True))
    return p + np.einsum("nij,nj->ni", R, x_body + lever_arm), beam


def test_true_mounting_and_clock_put_points_on_the_planes(drive) -> None:
    cfg, _out, world, trajectory, scans = drive
    truth = lidar_truth(cfg.lidar)
    sigma = cfg.lidar.range_noise_m
    p, beam = _georeference(scans, trajectory, truth.R_body_lidar, truth.lever_arm,
                            truth.time_offset_s)
    d, plane = world.plane_distance(p)
    on_plane = plane >= 0
    assert on_plane.mean() > 0.8
    d, plane, beam = d[on_plane], plane[on_plane], beam[on_plane]
    if sigma == 0.0:
        assert np.percentile(np.abs(d), 99.9) < 1e-4      # float32 files and ray casting only
    else:
        # along the beam, the distance to the wall is the range noise itself
        cos_inc = np.abs(np.einsum("ij,ij->i", beam, world.plane_normal[plane]))
        steep = cos_inc > 0.3
        along = d[steep] / cos_inc[steep]
        robust = 1.4826 * np.median(np.abs(along - np.median(along)))
        assert robust == pytest.approx(sigma, rel=0.1)
        assert abs(np.median(along)) < 0.1 * sigma

    # the nominal mounting (degrees and centimetres off, clock ignored) does not fit
    p_nom, _ = _georeference(scans, trajectory, truth.C, truth.nominal_lever_arm, 0.0)
    d_nom, _ = world.plane_distance(p_nom)
    assert np.nanmedian(np.abs(d_nom)) > 0.05


def test_time_offset_has_its_convention(noise_free) -> None:
    cfg, _out, world, trajectory, scans = noise_free
    truth = lidar_truth(cfg.lidar)
    spread = {}
    for sign in (+1, -1):
        p, _ = _georeference(scans, trajectory, truth.R_body_lidar, truth.lever_arm,
                             sign * truth.time_offset_s)
        spread[sign] = np.nanpercentile(np.abs(world.plane_distance(p)[0]), 99)
    # a point stamped t was measured at t - time_offset_s; the other sign is 2 x 8 ms x 5 m/s off
    assert spread[+1] < 1e-4
    assert spread[-1] > 0.01


def test_per_point_times_follow_the_azimuth(drive) -> None:
    cfg, _out, _world, _trajectory, scans = drive
    period = 1.0 / cfg.lidar.rate_hz
    for scan in scans[::5]:
        rel = scan.t - scan.stamp
        assert rel.min() >= 0.0 and rel.max() < period
        assert np.ptp(rel) > 0.9 * period
        # azimuth decreasing with time: the beam at relative time r looks at -2 pi r / period
        az = np.arctan2(scan.x_lidar[:, 1], scan.x_lidar[:, 0])
        wrapped = np.angle(np.exp(1j * (az + 2 * np.pi * rel / period)))
        assert np.abs(wrapped).max() < 1e-5
        assert set(np.unique(scan.ring)) <= set(range(cfg.lidar.rings))


def test_outputs_project_and_truth(drive) -> None:
    cfg, out, _world, _trajectory, scans = drive
    assert len(scans) == len(out.runs) == len(list((out.out_dir / "scans").glob("*.pcd")))
    assert [len(s) for s in scans] == out.points_per_run
    project = load_project(out.project)
    (scanner,) = project.config.scanner
    assert project.resolve(scanner.scans) == out.out_dir / "scans"
    from_project = list(read_scanner_scans(project, scanner))
    assert [s.stamp for s in from_project] == [s.stamp for s in scans]
    truth = json.loads(out.truth_json.read_text())["lidar"]
    np.testing.assert_allclose(scanner.rotation, truth["rotation_nominal"])
    np.testing.assert_allclose(scanner.lever_arm_m, truth["nominal_lever_arm_m"])
    assert project.config.solver.estimate_lever_arm and project.config.solver.estimate_time_offset
    assert truth["time_offset_s"] == cfg.lidar.time_offset_s
    assert truth["scans"] == len(scans)
    assert (out.out_dir / "sbet.out").stat().st_size > 0
    assert (out.out_dir / "smrmsg.out").stat().st_size > 0


def test_drive_turns_once_and_changes_lanes(drive) -> None:
    cfg, out, world, _trajectory, _scans = drive
    passes = json.loads(out.truth_json.read_text())["passes"]
    assert len(passes) == 2
    assert (passes[1]["heading_deg"] - passes[0]["heading_deg"]) % 360 == pytest.approx(180)
    _, truth_drive = true_drive(cfg)
    v = truth_drive.p_local @ world.R_local_street[:, 1]
    forward = (truth_drive.time >= passes[0]["start_time_s"]) & (
        truth_drive.time <= passes[0]["end_time_s"])
    lane = cfg.drive.lane_offset_m
    assert v[forward].min() == pytest.approx(-lane, abs=0.05)
    assert v[forward].max() == pytest.approx(lane, abs=0.05)


def test_rotation_can_be_left_out_of_the_project(tmp_path: Path) -> None:
    cfg = parse_simulation_config(_config(0.01, write_rotation=False))
    text = spinning_project_toml(cfg, "EPSG:32633", lidar_truth(cfg.lidar))
    (tmp_path / "project.toml").write_text(text)
    (scanner,) = load_project(tmp_path / "project.toml").config.scanner
    assert scanner.rotation is None and scanner.scans == "scans"


def test_demo_config_is_the_issue_drive() -> None:
    cfg = load_simulation_config(REPO / "configs" / "spinning_demo.toml")
    lidar = cfg.lidar
    truth = lidar_truth(lidar)
    off_deg = np.degrees(matrix_to_rpy(truth.R_body_lidar @ truth.C.T))
    assert np.all((np.abs(off_deg) >= 1.0) & (np.abs(off_deg) <= 3.0))
    assert 0.02 <= np.linalg.norm(truth.nominal_lever_arm - truth.lever_arm) <= 0.04
    assert 0.005 <= lidar.time_offset_s <= 0.010
    assert lidar.rings == 16 and lidar.rate_hz == 10 and 0.01 <= lidar.range_noise_m <= 0.03
    assert cfg.drive.lane_changes >= 1 and [r.direction for r in cfg.runs] == ["forward",
                                                                               "reverse"]


def test_128_rings_at_20_hz(tmp_path: Path) -> None:
    cfg = parse_simulation_config(_config(0.01, rings=128, rate_hz=20, columns=128,
                                          vertical_fov_deg=[-22.5, 22.5], scan_stride=60))
    out = simulate(cfg, tmp_path)
    scans = list(read_scans(out.out_dir / "scans"))
    assert len(scans) >= 4
    assert np.diff([s.stamp for s in scans]) == pytest.approx(60 * 0.05, abs=1e-6)
    assert all(np.ptp(s.t) < 0.05 for s in scans)
    rings = np.unique(np.concatenate([s.ring for s in scans]))
    assert len(rings) > 100 and rings.max() < 128
    elevation = np.degrees(np.arcsin(scans[0].x_lidar[:, 2] / np.linalg.norm(scans[0].x_lidar,
                                                                              axis=1)))
    np.testing.assert_allclose(elevation, -22.5 + 45.0 / 127 * scans[0].ring, atol=1e-4)


def test_cli_simulates_a_spinning_lidar(tmp_path: Path) -> None:
    import subprocess
    import sys
    import tomllib

    config = _config(0.01, scan_stride=40)
    lines = [f"seed = {config['seed']}"]
    for section in ("world", "drive", "lidar"):
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in config[section].items()]
    for run in config["runs"]:
        lines += ["[[runs]]"] + [f"{k} = {json.dumps(v)}" for k, v in run.items()]
    (tmp_path / "sim.toml").write_text("\n".join(lines) + "\n")
    assert tomllib.loads((tmp_path / "sim.toml").read_text())["lidar"]["scan_stride"] == 40
    res = subprocess.run([sys.executable, "-m", "graphcal.cli", "simulate", tmp_path / "sim.toml",
                          tmp_path / "out"], check=False, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    n_files = len(list((tmp_path / "out" / "scans").glob("*.pcd")))
    assert n_files > 0 and f"in {n_files} scans" in res.stdout
    assert len(list(read_scans(tmp_path / "out" / "scans"))) == n_files
