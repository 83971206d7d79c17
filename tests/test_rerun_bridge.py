"""Rerun bridge: a recording with every method verifies with the rerun CLI and reads back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from graphcal.errors import ConfigError, OutputError
from graphcal.plots import RUN_PALETTE, residual_bin_edges
from graphcal.recording import DeferredRecorder, Recorder
from graphcal.rerun_bridge import RerunRecorder, residual_colors
from graphcal.result import IterationStats
from graphcal.sections import (
    densest_facade,
    section_coordinates,
    select_cross_section,
    thin_evenly,
)

RERUN_CLI = Path(sys.executable).with_name("rerun")
RUNS = ("run_1", "run 2")  # a space: entity path parts are escaped
SCANS = 25  # of the spinning lidar whose odometry is recorded against the INS


def facade_scene(rng: np.random.Generator, offset_m: float) -> np.ndarray:
    """A facade in the plane y = 10 (normal north), 20 m long, 8 m high, plus a road."""
    n = 3000
    x, z = rng.uniform(-10, 10, n), rng.uniform(0, 8, n)
    facade = np.column_stack([x, np.full(n, 10.0 + offset_m), z])
    road = np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-5, 9, n), np.zeros(n)])
    return np.vstack([facade, road])


def record_session(rec: Recorder) -> None:
    """Every Recorder method once, on a small synthetic scene."""
    rng = np.random.default_rng(1)
    rec.world_axes()
    rec.world_axes()  # once only
    clouds = {run: facade_scene(rng, 0.05 * i) for i, run in enumerate(RUNS)}
    for i, (run, p) in enumerate(clouds.items()):
        rec.cloud("before", run, i, p, max_points=1000)
        rec.cloud("after", run, i, p - [0.0, 0.05 * i, 0.0], max_points=1000)
        t = np.linspace(0, 1, 50)[:, None]
        rec.trajectory("navigation", run, np.hstack([20 * t - 10, np.zeros_like(t), 2 + 0 * t]))
        rec.trajectory("corrected", run, np.hstack([20 * t - 10, 0.01 + 0 * t, 2 + 0 * t]), i)
        normals = np.tile([0.0, 1.0, 0.0], (20, 1))
        rec.patches(run, rng.uniform(-10, 10, (20, 3)), normals, np.ones(20), i)
        nodes = 300_000 + np.arange(10.0)
        rec.trajectory_sigma(run, nodes, np.tile([0.02, 0.02, 0.03], (10, 1)),
                             np.tile([0.007, 0.009, 0.013], (10, 1)) * (1 + i))
    t = np.linspace(0.0, 1.0, SCANS)[:, None]
    ins = np.hstack([20 * t - 10, np.zeros_like(t), 2 + 0 * t])
    rec.odometry_vs_ins("VLP-16", 300_000 + 10 * t[:, 0], ins + [0.0, 0.1, 0.0] * t, ins,
                        ins + 0.01)
    p1 = rng.uniform(-10, 10, (30, 3))
    rec.correspondences("before", p1, p1 + 0.05, rng.normal(0, 0.05, 30))
    rec.correspondences("after", p1, p1 + 0.01, rng.normal(0, 0.01, 30))
    origin, normal = np.array([0.0, 10.0, 4.0]), np.array([1.0, 0.0, 0.0])
    rec.cross_section("before", clouds, origin, normal, 0.5)
    rec.cross_section("after", clouds, origin, normal, 0.5)
    for i in range(3):
        rec.iteration(i, 0.05 / (i + 1), {"VZ-400": [0.0, 0.1, -0.8]}, 100 + i, 1.0)
    history = [
        IterationStats(i, 0.05 / (i + 1), 100, {"Q120": [0.1, 0.2, 0.3]}, 1.0, 0.5)
        for i in range(4)
    ]
    rec.iterations_columns(history)
    edges = residual_bin_edges(rng.normal(0, 0.05, 200), rng.normal(0, 0.01, 200))
    rec.histogram("before", rng.normal(0, 0.05, 200), edges)
    rec.histogram("after", rng.normal(0, 0.01, 200), edges)


def entity_paths(path: Path) -> set[str]:
    from rerun.chunk import RrdReader

    store = RrdReader(path).store()
    return {_entity(line) for line in store.summary().splitlines() if line.strip()}


def scalar_series(path: Path, entity: str) -> np.ndarray:
    """The Scalars logged on one entity, in the order they were sent."""
    from rerun.chunk import RrdReader

    store = RrdReader(path).store()
    batches = [c.to_record_batch() for c in store.stream() if str(c.entity_path) == entity]
    return np.concatenate([b.column("Scalars:scalars").flatten().to_numpy() for b in batches])


def _entity(summary_line: str) -> str:
    # "{entity_path} rows={n} static=...": paths may hold escaped spaces ("run\\ 2")
    return summary_line.split(" rows=")[0].strip()


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "graphcal.rrd"
    with RerunRecorder.to_file(path) as rec:
        record_session(rec)
        assert not path.exists(), "the .rrd appears only when the recording is complete"
    return path


def test_recording_leaves_only_the_rrd(rrd: Path) -> None:
    assert [p.name for p in rrd.parent.iterdir()] == ["graphcal.rrd"]
    assert rrd.stat().st_size > 0


def test_rerun_cli_verifies_the_recording(rrd: Path) -> None:
    assert RERUN_CLI.exists()
    run = subprocess.run(
        [str(RERUN_CLI), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert "verified without error" in run.stdout + run.stderr


def test_recording_has_every_entity(rrd: Path) -> None:
    paths = entity_paths(rrd)
    expected = {"/world", "/world/axes", "/world/section_plane",
                "/world/before/correspondences", "/world/after/correspondences",
                "/histogram/before", "/histogram/after",
                "/metrics/rms_m", "/metrics/sigma0", "/metrics/correspondences"}  # fmt: skip
    for run in ("run_1", "run\\ 2"):
        for stage in ("before", "after"):
            expected |= {f"/world/{stage}/clouds/{run}", f"/world/{stage}/cross_section/{run}",
                         f"/cross_section/{stage}/{run}"}  # fmt: skip
        expected |= {
            f"/world/trajectories/navigation/{run}",
            f"/world/trajectories/corrected/{run}",
            f"/world/patches/{run}/centroids",
            f"/world/patches/{run}/normals",
        }
    for scanner in ("VZ-400", "Q120"):
        expected |= {f"/metrics/boresight/{scanner}/{a}" for a in ("roll", "pitch", "yaw")}
    expected |= {f"/world/odometry_vs_ins/VLP-16/{k}" for k in ("odometry", "navigation",
                                                                "corrected")}
    expected |= {f"/odometry_minus_ins/VLP-16/{a}" for a in ("east_m", "north_m", "up_m",
                                                             "distance_m")}
    expected |= {f"/trajectory_sigma/{run}/{kind}/{a}" for run in ("run_1", "run\\ 2")
                 for kind in ("smrmsg", "adjusted") for a in ("north_m", "east_m", "down_m")}
    assert expected <= paths, sorted(expected - paths)


def test_recording_contents(rrd: Path) -> None:
    from rerun.chunk import RrdReader

    summary = RrdReader(rrd).store().summary().splitlines()

    def lines(entity: str) -> list[str]:
        return [line for line in summary if _entity(line) == entity]

    assert all("static=True" in line for line in lines("/world/before/clouds/run_1"))
    assert any("ViewCoordinates" in line for line in lines("/world"))
    assert any("residual_m" in line for line in lines("/world/after/correspondences"))
    rms = lines("/metrics/rms_m")
    assert all("iteration" in line for line in rms)
    assert sum(int(line.split("rows=")[1].split()[0]) for line in rms) == 3 + 4
    assert any("BarChart" in line for line in lines("/histogram/after"))
    sigma = lines("/trajectory_sigma/run_1/adjusted/down_m")
    assert sigma and all("timelines=['gps_time']" in line for line in sigma)
    np.testing.assert_allclose(scalar_series(rrd, "/trajectory_sigma/run_1/adjusted/down_m"),
                               0.013)
    drift = lines("/odometry_minus_ins/VLP-16/north_m")
    assert drift and all("timelines=['scan', 'scan_time']" in line for line in drift)
    north = scalar_series(rrd, "/odometry_minus_ins/VLP-16/north_m")
    np.testing.assert_allclose(north, np.linspace(0.0, 0.1, SCANS), atol=1e-12)
    distance = scalar_series(rrd, "/odometry_minus_ins/VLP-16/distance_m")
    np.testing.assert_allclose(distance, north, atol=1e-12)


def test_disabled_recorder_writes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    rec = Recorder.disabled()
    assert not rec.enabled and rec.path is None
    record_session(rec)
    rec.close()
    assert list(tmp_path.iterdir()) == []


def test_exception_in_the_block_leaves_no_rrd(tmp_path: Path) -> None:
    path = tmp_path / "graphcal.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        with RerunRecorder.to_file(path) as rec:
            rec.world_axes()
            rec.cloud("before", "r", 0, np.zeros((10, 3)), 10)
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_abort_keeps_an_older_recording(tmp_path: Path) -> None:
    path = tmp_path / "graphcal.rrd"
    path.write_bytes(b"old")
    rec = RerunRecorder.to_file(path)
    rec.world_axes()
    rec.abort()
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["graphcal.rrd"]


def test_a_deferred_recording_is_the_same_recording(rrd: Path, tmp_path: Path) -> None:
    """DeferredRecorder keeps every call and makes the .rrd on close: the same entities and
    series as the recorder it defers to; until then no .rrd, only its hidden folder of clouds
    (one file a cloud), which goes with the close."""
    path = tmp_path / "graphcal.rrd"
    with DeferredRecorder(lambda: RerunRecorder.to_file(path), path) as rec:
        assert rec.enabled and rec.path == path
        record_session(rec)
        (spill,) = tmp_path.iterdir()
        assert spill.name.startswith(".graphcal.rrd.")
        assert len(list(spill.glob("cloud_*.npy"))) == 2 * len(RUNS)
    assert [p.name for p in tmp_path.iterdir()] == ["graphcal.rrd"]
    assert entity_paths(path) == entity_paths(rrd)
    for entity in ("/odometry_minus_ins/VLP-16/north_m", "/metrics/rms_m",
                   "/trajectory_sigma/run_1/adjusted/down_m"):
        np.testing.assert_allclose(scalar_series(path, entity), scalar_series(rrd, entity))


def test_a_deferred_recording_aborted_writes_nothing(tmp_path: Path) -> None:
    path = tmp_path / "graphcal.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        with DeferredRecorder(lambda: RerunRecorder.to_file(path), path) as rec:
            record_session(rec)
            raise RuntimeError("boom")
    assert not rec.enabled and list(tmp_path.iterdir()) == []


def test_a_deferred_recording_checks_its_folder_before_the_solve(tmp_path: Path) -> None:
    (tmp_path / "taken").write_text("a file, not a folder")
    with pytest.raises(OutputError, match="cannot create the rerun recording"):
        DeferredRecorder(lambda: pytest.fail("opened"), tmp_path / "taken" / "graphcal.rrd")


def test_connect_rejects_a_bad_url() -> None:
    with pytest.raises(ConfigError, match="--rerun-connect"):
        RerunRecorder.connect("http://localhost:9876")


def test_select_cross_section_and_section_coordinates() -> None:
    p = np.array([[0.0, 0.0, 1.0], [0.2, 5.0, 2.0], [-0.3, 1.0, 0.0], [1.0, 0.0, 0.0]])
    mask = select_cross_section(p, origin=[0.0, 0.0, 0.0], normal=[2.0, 0.0, 0.7], width_m=0.5)
    assert mask.tolist() == [True, True, False, False]
    sh = section_coordinates(p[mask], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    assert sh == pytest.approx(np.array([[0.0, 1.0], [5.0, 2.0]]))
    with pytest.raises(ValueError):
        select_cross_section(p, [0, 0, 0], [0, 0, 1], 0.5)


def test_densest_facade_cuts_across_the_biggest_facade() -> None:
    rng = np.random.default_rng(3)
    # a long facade facing north at y = 10 (many points), a short one facing east, a roof
    big = np.column_stack([np.linspace(-8, 8, 40), np.full(40, 10.0), rng.uniform(1, 7, 40)])
    small = np.column_stack([np.full(5, 30.0), np.linspace(0, 2, 5), np.full(5, 3.0)])
    roof = np.array([[0.0, 0.0, 9.0]])
    centroids = np.vstack([big, small, roof])
    normals = np.vstack(
        [np.tile([0.0, -1.0, 0.02], (40, 1)), np.tile([1.0, 0.0, 0.0], (5, 1)), [[0.0, 0.0, 1.0]]]
    )
    counts = np.r_[np.full(40, 200), np.full(5, 500), [10_000]]
    plane = densest_facade(centroids, normals, counts)
    assert plane is not None
    assert abs(plane.facade_normal[1]) == pytest.approx(1.0, abs=1e-3)
    assert abs(plane.normal[0]) == pytest.approx(1.0, abs=1e-3) and plane.normal[2] == 0.0
    assert plane.origin[1] == pytest.approx(10.0)
    assert plane.n_points > 4000
    assert densest_facade(roof, [[0.0, 0.0, 1.0]], [5]) is None


def test_pure_helpers() -> None:
    idx = thin_evenly(10, 4)
    assert idx[0] == 0 and idx[-1] == 9 and len(idx) == 4
    assert thin_evenly(3, 10).tolist() == [0, 1, 2]
    colors = residual_colors([0.0, -0.05, 1.0, np.nan], scale_m=0.05)
    assert colors.dtype == np.uint8 and colors.shape == (4, 3)
    assert (colors[1] == colors[2]).all() and (colors[0] != colors[1]).any()
    assert RUN_PALETTE.shape[1] == 3 and len({tuple(c) for c in RUN_PALETTE}) == len(RUN_PALETTE)
    edges = residual_bin_edges(np.array([-0.02, 0.01]), bins=10)
    assert len(edges) == 11 and edges[0] == pytest.approx(-edges[-1])


def test_a_chunk_draws_its_own_stretch_of_the_shared_trajectory() -> None:
    """A spinning lidar's chunks share the drive's nodes; each draws the nodes bracketing its
    shots, not the whole drive again (which a 40-chunk recording once held 25 times over)."""
    from types import SimpleNamespace

    from graphcal.model import RunGeometry
    from graphcal.recording import _navigation_at_nodes
    from graphcal.trajectory import LocalTrajectory

    time = np.linspace(0.0, 10.0, 201)
    local = LocalTrajectory(time, np.column_stack([8.0 * time, 0 * time, 0 * time]),
                            np.repeat(np.eye(3)[None], len(time), axis=0))
    drive = SimpleNamespace(local=local)
    nodes = np.arange(0.0, 10.5, 1.0)
    t = np.linspace(3.2, 5.5, 50)
    chunk = RunGeometry("chunk_4", 0, 0, t, np.zeros((50, 3)), np.zeros((50, 3)),
                        np.repeat(np.eye(3)[None], 50, axis=0), nodes)
    k, p = _navigation_at_nodes(drive, chunk)
    np.testing.assert_array_equal(k, [3, 4, 5, 6])
    np.testing.assert_allclose(p[:, 0], 8.0 * nodes[k])
    whole = RunGeometry("run_1", 0, 0, nodes.copy(), np.zeros((11, 3)), np.zeros((11, 3)),
                        np.repeat(np.eye(3)[None], 11, axis=0), nodes)
    np.testing.assert_array_equal(_navigation_at_nodes(drive, whole)[0], np.arange(11))


class _SectionRecorder(Recorder):
    """Keeps what the pipeline sends for the before/after cross-section."""

    def __init__(self) -> None:
        self.sections: dict[str, dict[str, np.ndarray]] = {}

    @property
    def enabled(self) -> bool:
        return True

    def cross_section(self, stage, points_by_run, origin, normal, width_m, run_indices=None):
        self.sections[stage] = {k: np.asarray(v) for k, v in points_by_run.items()}
        self.plane = (np.asarray(origin), np.asarray(normal), width_m)


def test_the_cross_section_holds_every_point_of_its_slab_before_and_after(tmp_path_factory):
    """The clouds before are not kept through the solve (a city's would be gigabytes): the
    section's slab is georeferenced again at the end. It must hold the very points the whole
    clouds would have given, before and after."""
    from sims import simulate_small, small_street

    import graphcal
    from graphcal.adjustment import Adjustment
    from graphcal.model import georeference_run
    from graphcal.pipeline import calibrate

    sim = simulate_small(tmp_path_factory, "section", small_street(4, (0.3, -0.2, 0.4)))
    project = graphcal.load_project(sim.project, {"solver": {"max_iterations": 2,
                                                                  "jackknife": "off"}})
    rec = _SectionRecorder()
    calib = calibrate(project, "joint", recorder=rec)
    origin, normal, width = rec.plane
    initial = Adjustment(calib.problem).initial_estimate()
    for stage, est in (("before", initial), ("after", calib.solution.estimate)):
        assert set(rec.sections[stage]) == {r.name for r in calib.problem.runs}
        for r in calib.problem.runs:
            full = georeference_run(r, est)
            expected = full[select_cross_section(full, origin, normal, width)]
            assert len(expected) > 0
            np.testing.assert_array_equal(rec.sections[stage][r.name], expected)
