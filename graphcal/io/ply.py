"""PLY point clouds: ascii and binary little-endian, the ``vertex`` element's scalar properties.

Elements before ``vertex`` (rare in scans) are skipped when all their properties are scalar; list
properties in or before ``vertex`` (faces of a mesh) are refused: a scan is a point cloud.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from graphcal.errors import InputError
from graphcal.io.scans import RawCloud, stamp_from_name

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4",
          "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
          "int64": "i8", "uint64": "u8"}
_MAX_HEADER_BYTES = 65536


def _parse_header(blob: bytes, path: Path) -> tuple[str, list[tuple[str, int, np.dtype]], int]:
    """(format, [(element, count, record dtype)], data offset) of a PLY file."""
    end = blob.find(b"end_header", 0, _MAX_HEADER_BYTES)
    if not blob.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    offset = blob.index(b"\n", end) + 1
    fmt = ""
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for raw in blob[:end].decode("ascii", errors="replace").splitlines():
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info", "ply"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if words[1] == "list":
                raise InputError(f"{path}: element '{elements[-1][0]}' has a list property "
                                 f"'{words[-1]}'; a scan must be a point cloud, not a mesh")
            if len(words) != 3 or words[1] not in _TYPES:
                raise InputError(f"{path}: unsupported PLY property line '{raw.strip()}'")
            elements[-1][2].append((words[2], _TYPES[words[1]]))
    if fmt not in ("ascii", "binary_little_endian"):
        raise InputError(f"{path}: PLY format {fmt or '(none)'!r} not supported; write ascii or "
                         "binary_little_endian")
    out = [(name, count, np.dtype([(p, "<" + t) for p, t in props]))
           for name, count, props in elements]
    return fmt, out, offset


def read_ply_vertex_count(path: str | Path) -> int:
    """Number of vertices of a PLY file, from its header (reads at most 64 KiB)."""
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(_MAX_HEADER_BYTES)
    counts = {name: count for name, count, _ in _parse_header(head, path)[1]}
    if "vertex" not in counts:
        raise InputError(f"{path}: PLY without a 'vertex' element")
    return counts["vertex"]


def read_ply(path: str | Path) -> RawCloud:
    """One PLY scan: the scalar properties of its ``vertex`` element, by name.

    Raises
    ------
    InputError
        Not a PLY file, no vertex element, big-endian data, list properties, or truncated data.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: scan file not found")
    blob = path.read_bytes()
    fmt, elements, offset = _parse_header(blob, path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError(f"{path}: PLY without a 'vertex' element")
    k = names.index("vertex")
    _, count, dtype = elements[k]
    if fmt == "binary_little_endian":
        offset += sum(c * d.itemsize for _, c, d in elements[:k])
        if len(blob) < offset + count * dtype.itemsize:
            raise InputError(f"{path}: {len(blob) - offset} data bytes for {count} vertices of "
                             f"{dtype.itemsize} bytes; the scan is truncated")
        records = np.frombuffer(blob, dtype=dtype, count=count, offset=offset)
        fields = {n: records[n] for n in dtype.names}
    else:
        skip = sum(c for _, c, _ in elements[:k])
        try:
            table = np.loadtxt(io.BytesIO(blob[offset:]), dtype=str, ndmin=2, skiprows=skip,
                               max_rows=count)
        except ValueError as exc:
            raise InputError(f"{path}: ascii PLY data malformed ({exc})") from None
        if table.shape != (count, len(dtype.names)):
            raise InputError(f"{path}: ascii PLY has {table.shape[0]} vertex rows of "
                             f"{table.shape[1]} values; the header promises {count} of "
                             f"{len(dtype.names)}")
        try:
            fields = {n: table[:, i].astype(np.float64 if dtype[n].kind == "f" else dtype[n])
                      for i, n in enumerate(dtype.names)}
        except ValueError as exc:
            raise InputError(f"{path}: ascii PLY value not a number ({exc})") from None
    return RawCloud(fields, str(path), stamp_from_name(path))
