"""LAS/LAZ reading and writing: round trips, time encodings, CRS handling, the leeward sample."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import laspy
import laspy.vlrs.vlrlist
import numpy as np
import pytest
from data_paths import LEEWARD

from graphcal.errors import ConfigError, GeoreferenceError, InputError, OutputError
from graphcal.geodesy import PointCrs, parse_crs
from graphcal.io.las import (
    SECONDS_PER_WEEK,
    read_points,
    split_by_point_source_id,
    stream_points,
    write_like,
    write_points,
)

POINTS = LEEWARD / "points.las"
POINTS_ECEF = LEEWARD / "points_ecef.las"

WEEK = 2190  # a GPS week in 2021, adjusted standard time ~ 3.2e8 s


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def drive(tmp_path: Path) -> dict:
    """A small synthetic UTM 33N cloud with two strips."""
    rng = np.random.default_rng(7)
    n = 5000
    xyz = np.column_stack([rng.uniform(500_000, 500_800, n), rng.uniform(5_300_000, 5_300_200, n),
                           rng.uniform(140, 160, n)])
    xyz = np.round(xyz, 3)
    gps_time = np.sort(rng.uniform(302_400.0, 302_460.0, n))
    psid = np.where(np.arange(n) % 3 == 0, 7, 3).astype(np.uint16)
    return {"xyz": xyz, "gps_time": gps_time, "psid": psid, "crs": "EPSG:32633"}


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_write_read_round_trip(tmp_path: Path, drive: dict, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    write_points(path, drive["xyz"], drive["gps_time"], drive["crs"],
                 point_source_id=drive["psid"], intensity=np.arange(len(drive["xyz"])) % 4096)
    cloud = read_points(path)
    assert np.abs(cloud.xyz - drive["xyz"]).max() <= 0.0005 + 1e-9
    np.testing.assert_array_equal(cloud.gps_time, drive["gps_time"])
    np.testing.assert_array_equal(cloud.point_source_id, drive["psid"])
    assert cloud.crs.crs.to_epsg() == 32633
    assert cloud.time_encoding == "week"
    header = laspy.open(path).header
    assert header.point_format.id == 6 and str(header.version) == "1.4"
    assert header.are_points_compressed == (suffix == ".laz")
    assert header.global_encoding.value & 1 == 0 and header.global_encoding.wkt
    assert not list(tmp_path.glob(".*part")), "the atomic writer left its temporary file"


def test_laz_forced_by_flag(tmp_path: Path, drive: dict) -> None:
    path = tmp_path / "run.las"
    write_points(path, drive["xyz"], drive["gps_time"], drive["crs"], laz=True)
    assert laspy.open(path).header.are_points_compressed


def _adjusted_copy(src: Path, dst: Path, gps_time_adjusted: np.ndarray) -> None:
    las = laspy.read(src)
    las.header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    las.gps_time = gps_time_adjusted
    las.write(dst)


def test_adjusted_standard_time_becomes_week_seconds(tmp_path: Path, drive: dict) -> None:
    write_points(tmp_path / "week.las", drive["xyz"], drive["gps_time"], drive["crs"])
    adjusted = WEEK * SECONDS_PER_WEEK + drive["gps_time"] - 1e9
    _adjusted_copy(tmp_path / "week.las", tmp_path / "adj.las", adjusted)
    cloud = read_points(tmp_path / "adj.las")
    assert cloud.time_encoding == "adjusted" and cloud.gps_week == WEEK
    np.testing.assert_allclose(cloud.gps_time, drive["gps_time"], rtol=0, atol=1e-6)
    explicit = read_points(tmp_path / "adj.las", gps_week=WEEK)
    np.testing.assert_array_equal(explicit.gps_time, cloud.gps_time)


def test_adjusted_time_of_another_week_is_refused(tmp_path: Path, drive: dict) -> None:
    write_points(tmp_path / "week.las", drive["xyz"], drive["gps_time"], drive["crs"])
    _adjusted_copy(tmp_path / "week.las", tmp_path / "adj.las",
                   WEEK * SECONDS_PER_WEEK + drive["gps_time"] - 1e9)
    with pytest.raises(InputError, match=r"gps_week"):
        read_points(tmp_path / "adj.las", gps_week=WEEK + 1)


def test_adjusted_time_across_a_week_boundary_counts_on(tmp_path: Path, drive: dict) -> None:
    """Convention: times count from the first point's week, so they run past 604800 s."""
    t_week = np.linspace(SECONDS_PER_WEEK - 10.0, SECONDS_PER_WEEK + 10.0, len(drive["xyz"]))
    write_points(tmp_path / "week.las", drive["xyz"], t_week, drive["crs"])
    _adjusted_copy(tmp_path / "week.las", tmp_path / "adj.las",
                   WEEK * SECONDS_PER_WEEK + t_week - 1e9)
    cloud = read_points(tmp_path / "adj.las")
    assert cloud.gps_week == WEEK
    np.testing.assert_allclose(cloud.gps_time, t_week, rtol=0, atol=1e-6)
    assert cloud.gps_time.max() > SECONDS_PER_WEEK
    assert np.all(np.diff(cloud.gps_time) > 0)


