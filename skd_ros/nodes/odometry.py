"""Scan-to-reference odometry from keypoints and descriptors; no rclpy (tested without ROS).

Each scan is registered (matching, then RANSAC or KISS-Matcher's solver as ``solver`` says,
:func:`skd_ros.registration.register`) against a reference scan: the previous scan
(``match_to='previous'``), or the current keyframe (``match_to='keyframe'``: a scan becomes the
keyframe once it is ``keyframe_distance`` metres or ``keyframe_angle_deg`` degrees from the last
one). ``pose = reference.pose @ T_reference_scan``.

Failure policy: a registration that :func:`skd_ros.registration.accept` refuses is a failure:
fewer than ``min_inliers`` inliers (distinct source points: a garbage cloud whose one point
matches a dense cluster of reference keypoints gathers many inliers on that point alone), an
inlier ratio below ``min_inlier_ratio``, or fewer than ``min_keypoint_overlap`` of the scan's
keypoints within 0.5 m of a reference keypoint under the pose (a wrong pose found on repeated
structure), or, where the raw clouds are kept (``icp_refine``), fewer than
``min_cloud_overlap`` of the scan's 0.5 m voxels within 0.3 m of the reference cloud. Its
scan gets a *predicted* pose (``on_failure='hold'``: the previous pose; ``'constant_velocity'``:
the previous pose times the last good per-scan motion) and never becomes a reference, so a bad
registration cannot enter the pose chain; the next scan is matched against the last good
reference again. After ``max_failures`` failures in a row the reference is re-anchored at the
current scan and its predicted pose (the chain then continues from that guess, and says so).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skd_ros.mapping.keyframes import moved_beyond
from skd_ros.nn.ops import voxel_downsample
from skd_ros.registration import (
    PRODUCT_MUTUAL,
    SOLVERS,
    AcceptanceConfig,
    RansacConfig,
    RegistrationResult,
    accept,
    refine_icp,
    register,
)

ON_FAILURE = ('hold', 'constant_velocity')
MATCH_TO = ('previous', 'keyframe')


class OdometryConfigError(ValueError):
    """An OdometryConfig field out of range; the message names the field."""


@dataclass(frozen=True)
class OdometryConfig:
    """Knobs of the odometry chain: the product's registration defaults.

    ``ransac``: the protocol's numbers; the acceptance fields: ``AcceptanceConfig``'s.
    """

    ransac: RansacConfig = field(default_factory=RansacConfig)
    solver: str = 'ransac'
    mutual: bool = PRODUCT_MUTUAL
    min_inliers: int = AcceptanceConfig.min_inliers
    min_inlier_ratio: float = AcceptanceConfig.min_inlier_ratio
    min_keypoint_overlap: float = AcceptanceConfig.min_keypoint_overlap
    min_cloud_overlap: float = AcceptanceConfig.min_cloud_overlap
    on_failure: str = 'constant_velocity'
    max_failures: int = 3
    match_to: str = 'previous'
    keyframe_distance: float = 2.0
    keyframe_angle_deg: float = 10.0
    icp_refine: bool = False
    icp_max_distance: float = 1.0
    icp_voxel_size: float = 0.3

    @property
    def acceptance(self) -> AcceptanceConfig:
        """The acceptance rule these fields make."""
        return AcceptanceConfig(
            self.min_inliers,
            self.min_inlier_ratio,
            self.min_keypoint_overlap,
            self.min_cloud_overlap,
        )

    def validate(self) -> None:
        """Raise OdometryConfigError naming the first bad field."""
        try:
            self.ransac.validate()
            self.acceptance.validate()
        except ValueError as exc:
            raise OdometryConfigError(f'OdometryConfig: {exc}') from exc
        checks = [
            ('solver', self.solver in SOLVERS, f'must be one of {SOLVERS}'),
            ('on_failure', self.on_failure in ON_FAILURE, f'must be one of {ON_FAILURE}'),
            ('max_failures', self.max_failures >= 1, 'must be >= 1'),
            ('match_to', self.match_to in MATCH_TO, f'must be one of {MATCH_TO}'),
            ('keyframe_distance', self.keyframe_distance >= 0, 'must be >= 0'),
            ('keyframe_angle_deg', self.keyframe_angle_deg >= 0, 'must be >= 0'),
            ('icp_max_distance', self.icp_max_distance > 0, 'must be > 0'),
            ('icp_voxel_size', self.icp_voxel_size >= 0, 'must be >= 0'),
        ]
        for name, ok, rule in checks:
            if not ok:
                raise OdometryConfigError(f'OdometryConfig.{name}={getattr(self, name)!r}: {rule}')


@dataclass
class Frame:
    """A reference scan: keypoints, descriptors, optional raw cloud, and its pose in odom."""

    xyz: np.ndarray
    descriptor: np.ndarray
    cloud: np.ndarray | None
    pose: np.ndarray


@dataclass
class Step:
    """What one scan gave: its pose in odom, the motion since the previous scan, and why."""

    pose: np.ndarray
    relative: np.ndarray
    ok: bool
    status: str
    result: RegistrationResult | None = None
    icp_fitness: float | None = None
    failures: int = 0


class OdometryChain:
    """Chains scan-to-reference registrations into poses (see the module docstring)."""

    def __init__(self, config: OdometryConfig) -> None:
        config.validate()
        self.config = config
        self._reference: Frame | None = None
        self._pose = np.eye(4)
        self._velocity = np.eye(4)  # last good motion between consecutive scans
        self._previous_ok = False
        self._failures = 0

    def step(
        self, xyz: np.ndarray, descriptor: np.ndarray, cloud: np.ndarray | None = None
    ) -> Step:
        """Register one scan (keypoints ``xyz`` (K, 3), ``descriptor`` (K, D)) and chain it."""
        size = self.config.icp_voxel_size
        if cloud is not None and self.config.icp_refine and size > 0 and len(cloud):
            cloud = voxel_downsample(np.asarray(cloud, dtype=np.float32), size)[0]
        previous = self._pose
        if self._reference is None:
            self._reference = Frame(xyz, descriptor, cloud, np.eye(4))
            self._pose, self._previous_ok = np.eye(4), True
            return Step(np.eye(4), np.eye(4), True, 'first scan: the origin of odom')
        reference = self._reference
        if reference.descriptor.shape[1] != descriptor.shape[1]:  # another describe_radii
            status = (f'descriptors changed from {reference.descriptor.shape[1]}-D to '
                      f'{descriptor.shape[1]}-D')  # fmt: skip
            return self._fail(
                previous, status, None, Frame(xyz, descriptor, cloud, previous), True
            )
        result = register(
            xyz,
            descriptor,
            reference.xyz,
            reference.descriptor,
            self.config.ransac,
            self.config.mutual,
            self.config.solver,
        )
        ok, status = accept(
            result, xyz, reference.xyz, self.config.acceptance, cloud, reference.cloud
        )
        if not ok:
            return self._fail(previous, status, result, Frame(xyz, descriptor, cloud, previous))
        transform, fitness = result.transform, None
        if self.config.icp_refine and cloud is not None and reference.cloud is not None:
            icp = refine_icp(cloud, reference.cloud, transform, self.config.icp_max_distance)
            transform, fitness = icp.transform, icp.fitness
        pose = reference.pose @ transform
        relative = np.linalg.inv(previous) @ pose
        if self._previous_ok:
            self._velocity = relative
        self._pose, self._previous_ok, self._failures = pose, True, 0
        if self.config.match_to == 'previous' or self._far(transform):
            self._reference = Frame(xyz, descriptor, cloud, pose)
        return Step(pose, relative, True, status, result, fitness)

    def _fail(
        self,
        previous: np.ndarray,
        status: str,
        result: RegistrationResult | None,
        scan: Frame,
        reanchor: bool = False,
    ) -> Step:
        """Predict the pose of a scan that failed to register; re-anchor after too many.

        ``reanchor``: at once (the reference cannot be matched at all).
        """
        self._failures += 1
        failures = self._failures
        hold = self.config.on_failure == 'hold'
        predicted = previous if hold else previous @ self._velocity
        status = f'failed ({status}); pose predicted by {self.config.on_failure}'
        if reanchor or failures >= self.config.max_failures:
            scan.pose = predicted
            self._reference, self._failures = scan, 0
            status += '; re-anchored at this scan' if reanchor else (
                f'; {failures} failures in a row: re-anchored at this scan')  # fmt: skip
        self._pose, self._previous_ok = predicted, False
        relative = np.linalg.inv(previous) @ predicted
        return Step(predicted, relative, False, status, result, failures=failures)

    def _far(self, transform: np.ndarray) -> bool:
        """Whether ``transform`` moves beyond the keyframe distance or angle."""
        c = self.config
        return moved_beyond(np.eye(4), transform, c.keyframe_distance, c.keyframe_angle_deg)
