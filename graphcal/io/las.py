"""LAS/LAZ point files: read (streamed, only what calibration needs), write, and rewrite in place.

Conventions (../shared/CONVENTIONS.md):

- Coordinates are in the CRS of the file's CRS record (OGC WKT or GeoTIFF keys) or, when the file
  has none, in the project's ``[frame] crs``; heights are WGS84 ellipsoidal. A file with neither is
  refused, and so are coordinates that are impossible for their CRS.
- ``gps_time`` is GPS seconds of week when bit 0 of the global encoding is 0 and adjusted standard
  GPS time (GPS seconds since 1980-01-06 minus 1e9) when it is 1. :func:`read_points` always hands
  back seconds of week, counted from the start of ONE week (see :func:`adjusted_to_week_seconds`).

Everything is float64 and vectorised; laspy's chunk iterator keeps memory bounded for big files.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import laspy
import numpy as np
from lazrs import LazrsError
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS
from pyproj.exceptions import ProjError

from graphcal.errors import ConfigError, InputError, OutputError
from graphcal.geodesy import ECEF, PointCrs, parse_crs, transformer
from graphcal.io.atomic import atomic_path

Array = NDArray[np.float64]

SECONDS_PER_WEEK = 604_800.0
ADJUSTED_GPS_OFFSET = 1.0e9  # adjusted standard GPS time = GPS seconds since 1980-01-06 - 1e9
_INT32 = np.iinfo(np.int32)
# What laspy and its LAZ backend raise on a corrupt file. MemoryError: a corrupt header or VLR
# length makes them ask for terabytes before reading a byte.
_READ_ERRORS = (laspy.LaspyException, LazrsError, OSError, ValueError, EOFError, MemoryError)


@dataclass
class PointCloud:
    """The part of a LAS/LAZ file that calibration uses.

    Attributes
    ----------
    path : the file it came from.
    xyz : (N, 3) float64 coordinates in the file CRS (scaled and offset), heights ellipsoidal.
    gps_time : (N,) float64 GPS seconds of week, whatever the file's encoding (see
        :func:`adjusted_to_week_seconds` for files that span two weeks).
    point_source_id : (N,) uint16.
    crs : the CRS of ``xyz``.
    gps_week : GPS week the times count from: derived from the data (or given) for adjusted
        standard time, the caller's ``gps_week`` (possibly None) for week-second files.
    time_encoding : ``"week"`` or ``"adjusted"``, the encoding the file stores.
    """

    path: Path
    xyz: Array
    gps_time: Array
    point_source_id: NDArray[np.uint16]
    crs: PointCrs
    gps_week: int | None
    time_encoding: Literal["week", "adjusted"]

    def __len__(self) -> int:
        return len(self.gps_time)

    def select(self, keep: NDArray[np.bool_] | NDArray[np.intp]) -> PointCloud:
        """The chosen points (boolean mask or index array), same file, CRS and time base."""
        return replace(self, xyz=self.xyz[keep], gps_time=self.gps_time[keep],
                       point_source_id=self.point_source_id[keep])


# --------------------------------------------------------------------------------------- reading


def _check_layout(path: Path) -> None:
    """Refuse a header whose counts and offsets cannot fit the file, before laspy trusts them.

    A corrupt VLR or EVLR count makes laspy loop billions of times (growing memory) and a corrupt
    point count of an uncompressed file promises more points than its bytes hold; both are
    InputErrors here. Offsets are those of the LAS 1.0-1.4 public header block.
    """
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        return  # laspy names what is wrong
    header_size, offset, n_vlrs, point_format, record = struct.unpack_from("<HIIBH", head, 94)
    (count,) = struct.unpack_from("<I", head, 107)
    fix = "the header is corrupt, export the run again"
    if offset > size:
        raise InputError(f"{path}: the file ends at byte {size}, before its points (byte "
                         f"{offset}); it is truncated or its header corrupt, copy or export it "
                         "again")
    if n_vlrs * 54 > max(offset - header_size, 0):  # a VLR header alone is 54 bytes
        raise InputError(f"{path}: the header counts {n_vlrs} VLRs, more than fit before the "
                         f"points; {fix}")
    if head[25] >= 4 and len(head) >= 255:
        start_evlr, n_evlrs, count = struct.unpack_from("<QIQ", head, 235)
        if n_evlrs and (start_evlr > size or n_evlrs * 60 > size - start_evlr):
            raise InputError(f"{path}: the header counts {n_evlrs} extended VLRs, more than fit "
                             f"in the file; {fix}")
    compressed = bool(point_format & 0xC0)  # LAZ sets bit 7 (or 6) of the point format id
    if not compressed and record > 0 and count * record > size - offset:
        raise InputError(f"{path}: the header promises {count} points but the file holds at most "
                         f"{(size - offset) // record}; the file is truncated, copy or export it "
                         "again")


def _open_reader(path: Path) -> laspy.LasReader:
    if not path.is_file():
        raise InputError(f"{path}: point file not found; check the scanner's runs in the "
                         "project file")
    _check_layout(path)
    try:
        return laspy.open(path)
    except _READ_ERRORS as exc:
        why = f" ({_one_line(exc)})" if str(exc) else ""
        raise InputError(f"{path}: not a readable LAS/LAZ file{why}; the header is corrupt, "
                         "export the run again") from None


def _one_line(exc: BaseException) -> str:
    """A library's error text, shortened to one line of at most 120 characters."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 120 else text[:117] + "..."


