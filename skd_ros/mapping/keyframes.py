"""What a keypoint map holds: keyframes (pose, keypoints, descriptors, stamp, frame)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class MapError(ValueError):
    """A map, a keyframe or a map file is malformed; the message says what and where."""


@dataclass
class Keyframe:
    """One kept scan: its keypoints and descriptors in its sensor frame, and its pose.

    ``pose``: T_map_sensor (4, 4) float64. ``xyz`` (K, 3), ``score`` (K,), ``descriptor``
    (K, D): float32, as the pipeline gives them.
    """

    stamp_ns: int
    frame_id: str
    pose: np.ndarray
    xyz: np.ndarray
    score: np.ndarray
    descriptor: np.ndarray

    def __post_init__(self) -> None:
        self.pose = np.asarray(self.pose, dtype=np.float64)
        self.xyz = np.asarray(self.xyz, dtype=np.float32).reshape(-1, 3)
        self.score = np.asarray(self.score, dtype=np.float32).reshape(-1)
        self.descriptor = np.asarray(self.descriptor, dtype=np.float32)
        k = len(self.xyz)
        if self.pose.shape != (4, 4) or not np.isfinite(self.pose).all():
            raise MapError(f'keyframe at {self.stamp_ns} ns: pose must be a finite 4x4 matrix')
        if self.descriptor.ndim != 2 or len(self.descriptor) != k or len(self.score) != k:
            raise MapError(
                f'keyframe at {self.stamp_ns} ns: {k} keypoints, {len(self.score)} scores and '
                f'descriptors of shape {self.descriptor.shape} do not agree'
            )
        if k < 3:
            raise MapError(f'keyframe at {self.stamp_ns} ns: {k} keypoints, a pose needs >= 3')

    @property
    def nbytes(self) -> int:
        """Bytes of its arrays."""
        return self.pose.nbytes + self.xyz.nbytes + self.score.nbytes + self.descriptor.nbytes


@dataclass
class KeypointMap:
    """Keyframes in one ``map_frame``; ``info``: how they were made (detector, K, weights)."""

    map_frame: str = 'map'
    keyframes: list[Keyframe] = field(default_factory=list)
    info: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.keyframes)

    def add(self, keyframe: Keyframe) -> int:
        """Append ``keyframe`` (descriptors as wide as the others') and return its index."""
        if self.keyframes and keyframe.descriptor.shape[1] != self.descriptor_dim:
            raise MapError(
                f'keyframe at {keyframe.stamp_ns} ns: {keyframe.descriptor.shape[1]}-D '
                f'descriptors in a map of {self.descriptor_dim}-D ones'
            )
        self.keyframes.append(keyframe)
        return len(self.keyframes) - 1

    @property
    def descriptor_dim(self) -> int:
        """Descriptor width (0 for an empty map)."""
        return self.keyframes[0].descriptor.shape[1] if self.keyframes else 0

    def poses(self) -> np.ndarray:
        """(N, 4, 4) T_map_sensor of every keyframe."""
        return np.array([k.pose for k in self.keyframes]).reshape(-1, 4, 4)

    def set_poses(self, poses: np.ndarray) -> None:
        """Replace every keyframe's pose (after a pose-graph optimisation)."""
        if len(poses) != len(self.keyframes):
            raise MapError(f'{len(poses)} poses for {len(self.keyframes)} keyframes')
        for keyframe, pose in zip(self.keyframes, poses, strict=True):
            keyframe.pose = np.asarray(pose, dtype=np.float64)

    @property
    def nbytes(self) -> int:
        """Bytes of every keyframe's arrays (what the map costs in memory, give or take)."""
        return sum(k.nbytes for k in self.keyframes)


def moved_beyond(a: np.ndarray, b: np.ndarray, distance_m: float, angle_deg: float) -> bool:
    """Whether pose ``b`` is at least ``distance_m`` or ``angle_deg`` from pose ``a``."""
    relative = np.linalg.inv(a) @ b
    cos = np.clip((np.trace(relative[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    moved = float(np.linalg.norm(relative[:3, 3]))
    return moved >= distance_m or float(np.degrees(np.arccos(cos))) >= angle_deg
