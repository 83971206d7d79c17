"""Scan readers (PCD, PLY, Leo .bin, ROS bags, MCAP), the time rules, Unix -> GPS, the Leo drive."""

from __future__ import annotations

import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from graphcal.config import CsvTrajectoryConfig, parse_config
from graphcal.errors import ConfigError, InputError
from graphcal.io.csv_trajectory import read_csv_trajectory
from graphcal.io.pcd import lzf_decompress, read_pcd, write_pcd
from graphcal.io.ply import read_ply
from graphcal.io.scans import read_scans, scan_index, unix_to_gps, unix_to_gps_offset_s

LEO = Path(__file__).resolve().parents[2] / "shared/data/real/leo_vlp16"
SOW0 = 388800.25      # a GPS second of week used as a stamp


def _gps_reference(unix_s: float) -> tuple[int, float]:
    """GPS week and second of week by date arithmetic (18 leap seconds: dates after 2017)."""
    gps = (datetime.fromtimestamp(unix_s, UTC)
           - datetime(1980, 1, 6, tzinfo=UTC)).total_seconds() + 18
    return int(gps // 604800), gps % 604800


def _cloud(n: int = 500, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    xyz[::7] = 1.0  # repeated records: LZF back-references
    return {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
            "intensity": rng.uniform(0, 255, n).astype(np.float32),
            "ring": (np.arange(n) % 16).astype(np.uint16),
            "time": np.linspace(0.0, 0.0999, n).astype(np.float32)}


# -------------------------------------------------------------------------------- time base
def test_unix_to_gps_across_the_2017_leap_second() -> None:
    # GPS week 1930 began on Sunday 2017-01-01 00:00:00 GPS, when GPS led UTC by 18 s (17 before)
    sow, week = unix_to_gps(np.array([1483228800.0, 1483228799.0]))
    assert week.tolist() == [1930, 1930]
    assert sow.tolist() == [18.0, 16.0]
    sow_ns, week_ns = unix_to_gps(np.array([1483228800_000000000, 1483228799_000000000]))
    assert week_ns.tolist() == [1930, 1930] and sow_ns.tolist() == [18.0, 16.0]


def test_unix_ns_to_gps_is_exact_and_agrees_with_date_arithmetic() -> None:
    ns = 1766566979_057446656                       # a Leo stamp
    sow, week = unix_to_gps(np.int64(ns))
    ref_week, ref_sow = _gps_reference(ns // 1_000_000_000)
    assert int(week) == ref_week
    assert float(sow) == pytest.approx(ref_sow + 0.057446656, abs=1e-9)


def test_unix_offset_for_a_csv_trajectory_in_unix_time() -> None:
    t_unix = 1766566967.56
    offset = unix_to_gps_offset_s(t_unix)
    assert offset == round(offset)
    _, sow = _gps_reference(t_unix)
    assert t_unix + offset == pytest.approx(sow, abs=1e-6)


# ------------------------------------------------------------------------------------ PCD
@pytest.mark.parametrize("ascii", [False, True])
def test_pcd_round_trip_with_own_writer(tmp_path: Path, ascii: bool) -> None:
    fields = _cloud()
    write_pcd(tmp_path / "a.pcd", fields, ascii=ascii)
    raw = read_pcd(tmp_path / "a.pcd")
    for k, v in fields.items():
        np.testing.assert_array_equal(raw.fields[k].astype(v.dtype), v)


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_written_by_open3d_reads_with_its_time_field(tmp_path: Path, mode: str) -> None:
    fields = _cloud(3000)
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(np.stack([fields["x"], fields["y"], fields["z"]], 1))
    pc.point["time"] = o3d.core.Tensor(fields["time"].astype(np.float64)[:, None])
    pc.point["intensity"] = o3d.core.Tensor(fields["intensity"][:, None])
    path = tmp_path / f"{SOW0:.6f}.pcd"
    o3d.t.io.write_point_cloud(str(path), pc, write_ascii=mode == "ascii",
                               compressed=mode == "binary_compressed")
    assert f"DATA {mode}".encode() in path.read_bytes()[:400]
    (scan,) = read_scans(tmp_path)
    np.testing.assert_allclose(scan.x_lidar[:, 0], fields["x"], atol=1e-6 if mode == "ascii" else 0)
    np.testing.assert_allclose(scan.t, SOW0 + fields["time"].astype(np.float64), atol=1e-9)
    assert scan.stamp == SOW0
    np.testing.assert_allclose(scan.intensity, fields["intensity"], rtol=1e-6)


def test_lzf_rejects_corrupt_and_short_data() -> None:
    with pytest.raises(InputError, match="corrupt LZF"):
        lzf_decompress(bytes([0x20 | 0x1F, 0xFF]), 100)       # back-reference before the start
    with pytest.raises(InputError, match="gives 2 bytes, the header promises 10"):
        lzf_decompress(bytes([1, 65, 66]), 10)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200), st.integers(0, 400))
def test_lzf_fuzz_never_fails_other_than_input_error(data: bytes, size: int) -> None:
    try:
        out = lzf_decompress(data, size)
    except InputError:
        return
    assert len(out) == size


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 255), st.booleans())
def test_damaged_compressed_pcd_is_an_input_error_or_a_cloud(tmp_path_factory, position: int,
                                                              value: int, cut: bool) -> None:
    path = tmp_path_factory.mktemp("fuzz") / "a.pcd"
    if not _COMPRESSED:
        pc = o3d.t.geometry.PointCloud()
        fields = _cloud(400)
        pc.point.positions = o3d.core.Tensor(np.stack([fields["x"], fields["y"], fields["z"]], 1))
        pc.point["time"] = o3d.core.Tensor(fields["time"][:, None])
        o3d.t.io.write_point_cloud(str(path), pc, compressed=True)
        _COMPRESSED.append(path.read_bytes())
    blob = bytearray(_COMPRESSED[0])
    position %= len(blob)
    if cut:
        blob = blob[:position]
    else:
        blob[position] = value
    path.write_bytes(bytes(blob))
    try:
        raw = read_pcd(path)
    except InputError as exc:
        assert str(path) in str(exc)
        return
    assert all(len(v) == 400 for v in raw.fields.values())