def test_point_format_without_gps_time_is_refused(tmp_path: Path) -> None:
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.add_crs(parse_crs("EPSG:32633", source="test"))
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.array([500000.0]), np.array([5300000.0]), np.array([100.0])
    las.write(tmp_path / "no_time.las")
    with pytest.raises(InputError, match=r"no_time\.las.*gps_time"):
        read_points(tmp_path / "no_time.las")


def test_write_like_keeps_everything_but_xyz(tmp_path: Path) -> None:
    template = tmp_path / "template.las"
    shutil.copy(POINTS, template)
    before = _sha256(template)
    original = laspy.read(template)
    xyz_new = np.column_stack([original.x, original.y, original.z]) + [0.37, -1.21, 0.05]
    out = tmp_path / "moved.las"
    write_like(template, out, xyz_new)

    assert _sha256(template) == before
    new = laspy.read(out)
    assert new.header.point_format.id == original.header.point_format.id
    assert str(new.header.version) == str(original.header.version)
    for dim in original.point_format.dimension_names:
        if dim not in ("X", "Y", "Z"):
            np.testing.assert_array_equal(new[dim], original[dim], err_msg=dim)
    np.testing.assert_allclose(np.column_stack([new.x, new.y, new.z]), xyz_new, rtol=0,
                               atol=0.005 + 1e-9)
    assert [(v.user_id, v.record_id, v.record_data_bytes()) for v in new.header.vlrs] == \
        [(v.user_id, v.record_id, v.record_data_bytes()) for v in original.header.vlrs]
    for field in ("system_identifier", "generating_software", "creation_date", "file_source_id",
                  "uuid"):
        assert getattr(new.header, field) == getattr(original.header, field), field
    np.testing.assert_array_equal(new.header.scales, original.header.scales)
    np.testing.assert_array_equal(new.header.offsets, original.header.offsets)
    assert new.header.global_encoding.value == original.header.global_encoding.value
    np.testing.assert_allclose(new.header.mins, xyz_new.min(axis=0), atol=0.005 + 1e-9)


def test_write_like_keeps_evlrs_and_extra_dims_of_las14(tmp_path: Path, drive: dict) -> None:
    base = tmp_path / "base.las"
    write_points(base, drive["xyz"], drive["gps_time"], drive["crs"], point_source_id=drive["psid"])
    las = laspy.read(base)
    las.add_extra_dim(laspy.ExtraBytesParams(name="range_m", type=np.float32))
    las.range_m = np.linspace(1, 50, len(las.points)).astype(np.float32)
    las.classification = np.full(len(las.points), 2, np.uint8)
    evlr = laspy.VLR("graphcal", 42, "test evlr", b"payload" * 10)
    las.header.evlrs = laspy.vlrs.vlrlist.VLRList([evlr])
    template = tmp_path / "template.laz"
    las.write(template)
    before = _sha256(template)

    out = tmp_path / "out.laz"
    xyz_new = drive["xyz"] + [1e7, 0.0, 0.0]  # overflows the template's offsets: they must move
    write_like(template, out, xyz_new)
    assert _sha256(template) == before
    original, new = laspy.read(template), laspy.read(out)
    assert new.header.are_points_compressed
    for dim in original.point_format.dimension_names:
        if dim not in ("X", "Y", "Z"):
            np.testing.assert_array_equal(new[dim], original[dim], err_msg=dim)
    assert [(v.user_id, v.record_id, v.record_data_bytes()) for v in new.header.evlrs] == \
        [("graphcal", 42, b"payload" * 10)]
    assert new.header.parse_crs().to_epsg() == 32633
    assert new.header.offsets[0] != original.header.offsets[0]
    np.testing.assert_allclose(np.column_stack([new.x, new.y, new.z]), xyz_new, atol=0.0005 + 1e-9)


def test_write_like_refuses_to_overwrite_its_input(tmp_path: Path) -> None:
    template = tmp_path / "t.las"
    shutil.copy(POINTS, template)
    before = _sha256(template)
    xyz = read_points(template, crs="EPSG:32611").xyz
    with pytest.raises(OutputError, match="overwrite"):
        write_like(template, tmp_path / "." / "t.las", xyz)
    assert _sha256(template) == before


