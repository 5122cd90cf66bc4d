"""The wire layout of the keypoint topics: Keypoints <-> sensor_msgs/PointCloud2.

``skd/keypoints``: float32 x, y, z, score. ``skd/descriptors``: float32 x, y, z, score, then one
scalar float32 field per descriptor value, ``d0 .. d{D-1}``. Scalar fields (rather than one field
with ``count = D``) because RViz, Foxglove, PCL and sensor_msgs_py all read them as ordinary
channels (colour by ``d7``, say). :func:`descriptors_from_cloud` also accepts a single
``descriptor`` field with ``count = D``, so producers of either layout can feed the registration
node. No rclpy here, only message classes, so the replay tool can write the same layout.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from skd_ros.cloud import CloudFormatError, create_cloud, points_from_xyz, read_points

DESCRIPTOR_PREFIX = 'd'


def descriptor_fields(dim: int) -> list[str]:
    """Return the field names that hold a ``dim``-D descriptor: ``d0 .. d{dim-1}``."""
    return [f'{DESCRIPTOR_PREFIX}{i}' for i in range(dim)]


def keypoints_cloud(header: Any, xyz: np.ndarray, score: np.ndarray) -> Any:
    """Pack keypoints as a PointCloud2 with float32 x, y, z, score."""
    return create_cloud(header, points_from_xyz(xyz, score=np.asarray(score, np.float32)))


def descriptors_cloud(
    header: Any,
    xyz: np.ndarray,
    score: np.ndarray,
    descriptor: np.ndarray,
    msg_type: type | None = None,
    field_type: type | None = None,
) -> Any:
    """Pack keypoints and their descriptors as x, y, z, score, d0 .. d{D-1} (all float32).

    ``msg_type`` / ``field_type``: as ``skd_ros.cloud.create_cloud`` (default: rclpy's).
    """
    descriptor = np.asarray(descriptor, np.float32)
    columns = {'score': np.asarray(score, np.float32)}
    columns.update(zip(descriptor_fields(descriptor.shape[1]), descriptor.T, strict=True))
    return create_cloud(header, points_from_xyz(xyz, **columns), msg_type, field_type)


def descriptors_from_cloud(msg: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (xyz (K, 3), score (K,), descriptor (K, D)) as float32 from a descriptor cloud.

    Raises CloudFormatError when a field is missing or the descriptor has no values.
    """
    points = read_points(msg)
    names = points.dtype.names
    for name in ('x', 'y', 'z', 'score'):
        if name not in names:
            raise CloudFormatError(f'descriptor cloud has no field {name!r} (it has {names})')
    xyz = np.stack([points[name] for name in 'xyz'], axis=1).astype(np.float32)
    score = points['score'].astype(np.float32)
    if 'descriptor' in names:
        descriptor = points['descriptor'].reshape(len(points), -1).astype(np.float32)
    else:
        dim = 0
        while f'{DESCRIPTOR_PREFIX}{dim}' in names:
            dim += 1
        if dim == 0:
            raise CloudFormatError(
                f"descriptor cloud has neither 'descriptor' nor 'd0'.. fields (it has {names})"
            )
        fields = descriptor_fields(dim)
        descriptor = np.stack([points[name] for name in fields], axis=1).astype(np.float32)
    return xyz, score, descriptor