def _crs_label(crs: CRS) -> str:
    """A short name for messages: 'EPSG:32633', else the CRS's own name."""
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg is not None else crs.name


def _same_crs(a: CRS, b: CRS) -> bool:
    if a.equals(b, ignore_axis_order=True):
        return True
    epsg_a, epsg_b = a.to_epsg(), b.to_epsg()
    return epsg_a is not None and epsg_a == epsg_b


def _converts_to_ecef(crs: CRS) -> bool:
    """Whether pyproj can convert ``crs`` to ECEF; engineering CRSs (scanner frames) pass, as
    they are never converted."""
    if crs.is_engineering:
        return True
    try:
        transformer(crs.to_wkt(), ECEF)
    except ProjError:
        return False
    return True


def resolve_crs(header: laspy.LasHeader, path: Path, crs: str | CRS | None) -> PointCrs:
    """The CRS of a file: its own CRS record wins; the project's ``crs`` is the fallback.

    A record laspy/pyproj cannot interpret (e.g. user-defined GeoTIFF keys) counts as none. If the
    file has a record and the project names a different CRS, that is an InputError naming both; so
    is a record that parses but cannot be converted to ECEF (e.g. a corrupt one naming another
    celestial body). Engineering CRSs (scanner-frame files) are never converted and pass.
    """
    unreadable = ""
    try:
        file_crs = header.parse_crs()
    except Exception as exc:  # noqa: BLE001 - any parse failure of a foreign record: "unusable"
        file_crs, unreadable = None, _one_line(exc)
    if file_crs is not None and not _converts_to_ecef(file_crs):
        raise InputError(f"{path}: the file's CRS record ({_crs_label(file_crs)!r}) cannot be "
                         "converted to WGS84; fix the record or export the run again")
    project_crs = None if crs is None else parse_crs(crs, source=f"{path}: [frame] crs")
    if file_crs is None and project_crs is not None and not _converts_to_ecef(project_crs):
        raise ConfigError(f"{path}: [frame] crs {_crs_label(project_crs)!r} cannot be converted "
                          "to WGS84; give an Earth CRS such as 'EPSG:32633'")
    if file_crs is None and project_crs is None:
        if unreadable:
            raise InputError(f"{path}: its CRS record cannot be read ({unreadable}); set [frame] "
                             "crs in the project file")
        raise InputError(f"{path} has no CRS record; set [frame] crs in the project file")
    if file_crs is not None and project_crs is not None and not _same_crs(file_crs, project_crs):
        raise InputError(
            f"{path}: the file's CRS record says {_crs_label(file_crs)!r} but [frame] crs says "
            f"{_crs_label(project_crs)!r}; remove [frame] crs or fix the file"
        )
    return PointCrs(file_crs if file_crs is not None else project_crs)


