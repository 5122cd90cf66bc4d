"""Write rosbag2 (mcap, sqlite3) and ROS1 bags of point clouds and poses, without rclpy.

A thin context manager over `rosbags.rosbag2.Writer` (format version 9, typestore ROS2_JAZZY)
and `rosbags.rosbag1.Writer` (typestore ROS1_NOETIC). Every message is recorded at its header
stamp, so record time and header time agree. Topics get one connection each on first write.
"""

import shutil
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from ..cloud import create_cloud
from ._geometry import pose_to_xyz_quat

STORAGES = ('mcap', 'sqlite3', 'ros1')
POSE_KINDS = {
    'odometry': 'nav_msgs/msg/Odometry',
    'pose': 'geometry_msgs/msg/PoseStamped',
    'transform': 'geometry_msgs/msg/TransformStamped',
}
_BAG_FILES = ('.bag', '.mcap', '.db3')
_BAG_FOLDER_FILES = ('.mcap', '.db3', '.db3-shm', '.db3-wal')


def header_message(typestore: Any, stamp_ns: int, frame_id: str, ros1: bool = False) -> Any:
    """Return a std_msgs/Header of ``typestore`` (ROS 1's has a ``seq``, here 0)."""
    time = typestore.types['builtin_interfaces/msg/Time'](
        sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9
    )
    header_type = typestore.types['std_msgs/msg/Header']
    if ros1:
        return header_type(seq=0, stamp=time, frame_id=frame_id)
    return header_type(stamp=time, frame_id=frame_id)


