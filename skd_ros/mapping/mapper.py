"""A map built while scans stream in: keyframes from odometry, loops closed as they come.

Feed every scan's odometry pose (T_odom_sensor) and pipeline output to ``Mapper.add``. A scan
becomes a keyframe once it is ``keyframe_distance_m`` or ``keyframe_angle_deg`` from the last
one (up to ``max_keyframes``, the memory bound: then the map stops growing and later scans
are only mapped by the correction); each keyframe is checked for a loop
(``skd_ros.mapping.loops``: verified, and no farther from the keyframe's estimate than the
odometry's drift since the last loop allows); a loop
re-optimises the pose graph, which moves every keyframe and the correction T_map_odom that
maps any later odometry pose into the map. ``skd_map build`` and ``skd_registration``'s map
both run this.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skd_ros.mapping.keyframes import Keyframe, KeypointMap, moved_beyond
from skd_ros.mapping.loops import (
    Edge,
    Loop,
    LoopConfig,
    LoopDetector,
    loop_edge,
    odometry_edge,
    optimise_pose_graph,
)
from skd_ros.mapping.place import PlaceConfig, PlaceIndex
from skd_ros.registration import RansacConfig


@dataclass(frozen=True)
class MapperConfig:
    """When a scan becomes a keyframe, and how loops are found."""

    keyframe_distance_m: float = 2.0
    keyframe_angle_deg: float = 15.0
    max_keyframes: int = 4000  # the memory bound: ~7 MB per 100 keyframes of 512 keypoints
    loop_closure: bool = True
    loop: LoopConfig = field(default_factory=LoopConfig)
    place: PlaceConfig = field(default_factory=PlaceConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.keyframe_distance_m < 0 or self.keyframe_angle_deg < 0:
            raise ValueError('MapperConfig: keyframe_distance_m and keyframe_angle_deg >= 0')
        if self.max_keyframes < 1:
            raise ValueError(f'MapperConfig.max_keyframes={self.max_keyframes}: must be >= 1')
        self.loop.validate()
        self.place.validate()
        self.ransac.validate()


@dataclass(frozen=True)
class MapUpdate:
    """What one scan did to the map: its keyframe index (or None), a loop, T_map_odom after."""

    keyframe: int | None
    loop: Loop | None
    correction: np.ndarray


class Mapper:
    """Builds a ``KeypointMap`` from a stream of scans (module docstring)."""

    def __init__(
        self, config: MapperConfig | None = None, map_frame: str = 'map', info: dict | None = None
    ) -> None:
        self.config = config or MapperConfig()
        self.config.validate()
        self.map = KeypointMap(map_frame=map_frame, info=dict(info or {}))
        self.loops: list[Loop] = []
        self.correction = np.eye(4)  # T_map_odom
        self._odometry: list[np.ndarray] = []  # T_odom_keyframe, as the odometry gave it
        self._path_since_loop = 0.0  # metres of keyframe odometry since the last loop
        self._edges: list[Edge] = []
        self._detector = LoopDetector(
            self.config.loop, PlaceIndex(self.config.place), self.config.ransac
        )

    def add(
        self,
        stamp_ns: int,
        frame_id: str,
        odom_pose: np.ndarray,
        xyz: np.ndarray,
        score: np.ndarray,
        descriptor: np.ndarray,
    ) -> MapUpdate:
        """Take one scan; return what it changed (see ``MapUpdate``)."""
        c = self.config
        full = len(self.map) >= c.max_keyframes  # the map stops growing; poses still map
        if full or (self._odometry and not moved_beyond(
            self._odometry[-1], odom_pose, c.keyframe_distance_m, c.keyframe_angle_deg
        )):  # fmt: skip
            return MapUpdate(None, None, self.correction)
        keyframe = Keyframe(stamp_ns, frame_id, self.correction @ odom_pose, xyz, score,
                            descriptor)  # fmt: skip
        index = self.map.add(keyframe)
        self._odometry.append(np.asarray(odom_pose, dtype=np.float64))
        keyframes = self.map.keyframes
        if index > 0:
            self._edges.append(odometry_edge(keyframes, self._odometry, index - 1))
            self._path_since_loop += float(
                np.linalg.norm(self._odometry[-1][:3, 3] - self._odometry[-2][:3, 3])
            )
        loop = None
        if c.loop_closure:
            loop = self._detector.add(keyframes, index, self._within_drift)
        if loop is not None:
            self._path_since_loop = 0.0
            self.loops.append(loop)
            self._edges.append(loop_edge(keyframes, loop))
            poses = optimise_pose_graph(self.map.poses(), self._edges)
            self.map.set_poses(poses)
            self.correction = poses[-1] @ np.linalg.inv(self._odometry[-1])
        return MapUpdate(index, loop, self.correction)

    def _within_drift(self, target: int, transform: np.ndarray) -> bool:
        """Whether a loop to ``target`` moves the newest keyframe within the drift bound."""
        implied = self.map.keyframes[target].pose @ transform
        current = self.map.keyframes[-1].pose
        max_m, max_deg = self.config.loop.drift_allowed(self._path_since_loop)
        return not moved_beyond(current, implied, max_m, max_deg)

    def map_pose(self, odom_pose: np.ndarray) -> np.ndarray:
        """T_map_sensor of a scan whose odometry pose is ``odom_pose``."""
        return self.correction @ odom_pose

    def corrected(self, odom_poses: np.ndarray, keyframe_of_scan: np.ndarray) -> np.ndarray:
        """Every scan's map pose after the last loop, by its keyframe's correction.

        ``odom_poses`` (S, 4, 4): the scans' odometry poses; ``keyframe_of_scan`` (S,): the
        newest keyframe when each scan came (``len(map) - 1`` after its ``add``).
        """
        shift = self.map.poses() @ np.linalg.inv(self.odometry)  # (N, 4, 4) per keyframe
        return shift[np.asarray(keyframe_of_scan)] @ odom_poses

    @property
    def odometry(self) -> np.ndarray:
        """(N, 4, 4) odometry poses of the keyframes (before any loop moved them)."""
        return np.array(self._odometry).reshape(-1, 4, 4)