def adjusted_to_week_seconds(t_adjusted: Array, gps_week: int | None, *,
                             source: str) -> tuple[Array, int]:
    """Adjusted standard GPS time to seconds of week, and the week they count from.

    The week is ``gps_week`` when given, else the week of the EARLIEST point,
    ``floor((t + 1e9) / 604800)``. All times count from the start of that one week, so a file that
    crosses a week boundary keeps continuous times and its later points exceed 604800 s (the
    trajectory must then count on past the boundary too). A given ``gps_week`` that is not the week
    of the earliest point is a mismatch of time ranges and an InputError.
    """
    t_adjusted = np.asarray(t_adjusted, np.float64)
    if t_adjusted.size == 0:
        return t_adjusted.copy(), (gps_week if gps_week is not None else 0)
    first_week = int(np.floor((t_adjusted.min() + ADJUSTED_GPS_OFFSET) / SECONDS_PER_WEEK))
    if gps_week is not None and gps_week != first_week:
        raise InputError(
            f"{source}: points are in adjusted standard GPS time of GPS week {first_week}, but the "
            f"project says gps_week = {gps_week}; fix [trajectory] gps_week"
        )
    week = first_week if gps_week is None else gps_week
    # week * 604800 - 1e9 is an exact integer, so this subtraction is exact in float64.
    return t_adjusted - (week * SECONDS_PER_WEEK - ADJUSTED_GPS_OFFSET), week


def count_points(path: str | os.PathLike[str]) -> int:
    """The points a LAS/LAZ file's header counts (the same errors as :func:`read_points` for a
    file that cannot be opened)."""
    with _open_reader(Path(path)) as reader:
        return int(reader.header.point_count)


def read_points(path: str | os.PathLike[str], *, crs: str | CRS | None = None,
                gps_week: int | None = None, chunk_size: int = 2_000_000) -> PointCloud:
    """Read the coordinates, GPS times and point source ids of a LAS/LAZ file.

    Streams the file with laspy's chunk iterator; only x, y, z, gps_time and point_source_id are
    kept in memory.

    Parameters
    ----------
    path
        LAS 1.2-1.4 or LAZ file.
    crs
        The project's ``[frame] crs``, used when the file has no CRS record. The file's own CRS
        record wins if both exist; if they disagree, that is an InputError naming both.
    gps_week
        GPS week of the trajectory (``[trajectory] gps_week``). For files in adjusted standard GPS
        time it must match the data's week; without it the week is taken from the data.
    chunk_size
        Points per chunk read.

    Returns
    -------
    PointCloud
        ``gps_time`` in GPS seconds of week (converted from adjusted standard time if need be).

    Raises
    ------
    InputError
        Missing, unreadable, corrupt or truncated file, no points, no gps_time in the point
        format or no times in it (all zero, NaN), no CRS at all, conflicting CRSs, a CRS that
        cannot be converted to WGS84, or adjusted times of another week than ``gps_week``.
    GeoreferenceError
        Coordinates impossible for the CRS (e.g. ECEF metres in a file labelled EPSG:4326).
    """
    path = Path(path)
    with _open_reader(path) as reader:
        point_crs, n, scales, offsets, encoding_adjusted = _header_facts(reader, path, crs)
        # Chunks are kept and joined, not written into arrays of the header's count: a corrupt
        # count would allocate terabytes before the first point is read.
        X, gps_time, point_source_id = [], [], []
        for arr in _raw_chunks(reader, path, n, chunk_size):
            X.append(np.column_stack([arr["X"], arr["Y"], arr["Z"]]).astype(np.int32))
            gps_time.append(np.asarray(arr["gps_time"], np.float64))
            point_source_id.append(np.asarray(arr["point_source_id"], np.uint16))

    _check_scales(scales, offsets, path)
    X, gps_time = np.concatenate(X), np.concatenate(gps_time)
    point_source_id = np.concatenate(point_source_id)
    _check_times(gps_time, path)
    xyz = X * scales + offsets
    point_crs.check(xyz[:, 0], xyz[:, 1], xyz[:, 2], source=str(path))
    if encoding_adjusted:
        gps_time, week = adjusted_to_week_seconds(gps_time, gps_week, source=str(path))
        return PointCloud(path, xyz, gps_time, point_source_id, point_crs, week, "adjusted")
    return PointCloud(path, xyz, gps_time, point_source_id, point_crs, gps_week, "week")


