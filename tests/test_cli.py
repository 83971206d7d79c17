"""The graphcal command through its real entry point: every command, every promise to a user."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest
from sims import small_street

SMALL_SIM = small_street(5, (0.04, -0.03, 0.1))


def graphcal(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "graphcal.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=600)


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli")
    (root / "small.toml").write_text(SMALL_SIM)
    out = graphcal("simulate", root / "small.toml", root / "data", "--quiet")
    assert out.returncode == 0, out.stderr
    return root / "data"


@pytest.fixture(scope="module")
def calibrated(drive, tmp_path_factory) -> Path:
    hashes = {p.name: digest(p) for p in drive.iterdir()}
    out = tmp_path_factory.mktemp("calib") / "out"
    res = graphcal("calibrate", drive / "project.toml", "--out", out)
    assert res.returncode == 0, res.stderr
    assert {p.name: digest(p) for p in drive.iterdir()} == hashes, "inputs were modified"
    return out


def test_version():
    out = graphcal("--version")
    assert out.returncode == 0 and out.stdout.startswith("graphcal ")


def test_config_lists_every_stage():
    out = graphcal("config")
    assert out.returncode == 0
    for key in ("trajectory.path", "solver.node_interval_s", "matching.search_radius_m",
                "patches.cell_size_m"):
        assert key in out.stdout


def test_calibrate_writes_the_result_file_of_the_conventions(calibrated):
    data = json.loads((calibrated / "calibration.json").read_text())
    assert data["mode"] == "joint"
    sc = data["scanners"]["VZ-400"]
    assert len(sc["boresight_rpy_deg"]) == 3 and len(sc["boresight_sigma_deg"]) == 3
    assert len(sc["lever_arm_m"]) == 3
    assert data["observations"] > 100
    assert data["residual_std_m"]["after"] < data["residual_std_m"]["before"]
    assert data["iterations"] >= 1 and data["runtime_s"] > 0
    for name in ("protocol.txt", "residuals.png", "sbet_adjusted.out", "smrmsg_adjusted.out",
                 "graphcal.rrd", "config_effective.json"):
        assert (calibrated / name).stat().st_size > 0
    assert not list(calibrated.glob("*.part")) and not list(calibrated.glob(".*.part"))


def test_calibrate_writes_the_corrected_trajectorys_accuracy(drive, calibrated):
    """smrmsg_adjusted.out: an smrmsg record for every record of sbet_adjusted.out; inside the
    runs the adjustment's sigmas (below the navigation's), outside them the input's as it was."""
    from graphcal.io.sbet import read_sbet, read_smrmsg

    sbet = read_sbet(calibrated / "sbet_adjusted.out")
    after = read_smrmsg(calibrated / "smrmsg_adjusted.out")
    before = read_smrmsg(drive / "smrmsg.out")
    np.testing.assert_array_equal(after.time, sbet.time)
    t_runs = [laspy.read(p).gps_time for p in sorted(drive.glob("run_*.las"))]
    inside = np.any([(after.time > t.min() + 1) & (after.time < t.max() - 1) for t in t_runs],
                    axis=0)
    assert inside.any() and (~inside).any()
    nav = np.stack([np.interp(after.time, before.time, c) for c in before.position_rms.T], -1)
    # the runs' patches fix height and cross-track: every axis tighter than the navigation says
    assert np.all(after.position_rms[inside] < nav[inside]), after.position_rms[inside].max(0)
    outside = ~np.any([(after.time >= t.min() - 2) & (after.time <= t.max() + 2)
                       for t in t_runs], axis=0)
    np.testing.assert_allclose(after.position_rms[outside], nav[outside], rtol=1e-9)
    protocol = (calibrated / "protocol.txt").read_text()
    assert "Adjusted N/E/D [cm]" in protocol
    runs = json.loads((calibrated / "calibration.json").read_text())["corrections"]
    for run in runs:
        sigma = run["position_sigma_m"]
        assert np.all(np.less(sigma["adjusted"], sigma["navigation"])), run


