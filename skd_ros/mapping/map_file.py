"""A keypoint map as one mcap file of standard messages, which Foxglove opens and rosbags reads.

- ``/skd_map/keyframes``: one ``sensor_msgs/PointCloud2`` per keyframe in its sensor frame
  (header: the keyframe's stamp and frame), in the ``/skd/descriptors`` layout (float32 x, y,
  z, score, d0 .. d{D-1}).
- ``/skd_map/poses``: one ``geometry_msgs/PoseStamped`` per keyframe, T_map_sensor, header
  frame the map frame, stamp the keyframe's: the n-th pose belongs to the n-th keyframe.
- mcap metadata ``skd_map``: format version, map frame, keyframe count, descriptor width and
  the map's ``info`` (detector, K, weights).

Loading checks all of it: a file that is not mcap, is cut short, holds no ``skd_map`` metadata
(a foreign file) or whose keyframes and poses disagree is refused with a ``MapError`` that
names the file and the problem; nothing is half-loaded.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from zstandard import ZstdError

from skd_ros.cloud import CloudFormatError
from skd_ros.datasets._geometry import matrix_from_pose_msg
from skd_ros.datasets.bag_writer import header_message, pose_message
from skd_ros.datasets.rosbag import header_stamp_ns
from skd_ros.mapping.keyframes import Keyframe, KeypointMap, MapError
from skd_ros.nn.skd_net import file_sha256
from skd_ros.nodes.messages import descriptors_cloud, descriptors_from_cloud

FORMAT_VERSION = '1'
KEYFRAMES_TOPIC = '/skd_map/keyframes'
POSES_TOPIC = '/skd_map/poses'
METADATA_NAME = 'skd_map'
_CLOUD = 'sensor_msgs/msg/PointCloud2'
_POSE = 'geometry_msgs/msg/PoseStamped'
_TYPES = get_typestore(Stores.ROS2_JAZZY)
# what reading a damaged file raises: mcap's records, zstd/lz4 chunks (RuntimeError), CDR
_UNREADABLE = (McapError, ZstdError, RuntimeError, SerdeError, struct.error, EOFError, OSError,
               KeyError, ValueError)  # fmt: skip


def descriptor_id(weights: str | Path) -> str:
    """Return what a map records of its describing network: its file's SHA-256, 16 digits."""
    return file_sha256(weights)[:16]


def require_descriptor(keypoint_map: KeypointMap, weights: str, fix: str) -> None:
    """Raise ``MapError`` unless the network at ``weights`` described ``keypoint_map``.

    A map without the record passes. ``fix`` ends the message: how this user names the map's
    network.
    """
    ours = descriptor_id(weights)
    built = keypoint_map.info.get('descriptor', ours)
    if built != ours:
        raise MapError(f'the map was described by the network {built} (sha256 prefix), this '
                       f'run by {ours} ({weights}): their descriptors do not match; '
                       f"{fix} naming the map's network")  # fmt: skip


def check_map_path(path: str | Path) -> Path:
    """Return ``path`` as a Path if it can name a map file (.mcap); raise ``MapError`` if not."""
    path = Path(path)
    if path.suffix != '.mcap':
        raise MapError(f'{path}: a map file is .mcap')
    return path