@dataclass
class PointStream:
    """A LAS/LAZ file read chunk by chunk (:func:`stream_points`): what its header says, and
    its chunks as (xyz (n, 3) in ``crs``, gps_time (n,) in GPS seconds of week)."""

    path: Path
    n: int  # points the header counts (fewer read is an InputError at the end)
    crs: PointCrs
    gps_week: int | None
    time_encoding: Literal["week", "adjusted"]
    chunks: Iterator[tuple[Array, Array]]


def streamable(path: str | os.PathLike[str], gps_week: int | None) -> bool:
    """Whether :func:`stream_points` reads the file as :func:`read_points` would: always, except
    adjusted standard times without a ``gps_week``, whose week is that of the file's earliest
    point (known only once every point is read)."""
    with _open_reader(Path(path)) as reader:
        return gps_week is not None or not reader.header.global_encoding.value & 1


@contextmanager
def stream_points(path: str | os.PathLike[str], *, crs: str | CRS | None = None,
                  gps_week: int | None = None, chunk_size: int = 2_000_000
                  ) -> Iterator[PointStream]:
    """:func:`read_points` one chunk at a time, with its checks (a chunk whose times are all 0
    is refused as a file's would be), so a file of any size is read in bounded memory. Only for
    a file that is :func:`streamable`."""
    path = Path(path)
    with _open_reader(path) as reader:
        point_crs, n, scales, offsets, encoding_adjusted = _header_facts(reader, path, crs)
        _check_scales(scales, offsets, path)
        if encoding_adjusted and gps_week is None:
            raise ValueError(f"{path}: adjusted GPS times without a week are not streamable")

        def chunks() -> Iterator[tuple[Array, Array]]:
            first = 0
            for arr in _raw_chunks(reader, path, n, chunk_size):
                t = np.asarray(arr["gps_time"], np.float64)
                _check_times(t, path, first)
                first += len(t)
                xyz = np.column_stack([arr["X"], arr["Y"], arr["Z"]]) * scales + offsets
                point_crs.check(xyz[:, 0], xyz[:, 1], xyz[:, 2], source=str(path))
                if encoding_adjusted:
                    t = adjusted_to_week_seconds(t, gps_week, source=str(path))[0]
                yield xyz, t

        yield PointStream(path, n, point_crs, gps_week,
                          "adjusted" if encoding_adjusted else "week", chunks())


def _header_facts(reader: laspy.LasReader, path: Path, crs: str | CRS | None
                  ) -> tuple[PointCrs, int, Array, Array, bool]:
    """The points' CRS, count, scales, offsets and whether times are adjusted standard time."""
    header = reader.header
    if "gps_time" not in header.point_format.dimension_names:
        raise InputError(
            f"{path}: LAS point format {header.point_format.id} has no gps_time; calibration "
            "needs a time per point (point formats 1, 3, 5, 6-10)"
        )
    point_crs = resolve_crs(header, path, crs)
    n = int(header.point_count)
    if n == 0:
        raise InputError(f"{path}: holds no points (its header counts 0); export the run "
                         "again or remove it from the scanner's runs in the project file")
    return (point_crs, n, np.asarray(header.scales, np.float64),
            np.asarray(header.offsets, np.float64), bool(header.global_encoding.value & 1))


def _raw_chunks(reader: laspy.LasReader, path: Path, n: int, chunk_size: int):
    """The file's point records chunk by chunk; a file that ends early is an InputError."""
    done = 0
    try:
        for chunk in reader.chunk_iterator(max(int(chunk_size), 1)):
            arr = chunk.array
            if len(arr) == 0:
                break
            done += len(arr)
            yield arr
    except _READ_ERRORS as exc:
        raise InputError(f"{path}: cannot read the points after point {done} "
                         f"({_one_line(exc)}); the file is truncated or corrupt, copy or "
                         "export it again") from None
    if done < n:
        raise InputError(f"{path}: the header promises {n} points but only {done} could be "
                         "read; the file is truncated, copy or export it again")


def _check_scales(scales: Array, offsets: Array, path: Path) -> None:
    """Refuse coordinate scales and offsets no exporter writes (zero, NaN, astronomically large):
    with them every int32 coordinate would become the same, NaN or infinite."""
    ok = (np.all(np.isfinite(scales)) and np.all(np.isfinite(offsets))
          and np.all(np.abs(scales) > 0) and np.all(np.abs(scales) <= 1e4)
          and np.all(np.abs(offsets) <= 1e10))
    if not ok:
        raise InputError(f"{path}: the header's coordinate scales {scales.tolist()} and offsets "
                         f"{offsets.tolist()} are impossible; the header is corrupt, export the "
                         "run again")