def pose_message(typestore: Any, T: np.ndarray) -> Any:  # noqa: N803 (a transform)
    """Return the geometry_msgs/Pose of ``typestore`` for the 4x4 pose ``T``."""
    types = typestore.types
    t, q = pose_to_xyz_quat(T)
    return types['geometry_msgs/msg/Pose'](
        position=types['geometry_msgs/msg/Point'](x=t[0], y=t[1], z=t[2]),
        orientation=types['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]),
    )


class BagWriter:
    """Context manager writing one bag: `with BagWriter(path) as bag: bag.write_cloud(...)`.

    storage: 'mcap' or 'sqlite3' (a rosbag2 directory at `path`) or 'ros1' (a `.bag` file).
    An existing `path` is a FileExistsError unless `overwrite=True`, which deletes it first,
    but only if it looks like a bag (a bag file, or a folder of bag files and metadata.yaml).
    """

    def __init__(self, path: str | Path, storage: str = 'mcap', overwrite: bool = False) -> None:
        self.path = Path(path)
        if storage not in STORAGES:
            raise ValueError(f'{self.path}: unknown storage {storage!r}; expected {STORAGES}')
        if (self.path.suffix == '.bag') != (storage == 'ros1'):
            raise ValueError(
                f"{self.path}: a ROS1 bag needs storage='ros1' and a .bag name, and only it"
            )
        self.storage = storage
        self.overwrite = overwrite
        self.typestore = get_typestore(
            Stores.ROS1_NOETIC if storage == 'ros1' else Stores.ROS2_JAZZY
        )
        self._writer: Writer1 | Writer2 | None = None
        self._connections: dict[str, Any] = {}

    def __enter__(self) -> 'BagWriter':
        if self.path.exists():
            if not self.overwrite:
                raise FileExistsError(f'{self.path} exists; pass overwrite=True to replace it')
            _remove_bag(self.path)
        if self.storage == 'ros1':
            self._writer = Writer1(self.path)
        else:
            plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
            self._writer = Writer2(
                self.path, version=Writer2.VERSION_LATEST, storage_plugin=plugin
            )
        self._writer.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.__exit__(*exc)

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        """Return a std_msgs/Header of this bag's typestore."""
        stamp_ns = int(stamp_ns)
        if stamp_ns < 0:
            raise ValueError(f'{self.path}: negative stamp {stamp_ns} ns')
        return header_message(self.typestore, stamp_ns, frame_id, ros1=self.storage == 'ros1')

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
        """Serialise `msg` (a class of `self.typestore`, e.g. 'sensor_msgs/msg/PointCloud2')."""
        if self._writer is None:
            raise RuntimeError(f'{self.path}: BagWriter is not open (use it in a with block)')
        connection = self._connections.get(topic)
        if connection is None:
            connection = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            self._connections[topic] = connection
        elif connection.msgtype != msgtype:
            raise ValueError(
                f'{self.path}: topic {topic} carries {connection.msgtype}, not {msgtype}'
            )
        if self.storage == 'ros1':
            data = self.typestore.serialize_ros1(msg, msgtype)
        else:
            data = self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(connection, int(stamp_ns), data)

    def write_cloud(self, topic: str, stamp_ns: int, frame_id: str, points: np.ndarray) -> None:
        """Write a sensor_msgs/PointCloud2 of a structured array (see `skd_ros.cloud`)."""
        types = self.typestore.types
        msg = create_cloud(
            self.header(stamp_ns, frame_id),
            points,
            msg_type=types['sensor_msgs/msg/PointCloud2'],
            field_type=types['sensor_msgs/msg/PointField'],
        )
        self.write(topic, 'sensor_msgs/msg/PointCloud2', stamp_ns, msg)

    def write_pose(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        child_frame_id: str,
        T: np.ndarray,  # noqa: N803 (a transform)
        kind: str = 'odometry',
    ) -> None:
        """Write the 4x4 pose `T` (child frame -> `frame_id`) as Odometry, PoseStamped or TF.

        kind: 'odometry' (nav_msgs/Odometry, zero twist and covariances), 'pose'
        (geometry_msgs/PoseStamped, which has no child frame) or 'transform'
        (geometry_msgs/TransformStamped).
        """
        if kind not in POSE_KINDS:
            raise ValueError(
                f'{self.path}: unknown pose kind {kind!r}; expected {list(POSE_KINDS)}'
            )
        T = np.asarray(T, dtype=np.float64)  # noqa: N806
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f'{self.path}: pose for {topic} must be a finite 4x4, got {T.shape}')
        types = self.typestore.types
        pose = pose_message(self.typestore, T)
        header = self.header(stamp_ns, frame_id)
        if kind == 'transform':
            p = pose.position
            vector = types['geometry_msgs/msg/Vector3'](x=p.x, y=p.y, z=p.z)
            transform = types['geometry_msgs/msg/Transform'](
                translation=vector, rotation=pose.orientation
            )
            msg = types[POSE_KINDS[kind]](
                header=header, child_frame_id=child_frame_id, transform=transform
            )
        else:
            if kind == 'pose':
                msg = types[POSE_KINDS[kind]](header=header, pose=pose)
            else:
                msg = self._odometry(header, child_frame_id, pose)
        self.write(topic, POSE_KINDS[kind], stamp_ns, msg)

    def _odometry(self, header: Any, child_frame_id: str, pose: Any) -> Any:
        types = self.typestore.types
        zero = types['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)
        twist = types['geometry_msgs/msg/Twist'](linear=zero, angular=zero)
        return types['nav_msgs/msg/Odometry'](
            header=header,
            child_frame_id=child_frame_id,
            pose=types['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=np.zeros(36)),
            twist=types['geometry_msgs/msg/TwistWithCovariance'](
                twist=twist, covariance=np.zeros(36)
            ),
        )


def _remove_bag(path: Path) -> None:
    """Delete an existing bag file or rosbag2 folder; refuse anything that is not clearly a bag."""
    if path.is_file() and path.suffix in _BAG_FILES:
        path.unlink()
        return
    if path.is_dir() and all(
        p.is_file() and (p.suffix in _BAG_FOLDER_FILES or p.name == 'metadata.yaml')
        for p in path.iterdir()
    ):
        shutil.rmtree(path)
        return
    raise FileExistsError(f'{path} exists and does not look like a bag; not deleting it')
