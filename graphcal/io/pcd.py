"""PCD point clouds (Point Cloud Library format v0.7): ascii, binary and binary_compressed.

The header names the fields (FIELDS), their byte sizes (SIZE), kinds (TYPE: F float, I signed,
U unsigned), element counts (COUNT), the organisation (WIDTH x HEIGHT; HEIGHT > 1 is an organised
cloud, one row per laser ring) and the encoding (DATA). ``binary`` stores packed records;
``binary_compressed`` stores the fields one after the other (all x, then all y, ...) compressed with
LZF (:func:`lzf_decompress`). Only scalar use is made of fields with COUNT > 1 (kept as (N, COUNT)).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphcal.errors import InputError
from graphcal.io.atomic import atomic_path
from graphcal.io.scans import RawCloud, stamp_from_name

_KINDS = {"F": "f", "I": "i", "U": "u"}
_MAX_HEADER_BYTES = 65536


@dataclass(frozen=True)
class PcdHeader:
    """The parsed header of a PCD file.

    Attributes
    ----------
    fields, sizes, types, counts : per field: name, bytes, kind (F/I/U), elements.
    width, height, points : organisation and number of points.
    data : "ascii", "binary" or "binary_compressed".
    data_offset : byte offset of the data after the header.
    """

    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    points: int
    data: str
    data_offset: int

    def dtype(self) -> np.dtype:
        """Packed little-endian record dtype (field names made unique)."""
        names = _unique(self.fields)
        return np.dtype([(n, f"<{_KINDS[t]}{s}", (c,) if c > 1 else ())
                         for n, t, s, c in zip(names, self.types, self.sizes, self.counts)])


def _unique(names: tuple[str, ...]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}_{k}")
    return out


def _parse_header(head: bytes, path: Path) -> PcdHeader:
    values: dict[str, list[str]] = {}
    offset = 0
    for raw in head.split(b"\n"):
        offset += len(raw) + 1
        line = raw.decode("ascii", errors="replace").strip()
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        values[key.upper()] = rest
        if key.upper() == "DATA":
            break
    else:
        raise InputError(f"{path}: no DATA line in the first {_MAX_HEADER_BYTES} bytes; not a "
                         "PCD file")
    try:
        fields = tuple(values["FIELDS"])
        sizes = tuple(int(v) for v in values["SIZE"])
        types = tuple(v.upper() for v in values["TYPE"])
        counts = tuple(int(v) for v in values.get("COUNT", ["1"] * len(fields)))
        width, height = int(values["WIDTH"][0]), int(values.get("HEIGHT", ["1"])[0])
        points = int(values.get("POINTS", [str(width * height)])[0])
        data = values["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f"{path}: PCD header line {exc} missing or malformed; re-export the "
                         "scan as PCD v0.7") from None
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise InputError(f"{path}: PCD header has {len(fields)} FIELDS but {len(sizes)} SIZE, "
                         f"{len(types)} TYPE, {len(counts)} COUNT values")
    bad = [f"{t}{s}" for t, s in zip(types, sizes) if t not in _KINDS or s not in (1, 2, 4, 8)
           or (t == "F" and s not in (4, 8))]
    if bad or data not in ("ascii", "binary", "binary_compressed"):
        raise InputError(f"{path}: unsupported PCD TYPE/SIZE {bad} or DATA {data!r}")
    return PcdHeader(fields, sizes, types, counts, width, height, points, data, offset)


def read_pcd_header(path: str | Path) -> PcdHeader:
    """The header of a PCD file (cheap: reads at most 64 KiB)."""
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(_MAX_HEADER_BYTES)
    return _parse_header(head, path)


def lzf_decompress(data: bytes, size: int, *, source: str = "LZF data") -> bytes:
    """Decompress LZF (liblzf's format, as PCL writes it) to exactly ``size`` bytes.

    A control byte below 32 starts a run of ``ctrl + 1`` literal bytes; otherwise its top three
    bits are a back-reference length - 2 (7: one more length byte follows) and its low five bits
    with the next byte the distance - 1. Back-references may overlap their output (a repeated
    pattern). One Python step per token, each a slice append (about 10 MB/s here).
    """
    out = bytearray()
    i, n = 0, len(data)
    try:
        while i < n:
            ctrl = data[i]
            i += 1
            if ctrl < 32:
                out += data[i:i + ctrl + 1]
                i += ctrl + 1
                continue
            length = ctrl >> 5
            if length == 7:
                length += data[i]
                i += 1
            o = len(out)
            ref = o - ((ctrl & 0x1F) << 8) - data[i] - 1
            i += 1
            length += 2
            if ref < 0 or o > size:
                raise IndexError
            if o - ref >= length:
                out += out[ref:ref + length]
            else:
                out += (out[ref:o] * (length // (o - ref) + 1))[:length]
    except IndexError:
        raise InputError(f"{source}: corrupt LZF data at byte {i}; the scan is damaged, "
                         "re-export it") from None
    if len(out) != size or i != n:
        raise InputError(f"{source}: LZF data gives {len(out)} bytes, the header promises {size};"
                         " the scan is truncated or damaged")
    return bytes(out)


def read_pcd(path: str | Path) -> RawCloud:
    """One PCD scan as stored (fields by name; organised clouds carry their firing columns).

    Raises
    ------
    InputError
        Not a PCD file, an unsupported type, or data shorter than the header promises.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: scan file not found")
    blob = path.read_bytes()
    h = _parse_header(blob[:_MAX_HEADER_BYTES], path)
    dtype = h.dtype()
    body = blob[h.data_offset:]
    if h.data == "binary":
        need = dtype.itemsize * h.points
        if len(body) < need:
            raise InputError(f"{path}: {len(body)} data bytes, the header promises {h.points} "
                             f"points of {dtype.itemsize} bytes ({need}); the scan is truncated")
        records = np.frombuffer(body, dtype=dtype, count=h.points)
        fields = {n: records[n] for n in dtype.names}
    elif h.data == "binary_compressed":
        if len(body) < 8:
            raise InputError(f"{path}: binary_compressed PCD without its size words; truncated")
        packed, unpacked = (int(v) for v in np.frombuffer(body[:8], "<u4"))
        if unpacked != dtype.itemsize * h.points or len(body) < 8 + packed:
            raise InputError(f"{path}: compressed block of {packed} -> {unpacked} bytes does not "
                             f"fit {h.points} points of {dtype.itemsize} bytes; truncated or "
                             "damaged")
        raw = lzf_decompress(body[8:8 + packed], unpacked, source=str(path))
        fields, offset = {}, 0
        for n in dtype.names:
            sub = dtype[n]
            per_point = sub.shape[0] if sub.shape else 1
            values = np.frombuffer(raw, dtype=sub.base, count=h.points * per_point, offset=offset)
            fields[n] = values.reshape(h.points, per_point) if sub.shape else values
            offset += sub.itemsize * h.points
    else:
        fields = _read_ascii(body, h, dtype, path)
    organised = h.height > 1 and h.width * h.height == h.points
    column = np.arange(h.points, dtype=np.int64) % h.width if organised else None
    return RawCloud(fields, str(path), stamp_from_name(path), column,
                    h.width if organised else 0)


def _read_ascii(body: bytes, h: PcdHeader, dtype: np.dtype, path: Path) -> dict[str, np.ndarray]:
    try:
        table = np.loadtxt(io.BytesIO(body), dtype=str, ndmin=2, max_rows=h.points)
    except ValueError as exc:
        raise InputError(f"{path}: ascii PCD data malformed ({exc})") from None
    width = sum(h.counts)
    if table.shape != (h.points, width):
        raise InputError(f"{path}: ascii PCD has {table.shape[0]} rows of {table.shape[1]} values;"
                         f" the header promises {h.points} of {width}")
    fields, col = {}, 0
    try:
        for n in dtype.names:
            sub = dtype[n]
            c = sub.shape[0] if sub.shape else 1
            values = table[:, col:col + c].astype(np.float64 if sub.base.kind == "f" else sub.base)
            fields[n] = values[:, 0] if c == 1 else values
            col += c
    except ValueError as exc:
        raise InputError(f"{path}: ascii PCD value not a number ({exc})") from None
    return fields


def write_pcd(path: str | Path, fields: dict[str, np.ndarray], *, ascii: bool = False,
              height: int = 1) -> None:
    """Write scalar fields (each (N,)) as a PCD v0.7 file, binary (default) or ascii, atomically.

    ``height > 1`` writes an organised cloud (N = height x width, ring-major).
    """
    names = list(fields)
    arrays = [np.ascontiguousarray(fields[n]) for n in names]
    n = len(arrays[0])
    if any(a.ndim != 1 or len(a) != n for a in arrays) or n % height:
        raise ValueError("write_pcd: fields must be (N,) arrays of one length, N divisible by "
                         "height")
    kinds = {"f": "F", "i": "I", "u": "U"}
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format (written by graphcal)",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(a.dtype.itemsize) for a in arrays),
        "TYPE " + " ".join(kinds[a.dtype.kind] for a in arrays),
        "COUNT " + " ".join("1" for _ in arrays),
        f"WIDTH {n // height}", f"HEIGHT {height}", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}",
        f"DATA {'ascii' if ascii else 'binary'}", ""])
    record = np.empty(n, dtype=[(nm, a.dtype.newbyteorder("<")) for nm, a in zip(names, arrays)])
    for nm, a in zip(names, arrays):
        record[nm] = a
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        if ascii:
            fmt = " ".join("%.17g" if a.dtype.kind == "f" else "%d" for a in arrays)
            np.savetxt(fh, np.column_stack([a.astype(object) for a in arrays]), fmt=fmt)
        else:
            fh.write(record.tobytes())