def test_split_by_point_source_id(tmp_path: Path, drive: dict) -> None:
    write_points(tmp_path / "two.las", drive["xyz"], drive["gps_time"], drive["crs"],
                 point_source_id=drive["psid"])
    runs = split_by_point_source_id(read_points(tmp_path / "two.las"))
    assert [i for i, _ in runs] == [3, 7]
    for i, run in runs:
        mask = drive["psid"] == i
        assert np.all(run.point_source_id == i)
        np.testing.assert_array_equal(run.gps_time, drive["gps_time"][mask])
        np.testing.assert_allclose(run.xyz, drive["xyz"][mask], atol=0.0005 + 1e-9)


# ----------------------------------------------------------------------------- leeward (real data)


def test_leeward_points_facts() -> None:
    cloud = read_points(POINTS, crs="EPSG:32611")
    assert len(cloud) == 1325
    assert cloud.gps_time.min() == pytest.approx(400825.106, abs=5e-4)
    assert cloud.gps_time.max() == pytest.approx(400825.899, abs=5e-4)
    assert cloud.crs.crs.to_epsg() == 32611
    assert set(np.unique(cloud.point_source_id)) == {36}


def test_leeward_points_without_crs_is_refused() -> None:
    with pytest.raises(InputError) as err:
        read_points(POINTS)
    message = str(err.value)
    assert "points.las" in message and "[frame] crs" in message and "\n" not in message


def test_leeward_utm_to_ecef_matches_the_ecef_file() -> None:
    cloud = read_points(POINTS, crs="EPSG:32611")
    x_ecef = cloud.crs.to_ecef(cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2])
    raw = laspy.read(POINTS_ECEF)  # bypass its wrong CRS record: raw scaled coordinates
    ref = np.column_stack([raw.x, raw.y, raw.z])
    dist = np.linalg.norm(x_ecef - ref, axis=1)
    assert dist.max() < 0.01
    assert np.median(dist) < 0.006


def test_leeward_ecef_file_with_degree_crs_is_refused() -> None:
    with pytest.raises(GeoreferenceError, match=r"points_ecef\.las.*degrees"):
        read_points(POINTS_ECEF)


def test_file_crs_disagreeing_with_project_crs_is_refused(tmp_path: Path, drive: dict) -> None:
    write_points(tmp_path / "utm33.las", drive["xyz"], drive["gps_time"], drive["crs"])
    assert read_points(tmp_path / "utm33.las", crs="EPSG:32633").crs.crs.to_epsg() == 32633
    with pytest.raises(InputError, match=r"EPSG:32633.*EPSG:32634"):
        read_points(tmp_path / "utm33.las", crs="EPSG:32634")


def test_truncated_las_is_refused(tmp_path: Path) -> None:
    cut = tmp_path / "cut.las"
    data = POINTS.read_bytes()
    cut.write_bytes(data[: len(data) - 1000])
    with pytest.raises(InputError, match=r"cut\.las.*truncated"):
        read_points(cut, crs="EPSG:32611")


def test_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_points(tmp_path / "nope.las", crs="EPSG:32611")


def test_not_a_las_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "junk.las").write_bytes(b"this is not a LAS file" * 20)
    with pytest.raises(InputError, match=r"junk\.las"):
        read_points(tmp_path / "junk.las", crs="EPSG:32611")


def test_point_crs_of_the_cloud_converts(tmp_path: Path, drive: dict) -> None:
    write_points(tmp_path / "a.las", drive["xyz"], drive["gps_time"], PointCrs(parse_crs(
        "EPSG:32633", source="test")))
    cloud = read_points(tmp_path / "a.las", chunk_size=777)  # many chunks
    np.testing.assert_allclose(cloud.xyz, drive["xyz"], atol=0.0005 + 1e-9)


# ------------------------------------------------------------------ empty and corrupt files


def _small_las(path: Path, drive: dict, n: int = 50) -> Path:
    write_points(path, drive["xyz"][:n], drive["gps_time"][:n], drive["crs"])
    return path


