"""PointCloud2 scans from rosbag2 (sqlite3, mcap) and ROS1 bags through rosbags' AnyReader.

`path`: a rosbag2 folder (with metadata.yaml), a bare `.db3` or `.mcap` file, or a ROS1 `.bag`.
Bags without embedded type definitions are read with typestore ROS2_JAZZY (ROS1: ROS1_NOETIC).

- Topic: `topic`, or the only sensor_msgs/PointCloud2 topic of the bag.
- Scan: stamp and frame_id from the message header (not the record time); the fields other than
  x, y, z become `Scan.fields` (native byte order, count > 1 as (N, count)); points with a
  non-finite x, y or z are dropped with their fields unless `skip_nonfinite=False`.
- Poses (optional `pose_topic`: nav_msgs/Odometry, geometry_msgs/PoseStamped,
  PoseWithCovarianceStamped or TransformStamped): the pose with the nearest header stamp, if
  within `pose_tolerance_s` (default 10 ms) of the scan's header stamp; else the scan has no pose.
  The pose is used as recorded (child frame -> header frame): it is the sensor pose only if the
  pose topic's child frame is the cloud's frame.
- Access: iteration streams the bag in record order. The first random access (`ds[i]`, `poses`)
  makes one streaming pass that keeps only record and header stamps; `ds[i]` then reads the one
  message at its record time.
"""

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from ..cloud import CloudFormatError, read_points, xyz
from ._geometry import matrix_from_pose_msg
from .base import Dataset, DatasetError, Scan

CLOUD_TYPE = 'sensor_msgs/msg/PointCloud2'
POSE_TYPES = {
    'nav_msgs/msg/Odometry': lambda m: m.pose.pose,
    'geometry_msgs/msg/PoseStamped': lambda m: m.pose,
    'geometry_msgs/msg/PoseWithCovarianceStamped': lambda m: m.pose.pose,
    'geometry_msgs/msg/TransformStamped': lambda m: m.transform,
}
BAG_SUFFIXES = ('.bag', '.db3', '.mcap')


def header_stamp_ns(msg: Any) -> int:
    """Return a stamped message's header stamp in nanoseconds."""
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


def cloud_to_scan(msg: Any, skip_nonfinite: bool = True) -> Scan:
    """Convert a PointCloud2 message (rosbags or rclpy) into a `Scan` without pose."""
    points = xyz(msg)
    table = read_points(msg)
    if skip_nonfinite:
        keep = np.isfinite(points).all(axis=1)
        if not keep.all():
            points, table = points[keep], table[keep]
    fields = {}
    for name in table.dtype.names:
        if name not in ('x', 'y', 'z'):
            column = table[name]
            fields[name] = column.astype(column.dtype.newbyteorder('='))
    return Scan(header_stamp_ns(msg), msg.header.frame_id, points, fields, None)