def _check_times(gps_time: Array, path: Path, first: int = 0) -> None:
    """Refuse NaN or infinite times and files whose times were never filled in (all zero);
    ``first`` is the file's index of ``gps_time[0]``."""
    bad = ~np.isfinite(gps_time)
    if bad.any():
        raise InputError(f"{path}: point {first + int(np.argmax(bad))} has a non-finite "
                         "gps_time; the file is corrupt, export the run again")
    if not gps_time.any():
        raise InputError(f"{path}: gps_time is 0 for every point, the export wrote no times; "
                         "export the run again with GPS time")


def split_by_point_source_id(cloud: PointCloud) -> list[tuple[int, PointCloud]]:
    """One run per point_source_id, ids ascending, points kept in file order within each run."""
    if len(cloud) == 0:
        return []
    order = np.argsort(cloud.point_source_id, kind="stable")
    ids, starts = np.unique(cloud.point_source_id[order], return_index=True)
    bounds = np.append(starts, len(order))
    return [(int(i), cloud.select(order[bounds[k]:bounds[k + 1]])) for k, i in enumerate(ids)]


# --------------------------------------------------------------------------------------- writing


def _as_crs(crs: str | CRS | PointCrs, *, source: str) -> CRS:
    if isinstance(crs, PointCrs):
        return crs.crs
    return parse_crs(crs, source=source)


def _offsets_for(xyz: Array, scales: Array, *, out: Path) -> Array:
    """Round offsets (whole kilometres for mm scales) near the data's minimum, checked for int32."""
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    step = np.maximum(1.0, 10.0 ** np.round(np.log10(scales * 1e6)))
    offsets = np.floor(lo / step) * step
    if np.any((hi - offsets) / scales > _INT32.max):
        offsets = np.round((lo + hi) / 2.0 / scales) * scales  # centred: the widest span possible
        span = np.maximum(hi - offsets, offsets - lo) / scales
        if np.any(span > _INT32.max):
            raise OutputError(f"{out}: coordinates span {hi - lo} m, too wide for the scale "
                              f"{scales} in a LAS file; use a coarser scale")
    return offsets


def _quantise(xyz: Array, scales: Array, offsets: Array) -> NDArray[np.int64]:
    return np.round((xyz - offsets) / scales).astype(np.int64)


def _fits_int32(X: NDArray[np.int64]) -> bool:
    return X.size == 0 or bool((X.min() >= _INT32.min) and (X.max() <= _INT32.max))


def write_points(path: str | os.PathLike[str], xyz: ArrayLike, gps_time: ArrayLike,
                 crs: str | CRS | PointCrs, *, point_source_id: int | ArrayLike = 1,
                 intensity: ArrayLike | None = None, scale: float = 0.001,
                 laz: bool | None = None) -> None:
    """Write a new LAS 1.4 point format 6 file (LAZ if ``path`` ends in .laz or ``laz=True``).

    Parameters
    ----------
    path
        Output file, written atomically (whole or not at all).
    xyz
        (N, 3) coordinates in ``crs``, heights ellipsoidal.
    gps_time
        (N,) GPS seconds of week (global encoding bit 0 = 0), stored exactly.
    crs
        CRS of ``xyz``, written as an OGC WKT VLR (global encoding WKT bit set).
    point_source_id
        One id for all points or (N,) ids.
    intensity
        Optional (N,) intensities (uint16).
    scale
        Coordinate scale in metres (or degrees); offsets are chosen near the data.
    laz
        Force compression on or off; None: by the suffix of ``path``.
    """
    path = Path(path)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    gps_time = np.asarray(gps_time, np.float64).reshape(-1)
    n = len(xyz)
    if len(gps_time) != n:
        raise ValueError(f"write_points: {n} points but {len(gps_time)} times")
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(gps_time))):
        raise OutputError(f"{path}: coordinates or times contain NaN or infinity")
    compress = path.suffix.lower() == ".laz" if laz is None else bool(laz)

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.global_encoding.value = 0  # bit 0 = 0: GPS seconds of week
    header.add_crs(_as_crs(crs, source=f"{path}: crs"))  # WKT VLR + WKT bit for format 6
    scales = np.full(3, float(scale))
    header.scales = scales
    header.offsets = _offsets_for(xyz, scales, out=path) if n else np.zeros(3)

    points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    X = _quantise(xyz, scales, header.offsets)
    points["X"], points["Y"], points["Z"] = X[:, 0], X[:, 1], X[:, 2]
    points["gps_time"] = gps_time
    points["point_source_id"] = np.broadcast_to(np.asarray(point_source_id, np.uint16), (n,))
    points["return_number"] = np.ones(n, np.uint8)
    points["number_of_returns"] = np.ones(n, np.uint8)
    if intensity is not None:
        points["intensity"] = np.broadcast_to(np.asarray(intensity, np.uint16), (n,))
    _write(path, header, [points], None, compress)


