"""Relocalisation: every scan placed in a saved map, with no initial guess, then tracked.

Global mode (at the start, and whenever tracking fails): the ``candidates`` keyframes most like
the scan (``skd_ros.mapping.place``) are registered against it; the accepted one with the most
distinct inliers gives T_map_sensor = T_map_keyframe @ T_keyframe_sensor. Tracking mode (after
a fix): the ``track_keyframes`` keyframes nearest the pose predicted by constant velocity are
tried first, and a fix farther than ``max_jump_m`` from the prediction is not taken as
tracking (a kidnapped robot is found again by the global search). A scan that neither finds is
``lost``: no pose, and the next scan searches globally. Each fix is refined by point-to-point
ICP of the scan's keypoints against the keypoints of the ``refine_keyframes`` keyframes nearest
it, in the map frame (one keyframe's keypoints fix the rotation to ~1 deg; several, to better).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from skd_ros.mapping.keyframes import Keyframe, KeypointMap, MapError
from skd_ros.mapping.loops import REFINE_DISTANCE_M, LoopConfig, refine_on_keypoints, verify
from skd_ros.mapping.place import PlaceConfig, PlaceIndex
from skd_ros.registration import RansacConfig, transform_points

MODES = ('tracking', 'global', 'lost')


@dataclass(frozen=True)
class LocaliserConfig:
    """Candidates per scan and the acceptance a fix must pass."""

    candidates: int = 5
    track_keyframes: int = 3
    max_jump_m: float = 3.0
    refine_keyframes: int = 5
    refine_distance_m: float = REFINE_DISTANCE_M
    verify: LoopConfig = field(
        default_factory=lambda: LoopConfig(min_inliers=20, min_keypoint_overlap=0.25)
    )
    place: PlaceConfig = field(default_factory=PlaceConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.candidates < 1 or self.track_keyframes < 0 or self.refine_keyframes < 0:
            raise ValueError('LocaliserConfig: candidates >= 1, track_keyframes and '
                             'refine_keyframes >= 0')  # fmt: skip
        if self.max_jump_m <= 0 or self.refine_distance_m <= 0:
            raise ValueError('LocaliserConfig: max_jump_m and refine_distance_m must be > 0')
        self.verify.validate()
        self.place.validate()
        self.ransac.validate()


@dataclass(frozen=True)
class Fix:
    """One scan's answer: T_map_sensor (None when lost), how it was found, against what."""

    pose: np.ndarray | None
    mode: str
    keyframe: int | None
    inliers: int


class Localiser:
    """Localises scans in ``keypoint_map`` (module docstring)."""

    def __init__(self, keypoint_map: KeypointMap, config: LocaliserConfig | None = None) -> None:
        if len(keypoint_map) == 0:
            raise MapError('cannot localise in an empty map')
        self.config = config or LocaliserConfig()
        self.config.validate()
        self.map = keypoint_map
        self.place = PlaceIndex(self.config.place)
        for keyframe in keypoint_map.keyframes:
            self.place.add(self.place.describe(keyframe.xyz, keyframe.descriptor))
        self._positions = keypoint_map.poses()[:, :3, 3]
        self._in_map = [_to_map(k.xyz, k.pose) for k in keypoint_map.keyframes]
        self._last: np.ndarray | None = None  # T_map_sensor of the last fix
        self._velocity = np.eye(4)  # last motion between two consecutive fixes

    def localise(self, xyz: np.ndarray, descriptor: np.ndarray) -> Fix:
        """Place one scan's keypoints ``xyz`` (K, 3), ``descriptor`` (K, D) in the map.

        Raises ``MapError`` when D is not the map's: the scan was described otherwise (another
        ``describe_radii``) than the map, and no match between them would mean anything.
        """
        if len(descriptor) and descriptor.shape[1] != self.map.descriptor_dim:
            raise MapError(
                f"the scan's descriptors are {descriptor.shape[1]}-D, the map's "
                f'{self.map.descriptor_dim}-D: describe as the map was built (describe_radii)'
            )
        scan = Keyframe(0, '', np.eye(4), xyz, np.zeros(len(xyz)), descriptor)
        fix = None
        if self._last is not None and self.config.track_keyframes > 0:
            predicted = self._last @ self._velocity
            near = np.argsort(np.linalg.norm(self._positions - predicted[:3, 3], axis=1))
            fix = self._best(scan, near[: self.config.track_keyframes], 'tracking')
            jump = np.inf if fix is None else np.linalg.norm(fix.pose[:3, 3] - predicted[:3, 3])
            if jump > self.config.max_jump_m:
                fix = None
        if fix is None:
            vector = self.place.describe(scan.xyz, scan.descriptor)
            ranked = [i for i, _ in self.place.query(vector, self.config.candidates)]
            fix = self._best(scan, ranked, 'global')
        if fix is None:
            self._last, self._velocity = None, np.eye(4)
            return Fix(None, 'lost', None, 0)
        fix = replace(fix, pose=self._refine(scan.xyz, fix.pose))
        if self._last is not None:
            self._velocity = np.linalg.inv(self._last) @ fix.pose
        self._last = fix.pose
        return fix

    def _refine(self, xyz: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """ICP of the keypoints against the nearest keyframes' (module docstring)."""
        if self.config.refine_keyframes == 0:
            return pose
        near = np.argsort(np.linalg.norm(self._positions - pose[:3, 3], axis=1))
        target = np.concatenate([self._in_map[i] for i in near[: self.config.refine_keyframes]])
        return refine_on_keypoints(xyz, target, pose, self.config.refine_distance_m)

    def _best(self, scan: Keyframe, indices, mode: str) -> Fix | None:
        """Return the accepted fix with the most distinct inliers among ``indices``."""
        best = None
        for index in indices:
            keyframe = self.map.keyframes[int(index)]
            transform, inliers = verify(scan, keyframe, self.config.verify, self.config.ransac)
            if transform is not None and (best is None or inliers > best.inliers):
                best = Fix(keyframe.pose @ transform, mode, int(index), inliers)
        return best


def _to_map(xyz: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return transform_points(np.asarray(xyz, dtype=np.float64), pose)