def _patched(path: Path, offset: int, value: bytes) -> Path:
    data = bytearray(path.read_bytes())
    data[offset:offset + len(value)] = value
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_a_file_without_points_is_one_line_naming_it(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"empty{suffix}"
    write_points(path, np.zeros((0, 3)), np.zeros(0), "EPSG:32633")
    with pytest.raises(InputError, match=rf"empty\{suffix}: holds no points") as info:
        read_points(path)
    assert "\n" not in str(info.value)


def test_times_never_filled_in_are_refused(tmp_path: Path, drive: dict) -> None:
    path = tmp_path / "zero.las"
    write_points(path, drive["xyz"][:50], np.zeros(50), drive["crs"])
    with pytest.raises(InputError, match=r"zero\.las: gps_time is 0 for every point"):
        read_points(path)


def test_a_nan_time_names_the_point(tmp_path: Path, drive: dict) -> None:
    las = laspy.read(_small_las(tmp_path / "ok.las", drive))
    las.gps_time[7] = np.nan
    las.write(tmp_path / "nan.las")
    with pytest.raises(InputError, match=r"nan\.las: point 7 has a non-finite gps_time"):
        read_points(tmp_path / "nan.las")


def test_a_vlr_count_beyond_the_file_is_refused_before_laspy_loops(tmp_path: Path,
                                                                   drive: dict) -> None:
    path = _patched(_small_las(tmp_path / "vlrs.las", drive), 100, (2**31).to_bytes(4, "little"))
    with pytest.raises(InputError, match=r"vlrs\.las: the header counts 2147483648 VLRs"):
        read_points(path)


def test_an_evlr_count_beyond_the_file_is_refused(tmp_path: Path, drive: dict) -> None:
    path = _patched(_small_las(tmp_path / "evlrs.las", drive), 243, (10**6).to_bytes(4, "little"))
    with pytest.raises(InputError, match=r"evlrs\.las: .*extended VLRs"):
        read_points(path)


def test_a_point_count_beyond_the_file_is_truncation_not_terabytes(tmp_path: Path,
                                                                   drive: dict) -> None:
    path = _patched(_small_las(tmp_path / "count.las", drive), 247, (2**40).to_bytes(8, "little"))
    with pytest.raises(InputError, match=r"count\.las: the header promises 1099511627776 points "
                                         r"but the file holds at most 50; the file is truncated"):
        read_points(path)


def test_a_truncated_laz_is_one_line_naming_it(tmp_path: Path, drive: dict) -> None:
    path = tmp_path / "cut.laz"
    write_points(path, drive["xyz"], drive["gps_time"], drive["crs"])
    path.write_bytes(path.read_bytes()[:-2000])
    with pytest.raises(InputError, match=r"cut\.laz: .*truncated") as info:
        read_points(path)
    assert "\n" not in str(info.value)


def test_streamed_chunks_are_the_points_read_whole(tmp_path: Path, drive: dict) -> None:
    path = tmp_path / "strips.laz"
    write_points(path, drive["xyz"], drive["gps_time"], drive["crs"])
    whole = read_points(path)
    with stream_points(path, chunk_size=1300) as stream:
        chunks = list(stream.chunks)
    assert stream.n == len(whole) and len(chunks) == 4 and stream.crs.crs == whole.crs.crs
    assert np.array_equal(np.concatenate([c[0] for c in chunks]), whole.xyz)
    assert np.array_equal(np.concatenate([c[1] for c in chunks]), whole.gps_time)


def test_a_truncated_laz_streamed_is_one_line_naming_it(tmp_path: Path, drive: dict) -> None:
    path = tmp_path / "cut.laz"
    write_points(path, drive["xyz"], drive["gps_time"], drive["crs"])
    path.write_bytes(path.read_bytes()[:-2000])
    with pytest.raises(InputError, match=r"cut\.laz: .*truncated") as info:
        with stream_points(path, chunk_size=1000) as stream:
            for _ in stream.chunks:
                pass
    assert "\n" not in str(info.value)


def test_a_crs_of_another_planet_is_refused(tmp_path: Path, drive: dict) -> None:
    path = tmp_path / "mars.las"
    write_points(path, drive["xyz"][:50] * 0 + [10.0, 20.0, 0.0], drive["gps_time"][:50],
                 "IAU_2015:49900")  # Mars (2015) geographic
    with pytest.raises(InputError, match=r"mars\.las: the file's CRS record .* cannot be "
                                         r"converted to WGS84"):
        read_points(path)


def test_a_project_crs_of_another_planet_is_refused(tmp_path: Path, drive: dict) -> None:
    header = laspy.LasHeader(point_format=3, version="1.2")  # no CRS record
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.array([10.0]), np.array([20.0]), np.array([0.0])
    las.gps_time = np.array([1000.0])
    las.write(tmp_path / "bare.las")
    with pytest.raises(ConfigError, match=r"bare\.las: \[frame\] crs .* cannot be converted"):
        read_points(tmp_path / "bare.las", crs="IAU_2015:49900")
