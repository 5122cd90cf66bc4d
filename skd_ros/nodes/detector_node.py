"""skd_detector: a lifecycle node, PointCloud2 in -> keypoints and descriptors out.

Where a scan goes: ``_offer`` (executor thread) puts it into the worker's one-slot mailbox;
``_process`` (worker thread) converts it, runs the :class:`~skd_ros.pipeline.Pipeline` and
publishes ``skd/keypoints`` and ``skd/descriptors`` (layout: :mod:`skd_ros.nodes.messages`).

What each state owns (as in ros2/demos lifecycle_py):

- unconfigured: parameters only.
- inactive (``on_configure``): the validated :class:`PipelineConfig`, the loaded pipeline and the
  three lifecycle publishers (keypoints, descriptors, diagnostics).
- active (``on_activate``): the ``points`` subscription, the worker thread and the diagnostics
  and log timers.

Parameters are validated by ``PipelineConfig.validate`` (in ``on_configure`` and for every runtime
change); a runtime change is also refused when it is NaN or names a weights file that does not
load. An accepted runtime change is applied by the worker thread before its next scan, so a model
reload never blocks the executor.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from typing import Any

import numpy as np
import rclpy.parameter
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from skd_ros.cloud import CloudFormatError, xyz
from skd_ros.detectors import available_detectors
from skd_ros.nn.featnet import FeatNet, WeightsError
from skd_ros.nn.skd import SkdNet
from skd_ros.nn.skd_fast import SkdFastNet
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
from skd_ros.nodes.messages import descriptors_cloud, keypoints_cloud
from skd_ros.pipeline import WEIGHTS_FIELDS, ConfigError, Pipeline, PipelineConfig

NODE_NAME = 'skd_detector'
DIAGNOSTICS_PERIOD_S = 1.0
LOG_PERIOD_S = 10.0
WARN_THROTTLE_S = 5.0
COUNTERS = (
    'received',  # scans that reached the subscription
    'processed',  # scans that produced output
    'dropped',  # scans replaced in the mailbox before the worker took them
    'malformed',  # PointCloud2 that cannot be read (no x/y/z, truncated data, bad layout)
    'empty',  # no finite point left
    'nonfinite',  # scans that had NaN/inf points (those points are dropped, the scan is kept)
    'oversize',  # scans with more than max_input_points points (subsampled first)
    'few_keypoints',  # scans that gave fewer than num_keypoints keypoints
    'errors',  # unexpected exceptions while processing (logged with the reason)
    'rebuild_failures',  # runtime parameter changes whose pipeline could not be built
)


def _float_range(low: float, high: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=low, to_value=high, step=0.0)]


def _int_range(low: int, high: int) -> list[IntegerRange]:
    return [IntegerRange(from_value=low, to_value=high, step=1)]


# ROS parameter -> (description, descriptor keywords). Every PipelineConfig field the node exposes
# is here; the defaults come from PipelineConfig itself (config/detector.yaml mirrors them).
PIPELINE_PARAMETERS: dict[str, tuple[str, dict[str, Any]]] = {
    'detector': ('keypoint detector: one of ' + ', '.join(available_detectors()), {}),
    'num_keypoints': ('keypoints per scan (at most)', {'integer_range': _int_range(1, 100_000)}),
    'score_threshold': ('keep only keypoints whose score is at least this', {}),
    'nms_radius': (
        'non-maximum suppression radius in metres (0: off)',
        {'floating_point_range': _float_range(0.0, 100.0)},
    ),
    'nms_cell': (
        'skd_fast: keep the best point per grid cell of this size in metres (0: off)',
        {'floating_point_range': _float_range(0.0, 100.0)},
    ),
    'voxel_size': (
        'voxel grid size in metres applied before detection (0: off)',
        {'floating_point_range': _float_range(0.0, 100.0)},
    ),
    'min_range': (
        'drop points closer than this to the sensor, metres',
        {'floating_point_range': _float_range(0.0, 10_000.0)},
    ),
    'max_range': (
        'drop points farther than this from the sensor, metres',
        {'floating_point_range': _float_range(0.0, 10_000.0)},
    ),
    'max_points': (
        'randomly subsample clouds larger than this after preprocessing',
        {'integer_range': _int_range(1, 100_000_000)},
    ),
    'num_candidates': (
        'candidate points scored per scan',
        {'integer_range': _int_range(1, 10_000_000)},
    ),
    'device': ("torch device: 'cpu' or 'cuda'", {}),
    'precision': (
        "3DFeat-Net inference precision: 'auto' (bf16 where the hardware has it), 'fp32', 'bf16'",
        {},
    ),
    'featnet_weights': ('3DFeat-Net weights file; empty: the shipped weights', {}),
    'skd_weights': ('SKD weights file (skd detectors); empty: the shipped weights', {}),
    'skd_fast_weights': ('skd_fast student weights file; empty: the shipped weights', {}),
    'seed': ('random seed (sampling, random detector)', {}),
}


class DetectorNode(ScanNode):
    """Lifecycle keypoint detector: ``points`` -> ``skd/keypoints``, ``skd/descriptors``."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        self._pipeline: Pipeline | None = None
        self._config: PipelineConfig | None = None
        self._pending: PipelineConfig | None = None  # accepted change, built by the worker
        self._pending_lock = threading.Lock()
        self._subscription = None
        self._report_timers: list[Any] = []
        self._stats = ScanStats(COUNTERS)
        self._last: dict[str, Any] = {}  # last scan's keypoints, latency, timings (diagnostics)
        self._reported: dict[str, int] = {}  # counters at the previous diagnostics message
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        self._frame_id = self.get_parameter('frame_id').value
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

    # ----------------------------------------------------------------- parameters
    def _declare_parameters(self) -> None:
        defaults = PipelineConfig()
        for name, (description, ranges) in PIPELINE_PARAMETERS.items():
            value = getattr(defaults, name)
            if name in WEIGHTS_FIELDS and value is None:
                value = ''
            self.declare_parameter(
                name, value, ParameterDescriptor(description=description, **ranges)
            )
        self.declare_parameter(
            'frame_id', '', ParameterDescriptor(description='output frame; empty: the input frame')
        )
        self.declare_parameter(
            'max_input_points',
            1_000_000,
            ParameterDescriptor(
                description='randomly subsample larger input clouds first (bounds memory/time)',
                integer_range=_int_range(1, 100_000_000),
            ),
        )
        self.declare_parameter(
            'autostart',
            True,
            ParameterDescriptor(description='configure and activate on start', read_only=True),
        )
        self.declare_parameter(
            'qos_reliability',
            'best_effort',
            ParameterDescriptor(
                description="input QoS reliability: 'best_effort' (sensor data) or 'reliable'",
                read_only=True,
            ),
        )
        self.declare_parameter(
            'qos_depth',
            5,
            ParameterDescriptor(
                description='input and output QoS history depth',
                integer_range=_int_range(1, 1000),
                read_only=True,
            ),
        )

    def _config_from(self, changes: dict[str, Any]) -> PipelineConfig:
        """Return the validated PipelineConfig of the parameters overlaid with ``changes``."""
        values = {name: self.get_parameter(name).value for name in PIPELINE_PARAMETERS}
        values.update(changes)
        return PipelineConfig.from_dict(values)

    def _validate_parameters(self, parameters: list[rclpy.parameter.Parameter]) -> Any:
        """Refuse, with the reason, a NaN, what PipelineConfig.validate refuses, bad weights."""
        for p in parameters:
            if isinstance(p.value, float) and math.isnan(p.value):
                return SetParametersResult(successful=False, reason=f'{p.name}: NaN is no value')
        changes = {p.name: p.value for p in parameters if p.name in PIPELINE_PARAMETERS}
        if changes:
            try:
                self._config_from(changes)
                _check_weights(changes)
            except (ConfigError, WeightsError) as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[rclpy.parameter.Parameter]) -> None:
        """Hand an accepted pipeline change to the worker; frame_id applies at once."""
        self._frame_id = self.get_parameter('frame_id').value
        if self._config is not None and any(p.name in PIPELINE_PARAMETERS for p in parameters):
            with self._pending_lock:
                self._pending = self._config_from({})
            self.get_logger().info(
                'parameters changed: '
                + ', '.join(f'{p.name}={p.value}' for p in parameters)
                + ' (applied from the next scan)'
            )

    # ----------------------------------------------------------------- lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Validate the parameters, load the model and create the publishers."""
        try:
            check_reliability('qos_reliability', self.get_parameter('qos_reliability').value)
            config = self._config_from({})
            pipeline = Pipeline(config)
        except Exception as exc:  # noqa: BLE001 - any load failure must be a FAILURE, logged
            self.get_logger().error(f'configure failed: {type(exc).__name__}: {exc}')
            return TransitionCallbackReturn.FAILURE
        self._config, self._pipeline, self._pending = config, pipeline, None
        qos = output_qos(self.get_parameter('qos_depth').value)
        self._outputs = {
            'keypoints': self.create_lifecycle_publisher(PointCloud2, 'skd/keypoints', qos),
            'descriptors': self.create_lifecycle_publisher(PointCloud2, 'skd/descriptors', qos),
            'diagnostics': self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics', 10),
        }
        self.get_logger().info(f'configured: {config}')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start the worker, subscribe to ``points`` and start the report timers."""
        self._worker = Worker(f'{self.get_name()}_worker', self._process, self.loop_runner)
        qos = input_qos(
            self.get_parameter('qos_reliability').value, self.get_parameter('qos_depth').value
        )
        self._subscription = self.create_subscription(PointCloud2, 'points', self._offer, qos)
        self._report_timers = [
            self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics),
            self.create_timer(LOG_PERIOD_S, self._log_summary),
        ]
        self.get_logger().info(f'active: listening on {self._subscription.topic_name}')
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop listening and wait for the scan in progress."""
        self._release_active()
        self.get_logger().info('inactive')
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Free the model and the publishers."""
        self._release_configured()
        self.get_logger().info('unconfigured')
        return TransitionCallbackReturn.SUCCESS

    def _release_active(self) -> None:
        if self._subscription is not None:
            self.destroy_subscription(self._subscription)
            self._subscription = None
        self._stop_worker()
        for timer in self._report_timers:
            self.destroy_timer(timer)
        self._report_timers = []

    def _release_configured(self) -> None:
        self._destroy_outputs()
        self._pipeline = self._config = self._pending = None

    # ----------------------------------------------------------------- scans
    def _process(self, item: tuple[PointCloud2, float]) -> None:
        """Worker thread: one scan in, keypoints and descriptors out (or a counted reason)."""
        msg, received_ms = item
        try:
            self._rebuild_if_pending()
            points = self._read_points(msg)
            if points is None:
                return
            config, pipeline = self._config, self._pipeline
            keypoints = pipeline.run(points, config.num_keypoints)
            count = len(keypoints.xyz)
            if count < config.num_keypoints:
                self._stats.count('few_keypoints')
                self.get_logger().warning(
                    f'{count} of {config.num_keypoints} keypoints from a scan of {len(points)} '
                    'points (too few points, or the score threshold)',
                    throttle_duration_sec=WARN_THROTTLE_S,
                )
            header = Header(stamp=msg.header.stamp, frame_id=self._frame_id or msg.header.frame_id)
            self._outputs['keypoints'].publish(
                keypoints_cloud(header, keypoints.xyz, keypoints.score)
            )
            self._outputs['descriptors'].publish(
                descriptors_cloud(header, keypoints.xyz, keypoints.score, keypoints.descriptor)
            )
            latency = monotonic_ms() - received_ms
            self._stats.count('processed')
            self._stats.latency(latency)
            self._last = {'keypoints': count, 'latency_ms': latency, **keypoints.timings_ms}
        except Exception as exc:  # noqa: BLE001 - the worker must survive any one scan
            self._stats.count('errors')
            self.get_logger().error(
                f'scan skipped: {type(exc).__name__}: {exc}', throttle_duration_sec=WARN_THROTTLE_S
            )

    def _read_points(self, msg: PointCloud2) -> Any:
        """Return the finite (N, 3) points of ``msg``, or None (counted, warned) when unusable."""
        try:
            points = xyz(msg, skip_nonfinite=True)
        except CloudFormatError as exc:
            self._stats.count('malformed')
            self.get_logger().warning(
                f'malformed PointCloud2 skipped: {exc}', throttle_duration_sec=WARN_THROTTLE_S
            )
            return None
        total = msg.width * msg.height
        if len(points) < total:
            self._stats.count('nonfinite')
            self.get_logger().warning(
                f'{total - len(points)} of {total} points are NaN/inf; dropped them',
                throttle_duration_sec=WARN_THROTTLE_S,
            )
        if len(points) == 0:
            self._stats.count('empty')
            self.get_logger().warning(
                'empty scan (no finite point) skipped', throttle_duration_sec=WARN_THROTTLE_S
            )
            return None
        cap = self.get_parameter('max_input_points').value
        if len(points) > cap:
            self._stats.count('oversize')
            self.get_logger().warning(
                f'scan of {len(points)} points > max_input_points {cap}: randomly subsampled',
                throttle_duration_sec=WARN_THROTTLE_S,
            )
            rng = np.random.default_rng(self._config.seed)
            points = points[np.sort(rng.choice(len(points), cap, replace=False))]
        return points

    def _rebuild_if_pending(self) -> None:
        """Apply an accepted parameter change (worker thread).

        ``num_keypoints`` is a per-call argument of ``Pipeline.run``; any other change builds a
        new pipeline (and reloads the model).
        """
        with self._pending_lock:
            config, self._pending = self._pending, None
        if config is None or config == self._config:
            return
        if dataclasses.replace(config, num_keypoints=self._config.num_keypoints) == self._config:
            self._config = config
            return
        try:
            pipeline = Pipeline(config)
        except Exception as exc:  # noqa: BLE001 - keep the running pipeline, say why
            self._stats.count('rebuild_failures')
            self.get_logger().error(
                f'new parameters not applied, keeping the previous pipeline: '
                f'{type(exc).__name__}: {exc}'
            )
            return
        self._config, self._pipeline = config, pipeline
        self.get_logger().info(f'pipeline rebuilt: {config}')

    # ----------------------------------------------------------------- reports
    def _publish_diagnostics(self) -> None:
        counts, median = self._stats.snapshot()
        bad = ('dropped', 'malformed', 'empty', 'errors', 'rebuild_failures')
        grew = [name for name in bad if counts[name] > self._reported.get(name, 0)]
        self._reported = counts
        level = DiagnosticStatus.WARN if grew else DiagnosticStatus.OK
        message = 'ok' if not grew else 'new: ' + ', '.join(grew)
        values = {**counts, 'median_latency_ms': _fmt(median)}
        values.update({f'last_{key}': _fmt(value) for key, value in self._last.items()})
        self._outputs['diagnostics'].publish(
            diagnostic_array(
                self.get_clock().now().to_msg(),
                f'{self.get_name()}: keypoints',
                level,
                message,
                values,
            )
        )

    def _log_summary(self) -> None:
        counts, median = self._stats.snapshot()
        self.get_logger().info(
            f'scans {counts["received"]}, published {counts["processed"]}, '
            f'dropped {counts["dropped"]}, bad {counts["malformed"] + counts["empty"]}, '
            f'median latency {_fmt(median)} ms'
        )


def _check_weights(changes: dict[str, Any]) -> None:
    """Check and load the weights files a change names; WeightsError if one does not load.

    So a file that exists but is truncated, corrupt or of another model is refused when set.
    """
    if changes.get('featnet_weights'):
        FeatNet.load(changes['featnet_weights'])
    if changes.get('skd_weights'):
        SkdNet.load(changes['skd_weights'])
    if changes.get('skd_fast_weights'):
        SkdFastNet.load(changes['skd_fast_weights'])


def _fmt(value: Any) -> str:
    if value is None:
        return 'n/a'
    return f'{value:.1f}' if isinstance(value, float) else str(value)


def main(args: list[str] | None = None) -> None:
    """Console script ``skd_detector``."""
    spin(DetectorNode, args)
