"""Per-revolution scans of a spinning lidar (Velodyne, Ouster, Hesai) in the sensor frame.

The contract every scan reader returns (../shared/CONVENTIONS.md, "Spinning lidars"); the readers
themselves (PCD, PLY, the Leo .bin layout, ROS bags and MCAP) live beside it in this package.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scan:
    """One revolution of a spinning lidar.

    Attributes
    ----------
    x_lidar : (N, 3) float64, metres in the lidar frame (x forward, y left, z up for Velodyne);
        no NaN rows.
    t : (N,) float64, GPS seconds of week of each point as stamped by the lidar clock (a point
        stamped t was measured at t - time_offset_s).
    stamp : float, GPS seconds of week of the scan (its file name or message header).
    source : str, the file (and message) it came from, for error messages.
    ring : (N,) int16 or None, the laser ring of each point when the format carries it.
    intensity : (N,) float32 or None.
    """

    x_lidar: np.ndarray
    t: np.ndarray
    stamp: float
    source: str
    ring: np.ndarray | None = None
    intensity: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)