class RosbagDataset(Dataset):
    """The PointCloud2 messages of one topic of a bag, with optional ground-truth poses."""

    def __init__(
        self,
        path: str | Path,
        topic: str | None = None,
        pose_topic: str | None = None,
        pose_tolerance_s: float = 0.01,
        skip_nonfinite: bool = True,
    ) -> None:
        self.path = Path(path)
        self.skip_nonfinite = skip_nonfinite
        self.reader = self._open()
        try:
            self.topic = self._choose_topic(topic)
            self.name = f'bag:{self.path.name}:{self.topic}'
            self._connections = [c for c in self.reader.connections if c.topic == self.topic]
            self._length = sum(c.msgcount for c in self._connections)
            if self._length == 0:
                raise DatasetError(self.path, f'topic {self.topic} has no messages')
            self._tolerance_ns = round(pose_tolerance_s * 1e9)
            self._pose_stamps, self._pose_matrices = self._read_poses(pose_topic)
        except BaseException:
            self.reader.close()
            raise
        self._record_ns: np.ndarray | None = None
        self._header_ns: np.ndarray | None = None

    def __len__(self) -> int:
        return self._length

    def __getitem__(self, index: int) -> Scan:
        index = self._check_index(index)
        record_ns, _ = self._index()
        stamp = int(record_ns[index])
        ordinal = index - int(np.searchsorted(record_ns, stamp, side='left'))
        messages = self.reader.messages(self._connections, start=stamp, stop=stamp + 1)
        for k, (connection, _, raw) in enumerate(messages):
            if k == ordinal:
                return self._scan(connection, stamp, raw)
        raise DatasetError(self.path, f'{self.topic}: message {index} at {stamp} ns vanished')

    def __iter__(self) -> Iterator[Scan]:
        for connection, record_ns, raw in self.reader.messages(self._connections):
            yield self._scan(connection, record_ns, raw)

    @property
    def poses(self) -> np.ndarray | None:
        """(N, 4, 4) poses matched to the scans' header stamps (NaN where none), or None."""
        if self._pose_stamps is None:
            return None
        _, header_ns = self._index()
        return self._match_poses(header_ns)

    def close(self) -> None:
        """Close the bag."""
        if self.reader.stack is not None:
            self.reader.close()

    def _open(self) -> AnyReader:
        store = Stores.ROS1_NOETIC if self.path.suffix == '.bag' else Stores.ROS2_JAZZY
        try:
            reader = AnyReader([self.path], default_typestore=get_typestore(store))
            reader.open()
        except (AnyReaderError, OSError) as err:
            raise DatasetError(self.path, f'not a readable bag: {err}') from None
        if not reader.connections:
            reader.close()
            raise DatasetError(self.path, 'empty bag: it has no topics')
        return reader

    def _topics(self) -> str:
        """'topic (type), ...' of every connection, for error messages."""
        pairs = sorted({(c.topic, c.msgtype) for c in self.reader.connections})
        return ', '.join(f'{t} ({m})' for t, m in pairs)

    def _choose_topic(self, topic: str | None) -> str:
        clouds = sorted({c.topic for c in self.reader.connections if c.msgtype == CLOUD_TYPE})
        if topic is None:
            if len(clouds) == 1:
                return clouds[0]
            if not clouds:
                raise DatasetError(self.path, f'no PointCloud2 topic; topics: {self._topics()}')
            raise DatasetError(
                self.path, f'several PointCloud2 topics {clouds}; choose one with topic='
            )
        if topic not in clouds:
            raise DatasetError(
                self.path, f'no PointCloud2 topic {topic}; topics: {self._topics()}'
            )
        return topic

    def _read_poses(self, pose_topic: str | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Read every message of the pose topic: sorted header stamps and 4x4 poses."""
        if pose_topic is None:
            return None, None
        connections = [c for c in self.reader.connections if c.topic == pose_topic]
        if not connections:
            raise DatasetError(self.path, f'no pose topic {pose_topic}; topics: {self._topics()}')
        wrong = {c.msgtype for c in connections} - POSE_TYPES.keys()
        if wrong:
            raise DatasetError(
                self.path,
                f'pose topic {pose_topic} is {sorted(wrong)}, not one of {list(POSE_TYPES)}',
            )
        stamps, matrices = [], []
        for connection, _, raw in self.reader.messages(connections):
            msg = self.reader.deserialize(raw, connection.msgtype)
            stamps.append(header_stamp_ns(msg))
            matrices.append(matrix_from_pose_msg(POSE_TYPES[connection.msgtype](msg)))
        if not stamps:
            raise DatasetError(self.path, f'pose topic {pose_topic} has no messages')
        order = np.argsort(stamps, kind='stable')
        return np.asarray(stamps, dtype=np.int64)[order], np.stack(matrices)[order]

    def _match_poses(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Poses nearest in header stamp to `stamps_ns`, NaN beyond the tolerance."""
        pose_ns = self._pose_stamps
        right = np.clip(np.searchsorted(pose_ns, stamps_ns), 0, len(pose_ns) - 1)
        left = np.clip(right - 1, 0, len(pose_ns) - 1)
        nearest = np.where(
            np.abs(pose_ns[left] - stamps_ns) <= np.abs(pose_ns[right] - stamps_ns), left, right
        )
        poses = self._pose_matrices[nearest].copy()
        poses[np.abs(pose_ns[nearest] - stamps_ns) > self._tolerance_ns] = np.nan
        return poses

    def _index(self) -> tuple[np.ndarray, np.ndarray]:
        """Record and header stamps of every scan, from one streaming pass (made once)."""
        if self._record_ns is None:
            record, header = [], []
            for connection, record_ns, raw in self.reader.messages(self._connections):
                record.append(record_ns)
                header.append(header_stamp_ns(self._deserialize(connection, record_ns, raw)))
            self._record_ns = np.asarray(record, dtype=np.int64)
            self._header_ns = np.asarray(header, dtype=np.int64)
        return self._record_ns, self._header_ns

    def _deserialize(self, connection: Any, record_ns: int, raw: bytes) -> Any:
        try:
            return self.reader.deserialize(raw, connection.msgtype)
        except AnyReaderError as err:
            raise DatasetError(self.path, f'{self.topic} at {record_ns} ns: {err}') from None

    def _scan(self, connection: Any, record_ns: int, raw: bytes) -> Scan:
        msg = self._deserialize(connection, record_ns, raw)
        try:
            scan = cloud_to_scan(msg, self.skip_nonfinite)
        except CloudFormatError as err:
            raise DatasetError(self.path, f'{self.topic} at {record_ns} ns: {err}') from None
        if self._pose_stamps is None:
            return scan
        pose = self._match_poses(np.array([scan.stamp_ns], dtype=np.int64))[0]
        if np.isnan(pose).any():
            return scan
        return Scan(scan.stamp_ns, scan.frame_id, scan.points, scan.fields, pose)