def _write(path: Path, header: laspy.LasHeader, chunks, evlrs, compress: bool) -> None:
    """Write point chunks (an iterable) under ``header`` through an atomic temporary file."""
    with atomic_path(path) as tmp:
        try:
            with open(tmp, "wb") as f, laspy.LasWriter(f, header, do_compress=compress,
                                                        closefd=False) as writer:
                for chunk in chunks:
                    writer.write_points(chunk)
                if evlrs:
                    writer.write_evlrs(evlrs)
        except (laspy.LaspyException, OSError) as exc:
            raise OutputError(f"{path}: cannot write the point file ({exc})") from None


def write_like(template_path: str | os.PathLike[str], out_path: str | os.PathLike[str],
               xyz_new: ArrayLike, *, chunk_size: int = 2_000_000) -> None:
    """Rewrite a LAS/LAZ file with new coordinates (same CRS), keeping everything else.

    Every other point attribute, the header fields (system identifier, software, date, global
    encoding, ...), every VLR and EVLR and the point format are kept; the bounds are updated. The
    scales and offsets are kept unless the new coordinates overflow them, then the offsets move
    near the data. LAZ if ``out_path`` ends in .laz, LAS if .las, else like the template. Written
    atomically; the template is only read, and ``out_path`` may not be the template.

    Parameters
    ----------
    template_path
        The original file.
    out_path
        The new file.
    xyz_new
        (N, 3) new coordinates in the template's CRS, in the template's point order.
    """
    template_path, out_path = Path(template_path), Path(out_path)
    if out_path.resolve() == template_path.resolve() or (
        out_path.exists() and template_path.exists() and os.path.samefile(out_path, template_path)
    ):
        raise OutputError(f"{out_path}: refusing to overwrite the input file; write to a new path")
    xyz_new = np.asarray(xyz_new, np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(xyz_new)):
        raise OutputError(f"{out_path}: new coordinates contain NaN or infinity")

    with _open_reader(template_path) as reader:
        header = reader.header
        n = int(header.point_count)
        if len(xyz_new) != n:
            raise ValueError(f"write_like: {template_path} holds {n} points, got {len(xyz_new)}")
        suffix = out_path.suffix.lower()
        compress = {".laz": True, ".las": False}.get(suffix, header.are_points_compressed)
        scales = np.asarray(header.scales, np.float64)
        offsets = np.asarray(header.offsets, np.float64)
        X = _quantise(xyz_new, scales, offsets)
        if not _fits_int32(X):
            offsets = _offsets_for(xyz_new, scales, out=out_path)
            header.offsets = offsets
            X = _quantise(xyz_new, scales, offsets)
        evlrs = header.evlrs if header.version.minor >= 4 else None

        def chunks():
            done = 0
            for chunk in reader.chunk_iterator(max(int(chunk_size), 1)):
                m = len(chunk)
                if m == 0:
                    break
                chunk.offsets = offsets
                sl = slice(done, done + m)
                chunk["X"], chunk["Y"], chunk["Z"] = X[sl, 0], X[sl, 1], X[sl, 2]
                done += m
                yield chunk
            if done < n:
                raise InputError(f"{template_path}: only {done} of {n} points could be read; "
                                 "the file is truncated")

        _write(out_path, header, chunks(), evlrs, compress)
