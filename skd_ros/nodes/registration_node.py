"""skd_registration: a lifecycle node, keypoints + descriptors in -> odometry out.

Where a scan goes: ``_offer`` (executor thread) puts the ``skd/descriptors`` message
into the worker's one-slot mailbox; ``_process`` (worker thread) decodes it, steps the
:class:`~skd_ros.nodes.odometry.OdometryChain` (matching, RANSAC per the protocol, optional ICP,
failure policy) and publishes ``skd/odometry``, ``skd/pose``, ``skd/relative_pose``,
``/diagnostics`` and, when ``tf2_msgs`` is importable, ``/tf``.

ICP refinement (``icp_refine``) needs the raw clouds: the node then also subscribes to ``points``
and keeps the last few clouds by stamp; a scan whose raw cloud has not arrived is not refined
(counted as ``icp_skipped``).

The keypoint map (``skd_ros.mapping``): with ``mapping`` the registered scans make keyframes and
loops are closed as they come; ``skd/map/pose`` and ``skd/map/odometry`` carry the corrected pose
in ``map_frame``, ``skd/map/loops`` the loop constraints (a MarkerArray for RViz / Foxglove), and
``map_save_path`` gets the map on deactivation. With ``map_file`` every scan is localised in that
saved map with no initial guess (tracked after a fix, found again after a kidnap); a map file
that cannot be read, or that another network described (``descriptor_weights``), fails the
configuration with its reason (the node stays up, unconfigured).
The diagnostics name ``map_frame`` and the ``pose_source`` of each output.

What each state owns: inactive (``on_configure``): the validated OdometryConfig, the chain and the
lifecycle publishers; active (``on_activate``): the subscriptions and the worker thread.

Parameters are validated by ``OdometryConfig.validate`` on the executor; the worker applies an
accepted runtime change before its next scan. The map file loads, and the map is saved, on the
main thread, off the executor: the node answers lifecycle and parameter requests meanwhile.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, TransformStamped, Vector3
from nav_msgs.msg import Odometry
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from skd_ros.cloud import CloudFormatError, xyz
from skd_ros.datasets._geometry import matrix_to_quat
from skd_ros.datasets.rosbag import header_stamp_ns
from skd_ros.mapping.keyframes import MapError
from skd_ros.mapping.localise import Localiser
from skd_ros.mapping.map_file import descriptor_id, load_map, require_descriptor, save_map
from skd_ros.mapping.mapper import Mapper, MapperConfig
from skd_ros.nn.featnet import DEFAULT_WEIGHTS
from skd_ros.nodes.common import (
    ParameterBinding,
    ParameterSpec,
    ScanNode,
    ScanStats,
    diagnostic_array,
    input_qos,
    monotonic_ms,
    output_qos,
    spin,
)
from skd_ros.nodes.messages import descriptors_from_cloud
from skd_ros.nodes.odometry import OdometryChain, OdometryConfig, Step
from skd_ros.registration import RansacConfig

NODE_NAME = 'skd_registration'
WARN_THROTTLE_S = 5.0
RAW_CLOUDS_KEPT = 10
COUNTERS = (
    'received',
    'registered',
    'failed',
    'dropped',
    'malformed',
    'icp_skipped',
    'errors',
    'rebuild_failures',
)
_DEFAULTS = OdometryConfig()

RANSAC_PARAMETERS = {
    'inlier_threshold': ParameterSpec(
        _DEFAULTS.ransac.inlier_threshold, 'RANSAC inlier threshold, metres (protocol: 1.0)'
    ),
    'confidence': ParameterSpec(
        _DEFAULTS.ransac.confidence,
        'RANSAC confidence for the adaptive trial count (protocol: 0.99)',
    ),
    'min_iterations': ParameterSpec(
        _DEFAULTS.ransac.min_iterations, 'RANSAC minimum trials (protocol: 10)'
    ),
    'max_iterations': ParameterSpec(
        _DEFAULTS.ransac.max_iterations, 'RANSAC maximum trials (protocol: 10000)'
    ),
    'seed': ParameterSpec(_DEFAULTS.ransac.seed, 'RANSAC random seed'),
}
ODOMETRY_PARAMETERS = {
    'solver': ParameterSpec(
        _DEFAULTS.solver,
        "matches -> pose: 'ransac' (the protocol's) or 'kiss_matcher' (its GNC-TLS solver)",
    ),
    'mutual': ParameterSpec(
        _DEFAULTS.mutual, 'keep only mutual nearest-neighbour descriptor matches'
    ),
    'min_inliers': ParameterSpec(
        _DEFAULTS.min_inliers, 'a registration with fewer inliers is a failure'
    ),
    'min_inlier_ratio': ParameterSpec(
        _DEFAULTS.min_inlier_ratio, 'a registration with a lower inlier ratio is a failure'
    ),
    'min_keypoint_overlap': ParameterSpec(
        _DEFAULTS.min_keypoint_overlap,
        'a registration moving fewer of the keypoints within 0.5 m of reference keypoints is a '
        'failure',
    ),
    'min_cloud_overlap': ParameterSpec(
        _DEFAULTS.min_cloud_overlap,
        'icp_refine: a registration moving fewer of the scan voxels within 0.3 m of the '
        'reference cloud is a failure',
    ),
    'on_failure': ParameterSpec(
        _DEFAULTS.on_failure,
        "pose of a failed scan: 'hold' (previous pose) or 'constant_velocity'",
    ),
    'max_failures': ParameterSpec(
        _DEFAULTS.max_failures,
        're-anchor the reference at the current scan after this many failures',
    ),
    'match_to': ParameterSpec(
        _DEFAULTS.match_to,
        "register each scan to the 'previous' scan or to the current 'keyframe'",
    ),
    'keyframe_distance': ParameterSpec(
        _DEFAULTS.keyframe_distance, 'keyframe mode: new keyframe after this translation, metres'
    ),
    'keyframe_angle_deg': ParameterSpec(
        _DEFAULTS.keyframe_angle_deg, 'keyframe mode: new keyframe after this rotation, degrees'
    ),
    'icp_refine': ParameterSpec(
        _DEFAULTS.icp_refine,
        'refine with ICP on the raw clouds (subscribes to points)',
        read_only=True,
    ),
    'icp_max_distance': ParameterSpec(
        _DEFAULTS.icp_max_distance, 'ICP correspondence distance, metres'
    ),
    'icp_voxel_size': ParameterSpec(
        _DEFAULTS.icp_voxel_size, 'voxel size for the raw clouds before ICP, metres'
    ),
}
PARAMETERS = {
    **RANSAC_PARAMETERS,
    **ODOMETRY_PARAMETERS,
    'odom_frame': ParameterSpec('odom', 'frame of the published poses'),
    'base_frame': ParameterSpec('', 'child frame of the odometry; empty: the input frame'),
    'qos_reliability': ParameterSpec(
        'reliable', "descriptors QoS: 'reliable' or 'best_effort'", read_only=True
    ),
    'points_qos_reliability': ParameterSpec(
        'best_effort',
        "raw points QoS (icp_refine): 'best_effort' (sensor data) or 'reliable'",
        read_only=True,
    ),
    'mapping': ParameterSpec(
        False,
        'keep keyframes in a keypoint map and close loops (skd_ros.mapping)',
        read_only=True,
    ),
    'map_file': ParameterSpec(
        '', 'localise every scan in this saved map (.mcap), with no initial guess', read_only=True
    ),
    'map_save_path': ParameterSpec(
        '', 'mapping: write the map here (.mcap) on deactivation', read_only=True
    ),
    'descriptor_weights': ParameterSpec(
        '',
        "the network that describes skd/descriptors (the detector node's descriptor_weights, "
        'else its featnet_weights); empty: the shipped featnet.pt. A map_file described by '
        'another is refused; a saved map records it',
        read_only=True,
    ),
    'map_frame': ParameterSpec(
        'map', 'frame of skd/map/pose, skd/map/odometry and the map', read_only=True
    ),
    'qos_depth': ParameterSpec(5, 'input and output QoS history depth', read_only=True),
    'publish_tf': ParameterSpec(
        True, 'publish odom -> base on /tf (needs tf2_msgs)', read_only=True
    ),
    'autostart': ParameterSpec(True, 'configure and activate on start', read_only=True),
}


def odometry_config(values: dict[str, Any]) -> OdometryConfig:
    """Return the validated OdometryConfig of RANSAC and odometry parameter values."""
    values = dict(values)
    ransac = RansacConfig(**{name: values.pop(name) for name in RANSAC_PARAMETERS})
    config = OdometryConfig(ransac=ransac, **values)
    config.validate()
    return config


class RegistrationNode(ScanNode):
    """Lifecycle odometry node: ``skd/descriptors`` -> ``skd/odometry``, ``skd/pose``, /tf."""

    RELIABILITY_PARAMETERS = ('qos_reliability', 'points_qos_reliability')

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        self._chain: OdometryChain | None = None
        self._inputs: list[Any] = []
        self._raw: OrderedDict[tuple[int, int], PointCloud2] = OrderedDict()
        self._raw_lock = threading.Lock()
        self._stats = ScanStats(COUNTERS)
        self._tf_message = None  # tf2_msgs.msg.TFMessage when importable
        self._mapper: Mapper | None = None
        self._localiser: Localiser | None = None
        super().__init__(node_name, **kwargs)
        self._binding = ParameterBinding(
            self, PARAMETERS, [*RANSAC_PARAMETERS, *ODOMETRY_PARAMETERS], odometry_config
        )

    # ----------------------------------------------------------------- lifecycle
    def _build(self, config: OdometryConfig) -> None:
        """Create the chain, and the map (loaded from ``map_file``); off the executor."""
        self._chain = OdometryChain(config)
        self._configure_map(config)

    def _create_outputs(self) -> None:
        qos = output_qos(self.get_parameter('qos_depth').value)
        self._outputs = {
            'odometry': self.create_lifecycle_publisher(Odometry, 'skd/odometry', qos),
            'pose': self.create_lifecycle_publisher(PoseStamped, 'skd/pose', qos),
            'relative': self.create_lifecycle_publisher(PoseStamped, 'skd/relative_pose', qos),
            'diagnostics': self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics', 10),
        }
        if self._mapper is not None or self._localiser is not None:
            self._outputs['map_pose'] = self.create_lifecycle_publisher(
                PoseStamped, 'skd/map/pose', qos
            )
            self._outputs['map_odometry'] = self.create_lifecycle_publisher(
                Odometry, 'skd/map/odometry', qos
            )
        if self._mapper is not None:
            self._outputs['loops'] = self.create_lifecycle_publisher(
                MarkerArray, 'skd/map/loops', output_qos(1)
            )
        if self.get_parameter('publish_tf').value:
            self._create_tf_publisher()

    def _configure_map(self, config: OdometryConfig) -> None:
        """Start a keypoint map (``mapping``) or load one to localise in (``map_file``)."""
        mapping = self.get_parameter('mapping').value
        map_file = self.get_parameter('map_file').value
        if mapping and map_file:
            raise MapError('mapping and map_file exclude each other: build a map or localise')
        frame = self.get_parameter('map_frame').value
        weights = self.get_parameter('descriptor_weights').value or str(DEFAULT_WEIGHTS)
        if mapping:
            info = {'descriptor': descriptor_id(weights)}
            self._mapper = Mapper(MapperConfig(ransac=config.ransac), frame, info)
        elif map_file:
            keypoint_map = load_map(map_file)
            fix = 'set descriptor_weights (here and on skd_detector)'
            require_descriptor(keypoint_map, weights, fix)
            self._localiser = Localiser(keypoint_map)
            self.get_logger().info(
                f'localising in {map_file}: {len(keypoint_map)} keyframes in frame '
                f'{keypoint_map.map_frame!r}'
            )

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
        self._start_worker()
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
        """Stop listening, wait for the scan in progress, save the map (``map_save_path``)."""
        self._release_active()
        self._off_executor(self._save_map)
        return super().on_deactivate(state)

    def _save_map(self) -> None:
        path = self.get_parameter('map_save_path').value
        if self._mapper is None or not path or len(self._mapper.map) == 0:
            return
        try:
            save_map(self._mapper.map, path)
        except (MapError, OSError) as exc:
            self.get_logger().error(f'map not saved to {path}: {exc}')
            return
        self.get_logger().info(
            f'map saved to {path}: {len(self._mapper.map)} keyframes, '
            f'{len(self._mapper.loops)} loops'
        )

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
        self._mapper = self._localiser = None

    def _reconfigure(self, config: OdometryConfig) -> None:
        """Worker thread: apply an accepted change (the chain reads its config per scan)."""
        self._chain.config = self._config = config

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
                keypoints, score, descriptor = descriptors_from_cloud(msg)
            except CloudFormatError as exc:
                self._stats.count('malformed')
                self.get_logger().warning(
                    f'malformed descriptor cloud skipped: {exc}',
                    throttle_duration_sec=WARN_THROTTLE_S,
                )
                return
            step = self._chain.step(keypoints, descriptor, self._raw_cloud(msg))
            map_pose, source = self._place(msg, step, keypoints, score, descriptor)
            self._publish(msg.header, step, monotonic_ms() - received_ms, map_pose, source)
        except Exception as exc:  # noqa: BLE001 - the worker must survive any one scan
            self._stats.count('errors')
            self.get_logger().error(
                f'scan skipped: {type(exc).__name__}: {exc}', throttle_duration_sec=WARN_THROTTLE_S
            )

    def _place(self, msg: PointCloud2, step: Step, keypoints, score, descriptor):
        """Return the scan's map pose and its source: the mapper's, the localiser's, or none."""
        header = msg.header
        if self._localiser is not None:
            fix = self._localiser.localise(keypoints, descriptor)
            return fix.pose, f'map ({fix.mode})'
        if self._mapper is None:
            return None, 'odometry'
        if step.ok:  # a predicted pose never makes a keyframe
            update = self._mapper.add(header_stamp_ns(msg), header.frame_id, step.pose,
                                      keypoints, score, descriptor)  # fmt: skip
            if update.loop is not None:
                self._publish_loops(header)
                self.get_logger().info(
                    f'loop closed: keyframe {update.loop.source} -> {update.loop.target} '
                    f'({update.loop.inliers} inliers); {len(self._mapper.loops)} loops'
                )
        return self._mapper.map_pose(step.pose), 'odometry + loop closure'

    def _publish_loops(self, header: Header) -> None:
        """All loops as one LINE_LIST marker between keyframe positions, in map_frame."""
        positions = self._mapper.map.poses()[:, :3, 3]
        marker = Marker(
            header=Header(stamp=header.stamp, frame_id=self.get_parameter('map_frame').value),
            ns='skd_loops', id=0, type=Marker.LINE_LIST, action=Marker.ADD,
        )  # fmt: skip
        marker.pose.orientation.w = 1.0
        marker.scale.x = 0.1
        marker.color.g = marker.color.a = 1.0
        for loop in self._mapper.loops:
            for index in (loop.source, loop.target):
                x, y, z = (float(v) for v in positions[index])
                marker.points.append(Point(x=x, y=y, z=z))
        self._outputs['loops'].publish(MarkerArray(markers=[marker]))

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

    def _publish(
        self,
        header: Header,
        step: Step,
        latency_ms: float,
        map_pose: np.ndarray | None = None,
        source: str = 'odometry',
    ) -> None:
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
        if map_pose is not None and 'map_pose' in self._outputs:
            self._publish_map_pose(stamp, child, map_pose)
        self._stats.count('registered' if step.ok else 'failed')
        self._stats.latency(latency_ms)
        if not step.ok:
            self.get_logger().warning(
                f'registration failed: {step.status}', throttle_duration_sec=WARN_THROTTLE_S
            )
        self._publish_diagnostics(stamp, step, latency_ms, source)

    def _publish_map_pose(self, stamp: Any, child: str, transform: np.ndarray) -> None:
        frame = self.get_parameter('map_frame').value
        pose = _pose(transform)
        self._outputs['map_pose'].publish(
            PoseStamped(header=Header(stamp=stamp, frame_id=frame), pose=pose)
        )
        odometry = Odometry(header=Header(stamp=stamp, frame_id=frame), child_frame_id=child)
        odometry.pose.pose = pose
        self._outputs['map_odometry'].publish(odometry)

    def _publish_diagnostics(
        self, stamp: Any, step: Step, latency_ms: float, source: str = 'odometry'
    ) -> None:
        counts, median = self._stats.snapshot()
        values: dict[str, Any] = {'status': step.status, 'latency_ms': f'{latency_ms:.1f}'}
        values['pose_source'] = source
        if self._mapper is not None or self._localiser is not None:
            values['map_frame'] = self.get_parameter('map_frame').value
        if self._mapper is not None:
            values.update(keyframes=len(self._mapper.map), loops=len(self._mapper.loops))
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