_COMPRESSED: list[bytes] = []


def test_truncated_and_foreign_pcd_are_named(tmp_path: Path) -> None:
    write_pcd(tmp_path / "a.pcd", _cloud())
    blob = (tmp_path / "a.pcd").read_bytes()
    (tmp_path / "a.pcd").write_bytes(blob[:-100])
    with pytest.raises(InputError, match=r"a\.pcd: .*truncated"):
        read_pcd(tmp_path / "a.pcd")
    (tmp_path / "a.pcd").write_bytes(b"hello\n" * 10)
    with pytest.raises(InputError, match=r"a\.pcd: .*not a PCD"):
        read_pcd(tmp_path / "a.pcd")


# ------------------------------------------------------------------------------------ PLY
def test_ply_binary_from_open3d_and_ascii(tmp_path: Path) -> None:
    fields = _cloud(800)
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(np.stack([fields["x"], fields["y"], fields["z"]], 1))
    pc.point["t"] = o3d.core.Tensor(fields["time"].astype(np.float64)[:, None] + SOW0)
    o3d.t.io.write_point_cloud(str(tmp_path / "b.ply"), pc, write_ascii=False)
    raw = read_ply(tmp_path / "b.ply")
    np.testing.assert_array_equal(raw.fields["y"], fields["y"])
    assert [i.n_points for i in scan_index(tmp_path)] == [800]
    (scan,) = read_scans(tmp_path)               # absolute GPS seconds of week in 't'
    np.testing.assert_allclose(scan.t, SOW0 + fields["time"].astype(np.float64), atol=1e-9)
    assert scan.stamp == pytest.approx(SOW0)

    text = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n" \
           "property float z\nproperty double timestamp\nend_header\n1 2 3 0.01\n4 5 6 0.02\n"
    (tmp_path / "b.ply").unlink()
    (tmp_path / f"{SOW0}.ply").write_text(text)
    (scan,) = read_scans(tmp_path)
    np.testing.assert_allclose(scan.x_lidar, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(scan.t, [SOW0 + 0.01, SOW0 + 0.02])


def test_ply_mesh_and_big_endian_are_refused(tmp_path: Path) -> None:
    head = "ply\nformat {}\nelement vertex 1\nproperty float x\n{}end_header\n"
    (tmp_path / "m.ply").write_text(head.format("ascii 1.0", "element face 1\n"
                                                "property list uchar int vertex_indices\n"))
    with pytest.raises(InputError, match="m.ply: .*list property"):
        read_ply(tmp_path / "m.ply")
    (tmp_path / "m.ply").write_text(head.format("binary_big_endian 1.0", ""))
    with pytest.raises(InputError, match="binary_big_endian"):
        read_ply(tmp_path / "m.ply")


# ------------------------------------------------------------------------------ time rules
def test_time_relative_to_a_sec_nsec_name_and_absolute_unix(tmp_path: Path) -> None:
    fields = _cloud(100)
    stamp_ns = 1766566979_057446656
    write_pcd(tmp_path / "1766566979_57446656.pcd", fields)   # NSEC not zero-padded
    (scan,) = read_scans(tmp_path)
    week, sow = _gps_reference(stamp_ns // 1_000_000_000)
    assert scan.gps_week == week
    assert scan.stamp == pytest.approx(sow + 0.057446656, abs=1e-6)
    np.testing.assert_allclose(scan.t - scan.stamp, fields["time"], atol=1e-6)

    absolute = dict(fields, time=stamp_ns * 1e-9 + fields["time"].astype(np.float64))
    write_pcd(tmp_path / "1766566979_57446656.pcd", absolute)  # float Unix seconds
    (scan_abs,) = read_scans(tmp_path)
    np.testing.assert_allclose(scan_abs.t, scan.t, atol=1e-6)

    ns = stamp_ns + np.round(fields["time"].astype(np.float64) * 1e9).astype(np.uint64)
    write_pcd(tmp_path / "1766566979_57446656.pcd", dict(fields, time=ns))  # uint64 Unix ns
    (scan_ns,) = read_scans(tmp_path)
    np.testing.assert_allclose(scan_ns.t, scan.t, atol=1e-8)
    assert scan_ns.gps_week == week


def test_time_rules_refuse_inconsistent_scans(tmp_path: Path) -> None:
    fields = _cloud(100)
    write_pcd(tmp_path / "000001.pcd", fields)                  # relative, but no stamp
    with pytest.raises(InputError, match="000001.pcd: .*relative.*no stamp"):
        list(read_scans(tmp_path))
    write_pcd(tmp_path / "000001.pcd", dict(fields, time=fields["time"] + np.float32(5000)))
    with pytest.raises(InputError, match="000001.pcd"):
        list(read_scans(tmp_path, time_base="relative"))
    (tmp_path / "000001.pcd").unlink()
    write_pcd(tmp_path / f"{SOW0}.pcd", dict(fields, time=fields["time"].astype(np.float64)
                                             + SOW0 + 60.0))   # a minute from its stamp
    with pytest.raises(InputError, match=r"\+60\.0 s from the stamp"):
        list(read_scans(tmp_path))
    write_pcd(tmp_path / f"{SOW0}.pcd", {k: fields[k] for k in ("x", "y", "z", "intensity")})
    with pytest.raises(InputError, match="no per-point time field"):
        list(read_scans(tmp_path))
    write_pcd(tmp_path / f"{SOW0}.pcd", dict(fields, x=np.full(100, np.nan, np.float32)))
    with pytest.raises(InputError, match="no valid point"):
        list(read_scans(tmp_path))
    write_pcd(tmp_path / f"{SOW0}.pcd", dict(fields, time=np.zeros(100, np.float32)))
    with pytest.raises(InputError, match="constant within the scan and the cloud is not organised"):
        list(read_scans(tmp_path))
    (scan,) = read_scans(tmp_path, rebuild_time="never")
    assert np.all(scan.t == SOW0)


def test_time_field_option_and_organised_pcd_rebuild(tmp_path: Path) -> None:
    rings, columns = 4, 25
    fields = _cloud(rings * columns)
    fields["gps"] = np.full(rings * columns, SOW0 - 0.05)        # constant, absolute
    write_pcd(tmp_path / "scan_a.pcd", fields, height=rings)    # ring-major rows
    (scan,) = read_scans(tmp_path, time_field="gps", revolution_s=0.1)
    column = np.arange(rings * columns) % columns
    np.testing.assert_allclose(scan.t, SOW0 - 0.05 + column * 0.1 / columns, atol=1e-9)


def test_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="scans not found"):
        list(read_scans(tmp_path / "missing"))
    with pytest.raises(InputError, match="no scan files"):
        list(read_scans(tmp_path))
    write_pcd(tmp_path / "a.pcd", _cloud(10))
    (tmp_path / "b.ply").write_text("ply\n")
    with pytest.raises(InputError, match="several formats"):
        list(read_scans(tmp_path))


# ------------------------------------------------------------------------------- Leo .bin
def test_leo_bin_layout_drops_nan_and_rebuilds_time(tmp_path: Path) -> None:
    rings, columns = 16, 60
    n = rings * columns
    rng = np.random.default_rng(3)
    data = np.column_stack([rng.uniform(-20, 20, (n, 3)), rng.uniform(0, 100, n),
                            np.full(n, -0.0985)]).astype("<f4")
    data[::5, :3] = np.nan
    data.tofile(tmp_path / "1766566967_560044032.bin")
    (scan,) = read_scans(tmp_path)
    keep = ~np.isnan(data[:, 0])
    assert len(scan) == keep.sum()
    np.testing.assert_array_equal(scan.x_lidar, data[keep, :3].astype(np.float64))
    column = (np.arange(n) // rings)[keep]
    expected = scan.stamp + np.float32(-0.0985) + column * (0.1 / columns)
    np.testing.assert_allclose(scan.t, expected, atol=1e-9)
    (tmp_path / "1766566967_560044032.bin").write_bytes(data.tobytes()[:-3])
    with pytest.raises(InputError, match="not a whole number of 20-byte records"):
        list(read_scans(tmp_path))


# ------------------------------------------------------------------------ ROS bags and MCAP
def _pointcloud2(ts, stamp_ns: int, fields: dict[str, np.ndarray], height: int, ros1: bool):
    T = ts.types
    kinds = {np.dtype("float32"): 7, np.dtype("float64"): 8, np.dtype("uint32"): 6,
             np.dtype("uint16"): 4}
    names = list(fields)
    offsets = np.cumsum([0] + [fields[k].dtype.itemsize for k in names])
    pad = 3                                                     # a gap after each point
    step = int(offsets[-1]) + pad
    rec = np.zeros(len(fields["x"]), dtype={"names": names, "formats": [fields[k].dtype
                                            for k in names], "offsets": offsets[:-1].tolist(),
                                            "itemsize": step})
    for k in names:
        rec[k] = fields[k]
    pf = [T["sensor_msgs/msg/PointField"](name=k, offset=int(o), datatype=kinds[fields[k].dtype],
                                          count=1) for k, o in zip(names, offsets)]
    stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header = (T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="lidar") if ros1 else
              T["std_msgs/msg/Header"](stamp=stamp, frame_id="lidar"))
    width = len(rec) // height
    return T["sensor_msgs/msg/PointCloud2"](
        header=header, height=height, width=width, fields=pf, is_bigendian=False,
        point_step=step, row_step=step * width, data=np.frombuffer(rec.tobytes(), np.uint8),
        is_dense=False)


STAMPS_NS = [1766566967_560044032, 1766566967_660044032]


def test_ros1_bag_velodyne_float_time(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    fields = _cloud(300)
    path = tmp_path / "drive.bag"
    with Writer(path) as w:
        conn = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        other = w.add_connection("/imu", "std_msgs/msg/String", typestore=ts)
        w.write(other, STAMPS_NS[0], ts.serialize_ros1(ts.types["std_msgs/msg/String"](data="x"),
                                                       "std_msgs/msg/String"))
        for s in STAMPS_NS:
            msg = _pointcloud2(ts, s, fields, 1, ros1=True)
            w.write(conn, s, ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    scans = list(read_scans(path))
    assert len(scans) == 2
    for scan, s in zip(scans, STAMPS_NS):
        assert scan.stamp == pytest.approx(float(unix_to_gps(np.int64(s))[0]), abs=1e-9)
        np.testing.assert_allclose(scan.t - scan.stamp, fields["time"], atol=1e-6)
        np.testing.assert_array_equal(scan.ring, fields["ring"])
        np.testing.assert_array_equal(scan.x_lidar[:, 2], fields["z"])
    assert [i.n_points for i in scan_index(path)] == [300, 300]
    with pytest.raises(InputError, match="no PointCloud2 topic '/points'.*/velodyne_points"):
        list(read_scans(path, topic="/points"))


def test_ros2_mcap_ouster_uint32_ns_time_and_bare_mcap(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    rings, columns = 8, 64
    fields = _cloud(rings * columns)
    column = np.arange(rings * columns) % columns
    t_ns = (column * (100_000_000 // columns)).astype(np.uint32)        # Ouster: t in ns
    ouster = {"x": fields["x"], "y": fields["y"], "z": fields["z"], "t": t_ns,
              "ring": fields["ring"]}
    bag = tmp_path / "bag2"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for topic in ("/ouster/points", "/other/points"):
            conn = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
            for s in STAMPS_NS:
                w.write(conn, s, ts.serialize_cdr(_pointcloud2(ts, s, ouster, rings, False),
                                                  "sensor_msgs/msg/PointCloud2"))
    with pytest.raises(InputError, match="2 PointCloud2 topics .*set topic"):
        list(read_scans(bag))
    (mcap,) = bag.glob("*.mcap")
    for source in (bag, mcap):
        scans = list(read_scans(source, topic="/ouster/points"))
        assert len(scans) == 2
        np.testing.assert_allclose(scans[1].t - scans[1].stamp, t_ns * 1e-9, atol=1e-9)
        np.testing.assert_array_equal(scans[1].x_lidar[:, 0], fields["x"])
    assert scans[1].stamp - scans[0].stamp == pytest.approx(0.1, abs=1e-9)


def test_damaged_bag_is_named(tmp_path: Path) -> None:
    (tmp_path / "x.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 50)
    with pytest.raises(InputError, match=r"x\.bag: not a readable ROS bag"):
        list(read_scans(tmp_path / "x.bag"))


# ------------------------------------------------------------------------------- project keys
def test_project_scanner_takes_runs_or_scans() -> None:
    base = {"trajectory": {"path": "sbet.out"}}
    lidar = {"name": "VLP-16", "lever_arm_m": [0, 0, 0], "scans": "scans"}
    cfg = parse_config({**base, "scanner": [lidar], "solver": {"estimate_time_offset": True}})
    assert cfg.scanner[0].rotation is None and cfg.scanner[0].runs is None
    assert cfg.solver.estimate_time_offset and not cfg.solver.estimate_lever_arm
    rotated = parse_config({**base, "scanner": [dict(lidar, rotation=[[0, -1, 0], [1, 0, 0],
                                                                       [0, 0, 1]])]})
    assert rotated.scanner[0].rotation == [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    line = parse_config({**base, "scanner": [{"name": "VZ", "lever_arm_m": [0, 0, 0],
                                              "runs": ["a.las"]}]})
    assert line.scanner[0].rotation == [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    assert not line.solver.estimate_time_offset
    for bad in (dict(lidar, runs=["a.las"]), {"name": "X", "lever_arm_m": [0, 0, 0]}):
        with pytest.raises(ConfigError, match="exactly one of runs .* and scans"):
            parse_config({**base, "scanner": [bad]})


# ----------------------------------------------------------------------- the real Leo drive
@pytest.fixture(scope="module")
def leo_index():
    if not LEO.is_dir():
        pytest.skip(f"real Leo VLP-16 drive not found at {LEO}")
    rows = np.genfromtxt(LEO / "scans_index.csv", delimiter=",", names=True, dtype=None,
                         encoding="utf-8")
    return rows


def test_leo_scans_counts_stamps_and_rebuilt_time(leo_index) -> None:
    start = time.perf_counter()
    scans = list(read_scans(LEO / "scans"))
    seconds = time.perf_counter() - start
    n = sum(len(s) for s in scans)
    print(f"\nLeo: {len(scans)} scans, {n:,} points in {seconds:.2f} s "
          f"({n / seconds / 1e6:.1f} M points/s)")
    assert len(scans) == 211
    by_name = {Path(r["scan_file"]).name: r for r in leo_index}
    for s in scans:
        row = by_name[Path(s.source).name]
        assert len(s) == row["n_valid"]
        assert s.stamp == pytest.approx(float(unix_to_gps(np.int64(row["t_ns"]))[0]), abs=1e-6)
        assert s.t.min() - s.stamp == pytest.approx(row["time_field_value"], abs=1e-6)
        assert 0.095 < np.ptp(s.t) <= 0.1
        assert np.isfinite(s.x_lidar).all()
    assert {s.gps_week for s in scans} == {_gps_reference(1766566967)[0]}
    stamps = np.array([s.stamp for s in scans])
    assert np.all(np.diff(stamps) > 0)
    poses = read_csv_trajectory(LEO / "poses_ecef_rpy.csv", CsvTrajectoryConfig(
        time_column="t_ns", time_scale=1e-9, time_offset_s=unix_to_gps_offset_s(1766566967.0),
        position="ecef", position_columns=["ecef_x", "ecef_y", "ecef_z"], angle_unit="rad",
        attitude="rpy_ecef", attitude_columns=["roll_rad", "pitch_rad", "yaw_rad"]))
    # one time base (GPS seconds of week): the recording starts the trajectory 0.06 s into the
    # first revolution, and ends it after the last
    assert poses.time[0] - 0.1 < scans[0].t.min() < poses.time[0]
    assert scans[-1].t.max() < poses.time[-1]
    info = scan_index(LEO / "scans")
    assert [i.stamp for i in info] == pytest.approx(stamps.tolist(), abs=1e-9)
    assert [i.n_points for i in info] == [by_name[Path(i.source).name]["n_points"] for i in info]


def test_leo_time_as_its_readme_rebuilds_it(leo_index) -> None:
    # README: t = stamp + time + column x (0.1 s / 1824), column = index // 16, NaN rows dropped
    path = LEO / "scans" / Path(leo_index["scan_file"][100]).name
    (scan,) = read_scans(path, columns=1824)
    data = np.fromfile(path, "<f4").reshape(-1, 5)
    keep = np.isfinite(data[:, :3]).all(axis=1)
    column = (np.arange(len(data)) // 16)[keep]
    np.testing.assert_allclose(scan.t, scan.stamp + data[keep, 4].astype(np.float64)
                               + column * (0.1 / 1824), atol=1e-9)