def test_calibration_is_close_to_the_truth(drive, calibrated):
    truth = json.loads((drive / "truth.json").read_text())
    data = json.loads((calibrated / "calibration.json").read_text())
    err = np.subtract(data["scanners"]["VZ-400"]["boresight_rpy_deg"],
                      truth["scanner"]["true_boresight_rpy_deg"])
    sigma = np.asarray(data["scanners"]["VZ-400"]["boresight_sigma_deg"])
    # a short street: few observations, so the promise is the reported uncertainty
    assert np.all(np.abs(err) < 3 * sigma), (err, sigma)
    assert np.all(np.abs(err[:2]) < 0.02) and abs(err[2]) < 0.1, err


def test_report_prints_the_stored_protocol(calibrated):
    out = graphcal("report", calibrated)
    assert out.returncode == 0
    assert out.stdout.strip() == (calibrated / "protocol.txt").read_text().strip()
    assert "Number of observations" in out.stdout


def test_existing_output_needs_force(drive, calibrated):
    out = graphcal("calibrate", drive / "project.toml", "--out", calibrated)
    assert out.returncode == 1
    assert "--force" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) <= 2


def test_never_writes_into_the_input_folder(drive):
    out = graphcal("calibrate", drive / "project.toml", "--out", drive)
    assert out.returncode == 1 and "input folder" in out.stderr


def test_adjust_writes_corrected_points_keeping_every_attribute(drive, calibrated, tmp_path):
    hashes = {p.name: digest(p) for p in drive.iterdir()}
    out = tmp_path / "adjusted"
    res = graphcal("adjust", drive / "project.toml", "--calibration",
                   calibrated / "calibration.json", "--out", out, "--no-rerun", "--quiet")
    assert res.returncode == 0, res.stderr
    assert {p.name: digest(p) for p in drive.iterdir()} == hashes
    data = json.loads((out / "calibration.json").read_text())
    assert data["mode"] == "strip"
    calib = json.loads((calibrated / "calibration.json").read_text())
    # held as calibrated (to the last bits of a degree -> radian -> degree round trip)
    np.testing.assert_allclose(data["scanners"]["VZ-400"]["boresight_rpy_deg"],
                               calib["scanners"]["VZ-400"]["boresight_rpy_deg"], rtol=0,
                               atol=1e-12)
    src = laspy.read(drive / "run_1.las")
    adj = laspy.read(out / "run_1_adjusted.las")
    assert len(adj.points) == len(src.points)
    for dim in src.point_format.dimension_names:
        if dim not in ("X", "Y", "Z"):
            assert np.array_equal(src[dim], adj[dim]), dim
    assert (out / "sbet_adjusted.out").stat().st_size == (drive / "sbet.out").stat().st_size
    # the adjusted points lie on the simulator's true surfaces, the exported ones do not
    for name in sorted(p.name for p in drive.glob("run_*.las")):
        before, after = plane_distances(drive, drive / name, out / name.replace(".las",
                                                                                "_adjusted.las"))
        rms_before, rms_after = np.sqrt(np.mean(before**2)), np.sqrt(np.mean(after**2))
        print(f"{name}: distance to the true planes {1000 * rms_before:.1f} -> "
              f"{1000 * rms_after:.1f} mm RMS")
        # measured 19-38 -> 4.5-4.9 mm (ratio 0.13-0.24) with 5 mm range noise
        assert rms_after < 0.4 * rms_before, name
        assert rms_after < 0.0075, name


def plane_distances(drive: Path, *clouds: Path) -> list[np.ndarray]:
    """Distances of the same shots in each cloud to the simulated world's true planes.

    Only shots whose closest true surface is the same plane in every cloud (not clutter) count.
    """
    from graphcal.geodesy import LocalFrame
    from graphcal.io.las import read_points
    from graphcal.simulate.config import parse_simulation_config
    from graphcal.simulate.run import make_world

    truth = json.loads((drive / "truth.json").read_text())
    lf = truth["local_frame"]
    frame = LocalFrame(np.radians(lf["lat_deg"]), np.radians(lf["lon_deg"]), lf["height_m"])
    world = make_world(parse_simulation_config(truth["simulation_config"]))
    distances, planes = [], []
    for path in clouds:
        cloud = read_points(path)
        d, plane = world.plane_distance(frame.ecef_to_local(cloud.crs.to_ecef(*cloud.xyz.T)))
        distances.append(d)
        planes.append(plane)
    same = np.all([p == planes[0] for p in planes], axis=0) & (planes[0] >= 0)
    assert same.mean() > 0.6, "most shots should lie on the world's planes"
    return [d[same] for d in distances]


