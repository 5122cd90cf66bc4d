"""skd_registration: a lifecycle node, keypoints + descriptors in -> odometry out.

Where a scan goes: ``_offer`` (executor thread) puts the ``skd/descriptors`` message
into the worker's one-slot mailbox; ``_process`` (worker thread) decodes it, steps the
:class:`~skd_ros.nodes.odometry.OdometryChain` (matching, RANSAC per the protocol, optional ICP,
failure policy) and publishes ``skd/odometry``, ``skd/pose``, ``skd/relative_pose``,
``/diagnostics`` and, when ``tf2_msgs`` is importable, ``/tf``.

ICP refinement (``icp_refine``) needs the raw clouds: the node then also subscribes to ``points``
and keeps the last few clouds by stamp; a scan whose raw cloud has not arrived is not refined
(counted as ``icp_skipped``).

What each state owns: inactive (``on_configure``): the validated OdometryConfig, the chain and the
lifecycle publishers; active (``on_activate``): the subscriptions and the worker thread.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any

import numpy as np
import rclpy.parameter
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Pose, PoseStamped, Quaternion, TransformStamped, Vector3
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from skd_ros.cloud import CloudFormatError, xyz
from skd_ros.datasets._geometry import matrix_to_quat
from skd_ros.nodes.common import (
    ScanNode,
    ScanStats,
    Worker,
    check_reliability,
    diagnostic_array,
    input_qos,
    monotonic_ms,
    output_qos,
    spin,
)
from skd_ros.nodes.messages import descriptors_from_cloud
from skd_ros.nodes.odometry import OdometryChain, OdometryConfig, OdometryConfigError, Step
from skd_ros.registration import RansacConfig

NODE_NAME = 'skd_registration'
WARN_THROTTLE_S = 5.0
RAW_CLOUDS_KEPT = 10
COUNTERS = ('received', 'registered', 'failed', 'dropped', 'malformed', 'icp_skipped', 'errors')

RANSAC_PARAMETERS = {
    'inlier_threshold': 'RANSAC inlier threshold, metres (protocol: 1.0)',
    'confidence': 'RANSAC confidence for the adaptive trial count (protocol: 0.99)',
    'min_iterations': 'RANSAC minimum trials (protocol: 10)',
    'max_iterations': 'RANSAC maximum trials (protocol: 10000)',
    'seed': 'RANSAC random seed',
}
ODOMETRY_PARAMETERS = {
    'solver': "matches -> pose: 'ransac' (the protocol's) or 'kiss_matcher' (its GNC-TLS solver)",
    'mutual': 'keep only mutual nearest-neighbour descriptor matches',
    'min_inliers': 'a registration with fewer inliers is a failure',
    'min_inlier_ratio': 'a registration with a lower inlier ratio is a failure',
    'min_keypoint_overlap': (
        'a registration moving fewer of the keypoints within 0.5 m of reference keypoints is a '
        'failure'
    ),
    'min_cloud_overlap': (
        'icp_refine: a registration moving fewer of the scan voxels within 0.3 m of the reference '
        'cloud is a failure'
    ),
    'on_failure': "pose of a failed scan: 'hold' (previous pose) or 'constant_velocity'",
    'max_failures': 're-anchor the reference at the current scan after this many failures',
    'match_to': "register each scan to the 'previous' scan or to the current 'keyframe'",
    'keyframe_distance': 'keyframe mode: new keyframe after this translation, metres',
    'keyframe_angle_deg': 'keyframe mode: new keyframe after this rotation, degrees',
    'icp_refine': 'refine with ICP on the raw clouds (subscribes to points)',
    'icp_max_distance': 'ICP correspondence distance, metres',
    'icp_voxel_size': 'voxel size for the raw clouds before ICP, metres',
}
READ_ONLY = {'icp_refine'}


class RegistrationNode(ScanNode):
    """Lifecycle odometry node: ``skd/descriptors`` -> ``skd/odometry``, ``skd/pose``, /tf."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        self._chain: OdometryChain | None = None
        self._config: OdometryConfig | None = None
        self._inputs: list[Any] = []
        self._raw: OrderedDict[tuple[int, int], PointCloud2] = OrderedDict()
        self._raw_lock = threading.Lock()
        self._stats = ScanStats(COUNTERS)
        self._tf_message = None  # tf2_msgs.msg.TFMessage when importable
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

    # ----------------------------------------------------------------- parameters
    def _declare_parameters(self) -> None:
        defaults = OdometryConfig()
        for name, description in RANSAC_PARAMETERS.items():
            self.declare_parameter(
                name, getattr(defaults.ransac, name), ParameterDescriptor(description=description)
            )
        for name, description in ODOMETRY_PARAMETERS.items():
            self.declare_parameter(
                name,
                getattr(defaults, name),
                ParameterDescriptor(description=description, read_only=name in READ_ONLY),
            )
        strings = {
            'odom_frame': ('odom', 'frame of the published poses'),
            'base_frame': ('', 'child frame of the odometry; empty: the input frame'),
            'qos_reliability': ('reliable', "descriptors QoS: 'reliable' or 'best_effort'"),
            'points_qos_reliability': (
                'best_effort',
                "raw points QoS (icp_refine): 'best_effort' (sensor data) or 'reliable'",
            ),
        }
        for name, (value, description) in strings.items():
            read_only = name.endswith('qos_reliability')
            self.declare_parameter(
                name, value, ParameterDescriptor(description=description, read_only=read_only)
            )
        for name, value, description in (
            ('qos_depth', 5, 'input and output QoS history depth'),
            ('publish_tf', True, 'publish odom -> base on /tf (needs tf2_msgs)'),
            ('autostart', True, 'configure and activate on start'),
        ):
            self.declare_parameter(
                name, value, ParameterDescriptor(description=description, read_only=True)
            )

    def _config_from(self, changes: dict[str, Any]) -> OdometryConfig:
        """Return the OdometryConfig of the current parameters overlaid with ``changes``."""
        names = list(RANSAC_PARAMETERS) + list(ODOMETRY_PARAMETERS)
        values = {name: self.get_parameter(name).value for name in names}
        values.update(changes)
        ransac = RansacConfig(**{name: values.pop(name) for name in RANSAC_PARAMETERS})
        return OdometryConfig(ransac=ransac, **values)

    def _validate_parameters(self, parameters: list[rclpy.parameter.Parameter]) -> Any:
        """Reject a change that OdometryConfig.validate rejects, with its reason."""
        changes = {
            p.name: p.value
            for p in parameters
            if p.name in RANSAC_PARAMETERS or p.name in ODOMETRY_PARAMETERS
        }
        try:
            self._config_from(changes).validate()
        except OdometryConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[rclpy.parameter.Parameter]) -> None:
        """Apply accepted changes from the next scan (the chain reads its config per scan)."""
        if self._chain is not None:
            self._chain.config = self._config = self._config_from({})

    # ----------------------------------------------------------------- lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Validate the parameters, create the chain and the publishers."""
        try:
            for name in ('qos_reliability', 'points_qos_reliability'):
                check_reliability(name, self.get_parameter(name).value)
            config = self._config_from({})
            self._chain = OdometryChain(config)
        except ValueError as exc:  # OdometryConfigError and bad QoS names
            self.get_logger().error(f'configure failed: {exc}')
            return TransitionCallbackReturn.FAILURE
        self._config = config
        qos = output_qos(self.get_parameter('qos_depth').value)
        self._outputs = {
            'odometry': self.create_lifecycle_publisher(Odometry, 'skd/odometry', qos),
            'pose': self.create_lifecycle_publisher(PoseStamped, 'skd/pose', qos),
            'relative': self.create_lifecycle_publisher(PoseStamped, 'skd/relative_pose', qos),
            'diagnostics': self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics', 10),
        }
        if self.get_parameter('publish_tf').value:
            self._create_tf_publisher()
        self.get_logger().info(f'configured: {config}')
        return TransitionCallbackReturn.SUCCESS

    def _create_tf_publisher(self) -> None:
        try:
            from tf2_msgs.msg import TFMessage
        except ImportError:
            self.get_logger().warning(
                '/tf disabled: tf2_msgs is not importable (not in the PyPI ROS wheels); '
                'skd/odometry and skd/pose carry the same pose'
            )
            return
        self._tf_message = TFMessage
        self._outputs['tf'] = self.create_lifecycle_publisher(TFMessage, '/tf', 100)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start the worker and subscribe to the descriptors (and raw points for ICP)."""
        self._worker = Worker(f'{self.get_name()}_worker', self._process, self.loop_runner)
        qos = input_qos(
            self.get_parameter('qos_reliability').value, self.get_parameter('qos_depth').value
        )
        self._inputs = [self.create_subscription(PointCloud2, 'skd/descriptors', self._offer, qos)]
        if self._config.icp_refine:
            raw_qos = input_qos(
                self.get_parameter('points_qos_reliability').value,
                self.get_parameter('qos_depth').value,
            )
            self._inputs.append(
                self.create_subscription(PointCloud2, 'points', self._on_points, raw_qos)
            )
        self.get_logger().info('active')
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop listening and wait for the scan in progress."""
        self._release_active()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Forget the pose chain and free the publishers."""
        self._release_configured()
        return TransitionCallbackReturn.SUCCESS

    def _release_active(self) -> None:
        for subscription in self._inputs:
            self.destroy_subscription(subscription)
        self._inputs = []
        self._stop_worker()
        with self._raw_lock:
            self._raw.clear()

    def _release_configured(self) -> None:
        self._destroy_outputs()
        self._chain = self._config = self._tf_message = None

    # ----------------------------------------------------------------- scans
    def _on_points(self, msg: PointCloud2) -> None:
        """Executor thread: keep the last raw clouds by stamp, for ICP."""
        with self._raw_lock:
            self._raw[_stamp_key(msg.header.stamp)] = msg
            while len(self._raw) > RAW_CLOUDS_KEPT:
                self._raw.popitem(last=False)

    def _process(self, item: tuple[PointCloud2, float]) -> None:
        """Worker thread: one descriptor cloud in, one pose out."""
        msg, received_ms = item
        try:
            try:
                keypoints, _, descriptor = descriptors_from_cloud(msg)
            except CloudFormatError as exc:
                self._stats.count('malformed')
                self.get_logger().warning(
                    f'malformed descriptor cloud skipped: {exc}',
                    throttle_duration_sec=WARN_THROTTLE_S,
                )
                return
            step = self._chain.step(keypoints, descriptor, self._raw_cloud(msg))
            self._publish(msg.header, step, monotonic_ms() - received_ms)
        except Exception as exc:  # noqa: BLE001 - the worker must survive any one scan
            self._stats.count('errors')
            self.get_logger().error(
                f'scan skipped: {type(exc).__name__}: {exc}', throttle_duration_sec=WARN_THROTTLE_S
            )

    def _raw_cloud(self, msg: PointCloud2) -> np.ndarray | None:
        """Return the raw (N, 3) points with the stamp of ``msg`` when ICP wants them."""
        if not self._config.icp_refine:
            return None
        with self._raw_lock:
            raw = self._raw.get(_stamp_key(msg.header.stamp))
        if raw is None:
            self._stats.count('icp_skipped')
            return None
        return xyz(raw, skip_nonfinite=True)

    def _publish(self, header: Header, step: Step, latency_ms: float) -> None:
        odom_frame = self.get_parameter('odom_frame').value
        child = self.get_parameter('base_frame').value or header.frame_id
        stamp = header.stamp
        pose = _pose(step.pose)
        odometry = Odometry(header=Header(stamp=stamp, frame_id=odom_frame), child_frame_id=child)
        odometry.pose.pose = pose
        odometry.pose.covariance = _covariance(step.ok)
        self._outputs['odometry'].publish(odometry)
        self._outputs['pose'].publish(
            PoseStamped(header=Header(stamp=stamp, frame_id=odom_frame), pose=pose)
        )
        self._outputs['relative'].publish(
            PoseStamped(header=Header(stamp=stamp, frame_id=child), pose=_pose(step.relative))
        )
        if 'tf' in self._outputs:
            transform = TransformStamped(
                header=Header(stamp=stamp, frame_id=odom_frame), child_frame_id=child
            )
            position = pose.position
            transform.transform.translation = Vector3(x=position.x, y=position.y, z=position.z)
            transform.transform.rotation = pose.orientation
            self._outputs['tf'].publish(self._tf_message(transforms=[transform]))
        self._stats.count('registered' if step.ok else 'failed')
        self._stats.latency(latency_ms)
        if not step.ok:
            self.get_logger().warning(
                f'registration failed: {step.status}', throttle_duration_sec=WARN_THROTTLE_S
            )
        self._publish_diagnostics(stamp, step, latency_ms)

    def _publish_diagnostics(self, stamp: Any, step: Step, latency_ms: float) -> None:
        counts, median = self._stats.snapshot()
        values: dict[str, Any] = {'status': step.status, 'latency_ms': f'{latency_ms:.1f}'}
        if step.result is not None:
            values.update(
                inliers=step.result.num_inliers,
                distinct_inliers=step.result.distinct_inliers,
                inlier_ratio=f'{step.result.inlier_ratio:.4f}',
                iterations=step.result.iterations,
                ransac_time_ms=f'{step.result.time_ms:.1f}',
            )
        if step.icp_fitness is not None:
            values['icp_fitness'] = f'{step.icp_fitness:.4f}'
        values.update(counts)
        values['median_latency_ms'] = 'n/a' if median is None else f'{median:.1f}'
        level = DiagnosticStatus.OK if step.ok else DiagnosticStatus.WARN
        self._outputs['diagnostics'].publish(
            diagnostic_array(stamp, f'{self.get_name()}: registration', level, step.status, values)
        )


def _stamp_key(stamp: Any) -> tuple[int, int]:
    return stamp.sec, stamp.nanosec


def _pose(transform: np.ndarray) -> Pose:
    """Convert a 4x4 rigid transform to a geometry_msgs/Pose."""
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in transform[:3, 3])
    x, y, z, w = (float(c) for c in matrix_to_quat(transform[:3, :3]))
    pose.orientation = Quaternion(x=x, y=y, z=z, w=w)
    return pose


def _covariance(ok: bool) -> list[float]:
    """Diagonal pose covariance: small for a registered scan, large for a predicted one."""
    variance = 0.01 if ok else 1.0
    return [variance if i % 7 == 0 else 0.0 for i in range(36)]


def main(args: list[str] | None = None) -> None:
    """Console script ``skd_registration``."""
    spin(RegistrationNode, args)
