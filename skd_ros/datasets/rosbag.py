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
- Access: opening streams the bag once in record order, keeping only record and header stamps
  (and the poses), so `len` counts the readable scans; iteration streams again; `ds[i]` reads
  the one message at its record time.
- Damage: a cut or corrupt mcap or sqlite3 file that rosbags cannot read is read by
  `salvage` from its start up to the first unreadable record; messages that do not decode are
  skipped. Either way the bag opens with its intact scans and a `DamagedDataWarning` that says
  how many were read and where reading stopped (`damage` holds the same text); make the warning
  an error to refuse damaged bags. ROS1 bags are read by rosbags only.
"""

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from ..cloud import CloudFormatError, read_points, xyz
from ._geometry import matrix_from_pose_msg
from .reader import DamagedDataWarning, Dataset, DatasetError, Scan
from .salvage import SalvageReport, salvage_messages

CLOUD_TYPE = 'sensor_msgs/msg/PointCloud2'
POSE_TYPES = {
    'nav_msgs/msg/Odometry': lambda m: m.pose.pose,
    'geometry_msgs/msg/PoseStamped': lambda m: m.pose,
    'geometry_msgs/msg/PoseWithCovarianceStamped': lambda m: m.pose.pose,
    'geometry_msgs/msg/TransformStamped': lambda m: m.transform,
}
BAG_SUFFIXES = ('.bag', '.db3', '.mcap')
SALVAGE_SUFFIXES = ('.mcap', '.db3')


class _StorageError(DatasetError):
    """The storage failed while streaming (a damaged chunk or page); opening salvages then."""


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
        self.damage: str | None = None
        self.reader: AnyReader | None = None
        self._why = ''  # why rosbags could not read the bag (salvaged bags only)
        self._tolerance_ns = round(pose_tolerance_s * 1e9)
        self._store = get_typestore(
            Stores.ROS1_NOETIC if self.path.suffix == '.bag' else Stores.ROS2_JAZZY
        )
        try:
            self._types = self._open()
            self.topic = self._choose_topic(topic)
            self.name = f'bag:{self.path.name}:{self.topic}'
            self._pose_topic = self._check_pose_topic(pose_topic)
            self._index_all()
        except BaseException:
            self.close()
            raise

    def __len__(self) -> int:
        return len(self._record_ns)

    def __getitem__(self, index: int) -> Scan:
        index = self._check_index(index)
        stamp = int(self._record_ns[index])
        if self.reader is None:  # salvaged: stream to the message
            wanted = self._position[index]
            for position, (_, msgtype, record_ns, raw) in enumerate(self._raw({self.topic})):
                if position == wanted:
                    return self._scan(msgtype, record_ns, raw)
        else:
            connections = [c for c in self.reader.connections if c.topic == self.topic]
            messages = self.reader.messages(connections, start=stamp, stop=stamp + 1)
            for k, (connection, _, raw) in enumerate(messages):
                if k == self._within_stamp[index]:
                    return self._scan(connection.msgtype, stamp, raw)
        raise DatasetError(self.path, f'{self.topic}: message {index} at {stamp} ns vanished')

    def __iter__(self) -> Iterator[Scan]:
        wanted = iter(self._position)
        next_wanted = next(wanted, None)
        for position, (_, msgtype, record_ns, raw) in enumerate(self._raw({self.topic})):
            if position == next_wanted:
                yield self._scan(msgtype, record_ns, raw)
                next_wanted = next(wanted, None)

    @property
    def poses(self) -> np.ndarray | None:
        """(N, 4, 4) poses matched to the scans' header stamps (NaN where none), or None."""
        if self._pose_stamps is None:
            return None
        return self._match_poses(self._header_ns)

    def close(self) -> None:
        """Close the bag."""
        if self.reader is not None and self.reader.stack is not None:
            self.reader.close()

    # -- opening ---------------------------------------------------------------------------

    def _open(self) -> dict[str, set[str]]:
        """Open with rosbags, or salvage a damaged file; return {topic: {message types}}."""
        try:
            reader = AnyReader([self.path], default_typestore=self._store)
            reader.open()
        except (AnyReaderError, OSError) as err:
            return self._salvage_types(f'not a readable bag: {err}')
        self.reader = reader
        if not reader.connections:
            raise DatasetError(self.path, 'empty bag: it has no topics')
        types: dict[str, set[str]] = {}
        for c in reader.connections:
            types.setdefault(c.topic, set()).add(c.msgtype)
        return types

    def _salvage_files(self) -> list[Path]:
        if self.path.is_file():
            return [self.path] if self.path.suffix in SALVAGE_SUFFIXES else []
        return sorted(p for p in self.path.iterdir() if p.suffix in SALVAGE_SUFFIXES)

    def _salvage_types(self, why: str) -> dict[str, set[str]]:
        """Switch to salvage reading (rosbags failed: `why`); the topics of the intact part."""
        self.close()
        self.reader = None
        self._why = why
        if not self._salvage_files():  # ROS1, or a folder without mcap/db3 files
            raise DatasetError(self.path, why)
        types: dict[str, set[str]] = {}
        try:
            for message in self._raw(None):
                types.setdefault(message[0], set()).add(message[1])
        except _StorageError as err:
            raise DatasetError(self.path, f'{why}; salvage: {err.reason}') from None
        if not types:
            raise DatasetError(self.path, f'{why}; salvage found no intact message')
        return types

    def _topics(self) -> str:
        """'topic (type), ...' of every topic, for error messages."""
        pairs = sorted((t, m) for t, kinds in self._types.items() for m in kinds)
        return ', '.join(f'{t} ({m})' for t, m in pairs)

    def _choose_topic(self, topic: str | None) -> str:
        clouds = sorted(t for t, kinds in self._types.items() if CLOUD_TYPE in kinds)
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

    def _check_pose_topic(self, pose_topic: str | None) -> str | None:
        if pose_topic is None:
            return None
        if pose_topic not in self._types:
            raise DatasetError(self.path, f'no pose topic {pose_topic}; topics: {self._topics()}')
        wrong = self._types[pose_topic] - POSE_TYPES.keys()
        if wrong:
            raise DatasetError(
                self.path,
                f'pose topic {pose_topic} is {sorted(wrong)}, not one of {list(POSE_TYPES)}',
            )
        return pose_topic

    def _index_all(self) -> None:
        """One pass over the bag: stamps of the scans that decode, the poses, any damage."""
        try:
            skipped = self._index_pass()
        except _StorageError as err:
            if self.reader is None:
                raise DatasetError(self.path, f'{self._why}; salvage: {err.reason}') from None
            self._types = self._salvage_types(f'reading failed: {err.reason}')
            skipped = self._index_pass()
        if not len(self._record_ns):
            raise DatasetError(self.path, f'topic {self.topic} has no readable messages')
        if self._pose_topic is not None and self._pose_stamps is None:
            raise DatasetError(self.path, f'pose topic {self._pose_topic} has no messages')
        if self.reader is None or skipped:
            self.damage = self._describe_damage(skipped)
            warnings.warn(DamagedDataWarning(f'{self.path}: {self.damage}'), stacklevel=3)

    def _index_pass(self) -> int:
        """Fill the scan index and the poses; return how many messages did not decode."""
        record, header, position, within = [], [], [], []
        stamps, matrices = [], []
        skipped, count, last_ns, same = 0, 0, None, 0
        self._report = SalvageReport()
        topics = {self.topic, self._pose_topic}
        for topic, msgtype, record_ns, raw in self._raw(topics, self._report):
            msg = self._decode(msgtype, raw)
            if topic == self.topic:
                same = same + 1 if record_ns == last_ns else 0
                last_ns = record_ns
                if msg is not None and _is_cloud(msg):
                    record.append(record_ns)
                    header.append(header_stamp_ns(msg))
                    position.append(count)
                    within.append(same)
                else:
                    skipped += 1
                count += 1
            elif msg is not None:
                stamps.append(header_stamp_ns(msg))
                matrices.append(matrix_from_pose_msg(POSE_TYPES[msgtype](msg)))
            else:
                skipped += 1
        self._record_ns = np.asarray(record, dtype=np.int64)
        self._header_ns = np.asarray(header, dtype=np.int64)
        self._position, self._within_stamp = position, within
        self._pose_stamps = self._pose_matrices = None
        if stamps:
            order = np.argsort(stamps, kind='stable')
            self._pose_stamps = np.asarray(stamps, dtype=np.int64)[order]
            self._pose_matrices = np.stack(matrices)[order]
        return skipped

    def _describe_damage(self, skipped: int) -> str:
        last = int(self._record_ns[-1])
        parts = [f'damaged bag: read {len(self)} scans of {self.topic} (the last at record time '
                 f'{last} ns)']  # fmt: skip
        if skipped:
            parts.append(f'{skipped} message(s) that do not decode skipped')
        if self.reader is None:
            parts.append(self._why)
            if self._report.describe():
                parts.append(f'salvage {self._report.describe()}')
        return '; '.join(parts)

    # -- reading ---------------------------------------------------------------------------

    def _raw(
        self, topics: set[str | None] | None, report: SalvageReport | None = None
    ) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, type, record ns, bytes) of `topics` (None: all) in record order.

        Salvaged bags fill `report` (summed over the bag's files).
        """
        if self.reader is None:
            report = SalvageReport() if report is None else report
            for path in self._salvage_files():
                try:
                    for m in salvage_messages(path, report):
                        if topics is None or m.topic in topics:
                            yield m.topic, m.msgtype, m.record_ns, m.data
                except Exception as err:  # noqa: BLE001 (an unreadable file: sqlite3 or OS)
                    raise _StorageError(self.path, f'{path.name}: {err}') from None
            return
        connections = [c for c in self.reader.connections if topics is None or c.topic in topics]
        messages = self.reader.messages(connections)
        while True:
            # rosbags raises many types on damaged storage (apsw, zstd, struct, its own).
            try:
                connection, record_ns, raw = next(messages)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 (see above)
                raise _StorageError(self.path, str(err) or type(err).__name__) from None
            yield connection.topic, connection.msgtype, record_ns, raw

    def _decode(self, msgtype: str, raw: bytes) -> Any | None:
        """Deserialize, or None when the bytes do not decode (damaged in a chunk without CRC)."""
        try:
            if self.reader is not None:
                return self.reader.deserialize(raw, msgtype)
            return self._store.deserialize_cdr(raw, msgtype)
        except Exception:  # noqa: BLE001 (damaged CDR fails in many ways: struct, index, utf-8)
            return None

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

    def _scan(self, msgtype: str, record_ns: int, raw: bytes) -> Scan:
        msg = self._decode(msgtype, raw)
        try:
            if msg is None:
                raise CloudFormatError('the message does not deserialize')
            scan = cloud_to_scan(msg, self.skip_nonfinite)
        except CloudFormatError as err:
            raise DatasetError(self.path, f'{self.topic} at {record_ns} ns: {err}') from None
        if self._pose_stamps is None:
            return scan
        pose = self._match_poses(np.array([scan.stamp_ns], dtype=np.int64))[0]
        if np.isnan(pose).any():
            return scan
        return Scan(scan.stamp_ns, scan.frame_id, scan.points, scan.fields, pose)


def _is_cloud(msg: Any) -> bool:
    """Whether a deserialized PointCloud2 has a readable layout with x, y, z."""
    try:
        xyz(msg)
    except CloudFormatError:
        return False
    return True