def test_truncated_sbet_is_one_line_exit_1(drive, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    for p in drive.iterdir():
        (bad / p.name).write_bytes(p.read_bytes())
    sbet = bad / "sbet.out"
    sbet.write_bytes(sbet.read_bytes()[:-13])
    out = graphcal("calibrate", bad / "project.toml", "--out", tmp_path / "o")
    assert out.returncode == 1
    assert "sbet.out" in out.stderr and "truncated" in out.stderr
    assert "Traceback" not in out.stderr


def project_elsewhere(drive: Path, folder: Path, text: str | None = None) -> Path:
    """The drive's project (or ``text``, a variant of it) in another folder, paths absolute."""
    text = (drive / "project.toml").read_text() if text is None else text
    text = text.replace('path = "', f'path = "{drive}/').replace('accuracy = "', f'accuracy = "{drive}/')
    text = text.replace('runs = ["', f'runs = ["{drive}/').replace('", "', f'", "{drive}/')
    project = folder / "project.toml"
    project.write_text(text)
    return project


def test_unknown_key_in_project_is_named(drive, tmp_path):
    text = (drive / "project.toml").read_text().replace("[trajectory]", "[trajectory]\nbogus = 1")
    out = graphcal("calibrate", project_elsewhere(drive, tmp_path, text), "--out", tmp_path / "o")
    assert out.returncode == 1 and "trajectory.bogus" in out.stderr


def test_options_override_the_project_only_when_given(drive, tmp_path):
    """Issue 9: without --mode / --rerun the project's [solver] mode and [output] rerun hold."""
    project = project_elsewhere(drive, tmp_path, (drive / "project.toml").read_text()
                                + '\n[solver]\nmode = "boresight-only"\nmax_iterations = 2\n'
                                + "\n[output]\nrerun = false\n")
    for args, mode, rrd in (((), "boresight-only", False),
                            (("--mode", "joint", "--rerun"), "joint", True)):
        out = tmp_path / mode
        res = graphcal("calibrate", project, "--out", out, "--quiet", *args)
        assert res.returncode == 0, res.stderr
        assert json.loads((out / "calibration.json").read_text())["mode"] == mode, args
        effective = json.loads((out / "config_effective.json").read_text())
        assert effective["solver"]["mode"] == mode and effective["output"]["rerun"] == rrd
        assert (out / "graphcal.rrd").exists() == rrd, args
        # the trajectory's accuracy only where the trajectory was adjusted
        assert (out / "smrmsg_adjusted.out").exists() == (mode == "joint"), args


def test_recording_passes_rerun_verify(calibrated):
    rerun = Path(sys.executable).parent / "rerun"
    out = subprocess.run([str(rerun), "rrd", "verify", str(calibrated / "graphcal.rrd")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr


def test_the_recording_is_made_after_the_solve(drive, tmp_path):
    """A file recording does not import rerun (about 90 MB) until the solve and the outputs are
    done, and the calibration's points are let go first: the peak memory is the solve's."""
    script = (
        "import sys, graphcal.adjustment as a\n"
        "solve = a.Adjustment.solve\n"
        "def watched(self):\n"
        "    out = solve(self)\n"
        "    print('rerun imported by the end of the solve:', 'rerun' in sys.modules)\n"
        "    return out\n"
        "a.Adjustment.solve = watched\n"
        "from graphcal.cli import app\n"
        f"app(['calibrate', {str(drive / 'project.toml')!r}, '--out', {str(tmp_path / 'o')!r}, "
        "'--quiet'])\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    assert "rerun imported by the end of the solve: False" in done.stdout
    assert (tmp_path / "o" / "graphcal.rrd").stat().st_size > 0


def test_interrupt_leaves_no_half_written_file(drive, tmp_path):
    import signal
    import time

    out = tmp_path / "interrupted"
    # A shell starts a background job with SIGINT ignored, and the child would inherit that
    # (the suite run with `make test &` saw the calibration finish, exit 0): a user's Ctrl-C
    # meets the default handler, so the child gets it back.
    proc = subprocess.Popen([sys.executable, "-m", "graphcal.cli", "calibrate",
                             str(drive / "project.toml"), "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not out.exists() and time.time() < deadline:  # wait until it is working
        time.sleep(0.1)
    time.sleep(0.3)  # calibrate writes its first file within ~2 s of making the folder
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == []
