"""A stopgap reader of the Leo .bin scans (shared/data/real/leo_vlp16).

TO BE REPLACED by ``graphcal.io.scans.read_scans`` once the scan readers land; it exists only so
that the odometry and hand-eye can be tested on the real drive meanwhile, and is private.

Layout (the folder's README): one file per revolution named ``SEC_NSEC.bin`` after its ROS stamp,
little-endian float32 records of x, y, z (m, lidar frame), intensity, time; 16 rings x about 1,824
columns (0.1 s), record index = column * 16 + ring, NaN where there was no return. The recorder wrote the
time of the first point (relative to the stamp) into every record, so the per-point time is
rebuilt from the column: ``stamp + time + column * 0.1 s / 1824``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from graphcal.errors import InputError
from graphcal.io.scans import Scan

_RINGS = 16
_COLUMNS = 1824
_REVOLUTION_S = 0.1


def _stamp_of(path: Path) -> float:
    try:
        sec, nsec = path.stem.split("_")
        return int(sec) + int(nsec) * 1e-9
    except ValueError:
        raise InputError(f"{path}: a Leo scan must be named SEC_NSEC.bin after its stamp") from None


def read_leo_bin(path: str | Path) -> Scan:
    """One Leo VLP-16 scan with per-point times rebuilt from the column index."""
    path = Path(path)
    raw = np.fromfile(path, dtype="<f4")
    if raw.size == 0 or raw.size % (_RINGS * 5):
        raise InputError(f"{path}: {raw.size} float32 values, expected whole columns of 16 "
                         "records of x, y, z, intensity, time")
    records = raw.reshape(-1, 5).astype(np.float64)
    stamp = _stamp_of(path)
    column = np.arange(len(records)) // _RINGS
    t = stamp + records[:, 4] + column * (_REVOLUTION_S / _COLUMNS)
    valid = np.isfinite(records[:, :3]).all(axis=1)
    if not valid.any():
        raise InputError(f"{path}: the scan holds no valid point")
    ring = (np.arange(len(records)) % _RINGS).astype(np.int16)
    return Scan(x_lidar=records[valid, :3], t=t[valid], stamp=stamp, source=str(path),
                ring=ring[valid], intensity=records[valid, 3].astype(np.float32))


def read_leo_scans(folder: str | Path, *, every: int = 1, limit: int | None = None) -> list[Scan]:
    """The scans of a Leo ``scans`` folder in stamp order (every ``every``-th, at most ``limit``)."""
    files = sorted(Path(folder).glob("*.bin"), key=_stamp_of)
    if not files:
        raise InputError(f"{folder}: no .bin scan found")
    files = files[::every][:limit]
    return [read_leo_bin(f) for f in files]