def save_map(keypoint_map: KeypointMap, path: str | Path) -> Path:
    """Write ``keypoint_map`` to ``path`` (.mcap), atomically: a crash leaves no half file."""
    path = check_map_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{path.name}.tmp')
    with tmp.open('wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='skd_ros')
        clouds = writer.register_channel(
            KEYFRAMES_TOPIC, 'cdr', _schema(writer, _CLOUD), {'skd_map': 'keyframes'}
        )
        poses = writer.register_channel(
            POSES_TOPIC, 'cdr', _schema(writer, _POSE), {'skd_map': 'poses'}
        )
        for keyframe in keypoint_map.keyframes:
            stamp = int(keyframe.stamp_ns)
            cloud = _keyframe_cloud(keyframe)
            writer.add_message(clouds, stamp, _TYPES.serialize_cdr(cloud, _CLOUD), stamp)
            pose = _pose_msg(keyframe, keypoint_map.map_frame)
            writer.add_message(poses, stamp, _TYPES.serialize_cdr(pose, _POSE), stamp)
        writer.add_metadata(
            METADATA_NAME,
            {
                'version': FORMAT_VERSION,
                'map_frame': keypoint_map.map_frame,
                'keyframes': str(len(keypoint_map)),
                'descriptor_dim': str(keypoint_map.descriptor_dim),
                'info': json.dumps(keypoint_map.info, sort_keys=True),
            },
        )
        writer.finish()
    os.replace(tmp, path)
    return path


def load_map(path: str | Path) -> KeypointMap:
    """Read a ``save_map`` file back; ``MapError`` when it is anything else (module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f'{path}: no such map file')
    try:
        with path.open('rb') as stream:
            reader = make_reader(stream)
            meta = _metadata(reader, path)
            clouds, poses = [], []
            for schema, channel, message in reader.iter_messages(
                topics=[KEYFRAMES_TOPIC, POSES_TOPIC], log_time_order=False
            ):
                msg = _TYPES.deserialize_cdr(message.data, schema.name)
                (clouds if channel.topic == KEYFRAMES_TOPIC else poses).append(msg)
    except _UNREADABLE as exc:
        if isinstance(exc, MapError):
            raise
        raise MapError(f'{path}: unreadable map file ({type(exc).__name__}: {exc})') from None
    return _assemble(path, meta, clouds, poses)


def _metadata(reader, path: Path) -> dict[str, str]:
    for record in reader.iter_metadata():
        if record.name == METADATA_NAME:
            meta = dict(record.metadata)
            if meta.get('version') != FORMAT_VERSION:
                raise MapError(f'{path}: map format version {meta.get("version")!r}, '
                               f'this skd_ros reads {FORMAT_VERSION!r}')  # fmt: skip
            return meta
    raise MapError(f'{path}: not an skd_ros map (no {METADATA_NAME!r} metadata record)')


def _assemble(path: Path, meta: dict[str, str], clouds: list, poses: list) -> KeypointMap:
    count = int(meta['keyframes'])
    if not len(clouds) == len(poses) == count:
        raise MapError(
            f'{path}: {len(clouds)} keyframe clouds and {len(poses)} poses, the metadata says '
            f'{count}: the file is cut short or was edited'
        )
    keypoint_map = KeypointMap(map_frame=meta['map_frame'], info=json.loads(meta['info']))
    for n, (cloud, pose) in enumerate(zip(clouds, poses, strict=True)):
        stamp = header_stamp_ns(cloud)
        if stamp != header_stamp_ns(pose):
            raise MapError(f'{path}: keyframe {n} and pose {n} have different stamps')
        try:
            xyz, score, descriptor = descriptors_from_cloud(cloud)
        except CloudFormatError as exc:
            raise MapError(f'{path}: keyframe {n}: {exc}') from None
        keypoint_map.add(
            Keyframe(stamp, cloud.header.frame_id, matrix_from_pose_msg(pose.pose), xyz, score,
                     descriptor)
        )  # fmt: skip
    if keypoint_map.descriptor_dim not in (0, int(meta['descriptor_dim'])):
        raise MapError(f'{path}: descriptors are {keypoint_map.descriptor_dim}-D, the metadata '
                       f'says {meta["descriptor_dim"]}')  # fmt: skip
    return keypoint_map


def _schema(writer: Writer, msgtype: str) -> int:
    definition, _ = _TYPES.generate_msgdef(msgtype, ros_version=2)
    return writer.register_schema(msgtype, 'ros2msg', definition.encode())


def _keyframe_cloud(keyframe: Keyframe):
    header = header_message(_TYPES, int(keyframe.stamp_ns), keyframe.frame_id)
    point_field = _TYPES.types['sensor_msgs/msg/PointField']
    return descriptors_cloud(header, keyframe.xyz, keyframe.score, keyframe.descriptor,
                             _TYPES.types[_CLOUD], point_field)  # fmt: skip


def _pose_msg(keyframe: Keyframe, map_frame: str):
    header = header_message(_TYPES, int(keyframe.stamp_ns), map_frame)
    return _TYPES.types[_POSE](header=header, pose=pose_message(_TYPES, keyframe.pose))
