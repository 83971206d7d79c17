"""sensor_msgs/PointCloud2 scans from ROS 1 bags, ROS 2 bag folders and MCAP files (rosbags).

Each message is one scan: its fields (name, byte offset, datatype, count) lay out the points,
``point_step`` bytes apart in rows of ``row_step`` bytes; ``header.stamp`` is the scan's stamp
(Unix time by ROS convention). The per-point time field follows :mod:`graphcal.io.scans`: Ouster's
``t`` (uint32 ns relative to the stamp), Velodyne's ``time`` (float32 s relative), Hesai's
``timestamp`` (float64 s absolute). An organised cloud (height > 1, one row per ring) carries its
firing columns for a rebuilt time.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graphcal.errors import InputError
from graphcal.io.scans import RawCloud, ScanInfo, ScanOptions, stamp_to_gps

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
#: sensor_msgs/PointField datatypes.
_DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud2_fields(msg, source: str) -> tuple[dict[str, np.ndarray], int, int]:
    """The fields of a PointCloud2 message as arrays, with its height and width.

    Raises
    ------
    InputError
        An unknown datatype, a field outside the point, or data shorter than height x row_step.
    """
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _DATATYPES:
            raise InputError(f"{source}: field '{f.name}' has unknown PointField datatype "
                             f"{f.datatype}")
        names.append(f.name)
        base = order + _DATATYPES[f.datatype]
        formats.append((base, (f.count,)) if f.count > 1 else base)
        offsets.append(f.offset)
    try:
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                          "itemsize": msg.point_step})
    except ValueError as exc:
        raise InputError(f"{source}: PointCloud2 fields do not fit point_step "
                         f"{msg.point_step} ({exc})") from None
    height, width = int(msg.height), int(msg.width)
    data = np.asarray(msg.data, dtype=np.uint8)
    if len(data) < height * msg.row_step or msg.row_step < width * msg.point_step:
        raise InputError(f"{source}: PointCloud2 data of {len(data)} bytes is shorter than "
                         f"height {height} x row_step {msg.row_step}; the message is truncated")
    rows = data[:height * msg.row_step].reshape(height, msg.row_step)[:, :width * msg.point_step]
    records = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    return {n: records[n] for n in names}, height, width


@dataclass
class BagReader:
    """PointCloud2 scans of one topic of a ROS 1 .bag, a ROS 2 bag folder or an .mcap file."""

    path: Path
    options: ScanOptions = field(default_factory=ScanOptions)

    def _messages(self) -> Iterator[tuple[str, object]]:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import ReaderError as Ros1Error
        from rosbags.rosbag2 import ReaderError as Ros2Error
        from rosbags.serde import SerdeError
        from rosbags.typesys import Stores, get_typestore

        try:
            with AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
                clouds = sorted({c.topic for c in r.connections if c.msgtype == POINTCLOUD2})
                topic = self.options.topic
                if topic is None and len(clouds) != 1:
                    raise InputError(f"{self.path}: {len(clouds)} PointCloud2 topics "
                                     f"({', '.join(clouds) or 'none'}); set topic in [[scanner]]")
                topic = topic or clouds[0]
                if topic not in clouds:
                    raise InputError(f"{self.path}: no PointCloud2 topic {topic!r} (PointCloud2 "
                                     f"topics: {', '.join(clouds) or 'none'}); fix topic in "
                                     "[[scanner]]")
                connections = [c for c in r.connections if c.topic == topic]
                for k, (conn, _, raw) in enumerate(r.messages(connections=connections)):
                    yield f"{self.path}:{topic}#{k}", r.deserialize(raw, conn.msgtype)
        except InputError:
            raise
        except (AnyReaderError, Ros1Error, Ros2Error, SerdeError, OSError, ValueError,
                MemoryError) as exc:  # MemoryError: a damaged record length
            raise InputError(f"{self.path}: not a readable ROS bag / MCAP file "
                             f"({type(exc).__name__}: {exc})") from None

    def index(self) -> list[ScanInfo]:
        return [ScanInfo(source, stamp_to_gps(_stamp_ns(msg), source=source)[0],
                         int(msg.height * msg.width)) for source, msg in self._messages()]

    def clouds(self) -> Iterator[RawCloud]:
        for source, msg in self._messages():
            fields, height, width = pointcloud2_fields(msg, source)
            organised = height > 1
            column = np.arange(height * width, dtype=np.int64) % width if organised else None
            yield RawCloud(fields, source, _stamp_ns(msg), column, width if organised else 0)


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
