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
change); a runtime change is also refused when it is NaN or names a file that is no torch weights
file (by its zip directory: the executor never loads weights). The model loads on the main
thread, off the executor: at configuration (the node answers lifecycle and parameter requests
meanwhile) and for an accepted runtime change, which the worker builds before its next scan; a
change whose pipeline cannot be built keeps the running one (``rebuild_failures``).
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from skd_ros.cloud import CloudFormatError, xyz
from skd_ros.detectors import available_detectors
from skd_ros.nn.featnet import WeightsError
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
from skd_ros.nodes.messages import descriptors_cloud, keypoints_cloud
from skd_ros.pipeline import WEIGHTS_FIELDS, Pipeline, PipelineConfig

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


_DEFAULTS = PipelineConfig()


def _pipeline(
    name: str, description: str, bounds: tuple[float, float] | None = None
) -> ParameterSpec:
    """Return a PipelineConfig field's parameter; its default ('' for the shipped weights).

    A tuple default is declared as a list, the form YAML and ``ros2 param`` give it.
    """
    value = getattr(_DEFAULTS, name)
    value = list(value) if isinstance(value, tuple) else value
    return ParameterSpec('' if value is None else value, description, range=bounds)


# Every PipelineConfig field the node exposes; the defaults come from PipelineConfig itself
# (config/detector.yaml mirrors them).
PIPELINE_PARAMETERS = {
    'detector': _pipeline(
        'detector', 'keypoint detector: one of ' + ', '.join(available_detectors())
    ),
    'num_keypoints': _pipeline('num_keypoints', 'keypoints per scan (at most)', (1, 100_000)),
    'score_threshold': _pipeline(
        'score_threshold', 'keep only keypoints whose score is at least this'
    ),
    'nms_radius': _pipeline(
        'nms_radius', 'non-maximum suppression radius in metres (0: off)', (0.0, 100.0)
    ),
    'nms_cell': _pipeline(
        'nms_cell',
        'skd_fast: keep the best point per grid cell of this size in metres (0: off)',
        (0.0, 100.0),
    ),
    'min_vertical_share': _pipeline(
        'min_vertical_share',
        'skd_fast: points whose 1 m neighbourhood has less vertical spread than this share '
        'come last (0: off)',
        (0.0, 1.0),
    ),
    'voxel_size': _pipeline(
        'voxel_size', 'voxel grid size in metres applied before detection (0: off)', (0.0, 100.0)
    ),
    'min_range': _pipeline(
        'min_range', 'drop points closer than this to the sensor, metres', (0.0, 10_000.0)
    ),
    'max_range': _pipeline(
        'max_range', 'drop points farther than this from the sensor, metres', (0.0, 10_000.0)
    ),
    'max_points': _pipeline(
        'max_points',
        'randomly subsample clouds larger than this after preprocessing',
        (1, 100_000_000),
    ),
    'num_candidates': _pipeline(
        'num_candidates', 'candidate points scored per scan', (1, 10_000_000)
    ),
    'describe_samples': _pipeline(
        'describe_samples', 'points per ball of each output descriptor', (1, 4096)
    ),
    'describe_radii': _pipeline(
        'describe_radii',
        'ball radii of the output descriptor in metres: one 32-D part per radius, concatenated',
    ),
    'device': _pipeline('device', "torch device: 'cpu' or 'cuda'"),
    'precision': _pipeline(
        'precision',
        "3DFeat-Net inference precision: 'auto' (bf16 where the hardware has it), 'fp32', 'bf16'",
    ),
    'featnet_weights': _pipeline(
        'featnet_weights',
        '3DFeat-Net weights file the detectors score with (and describe, unless '
        'descriptor_weights); empty: the shipped weights',
    ),
    'descriptor_weights': _pipeline(
        'descriptor_weights',
        '3DFeat-Net weights file of the output descriptors; empty: as featnet_weights',
    ),
    'skd_weights': _pipeline(
        'skd_weights', 'SKD weights file (skd detectors); empty: the shipped weights'
    ),
    'skd_fast_weights': _pipeline(
        'skd_fast_weights', 'skd_fast student weights file; empty: the shipped weights'
    ),
    'seed': _pipeline('seed', 'random seed (sampling, random detector)'),
}
PARAMETERS = {
    **PIPELINE_PARAMETERS,
    'frame_id': ParameterSpec('', 'output frame; empty: the input frame'),
    'max_input_points': ParameterSpec(
        1_000_000,
        'randomly subsample larger input clouds first (bounds memory/time)',
        range=(1, 100_000_000),
    ),
    'autostart': ParameterSpec(True, 'configure and activate on start', read_only=True),
    'qos_reliability': ParameterSpec(
        'best_effort',
        "input QoS reliability: 'best_effort' (sensor data) or 'reliable'",
        read_only=True,
    ),
    'qos_depth': ParameterSpec(
        5, 'input and output QoS history depth', read_only=True, range=(1, 1000)
    ),
}


class DetectorNode(ScanNode):
    """Lifecycle keypoint detector: ``points`` -> ``skd/keypoints``, ``skd/descriptors``."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        self._pipeline: Pipeline | None = None
        self._subscription = None
        self._report_timers: list[Any] = []
        self._stats = ScanStats(COUNTERS)
        self._last: dict[str, Any] = {}  # last scan's keypoints, latency, timings (diagnostics)
        self._reported: dict[str, int] = {}  # counters at the previous diagnostics message
        super().__init__(node_name, **kwargs)
        self._binding = ParameterBinding(
            self, PARAMETERS, PIPELINE_PARAMETERS, PipelineConfig.from_dict, _check_weights
        )

    # ----------------------------------------------------------------- lifecycle
    def _build(self, config: PipelineConfig) -> None:
        """Load the model (off the executor)."""
        self._pipeline = Pipeline(config)

    def _create_outputs(self) -> None:
        qos = output_qos(self.get_parameter('qos_depth').value)
        self._outputs = {
            'keypoints': self.create_lifecycle_publisher(PointCloud2, 'skd/keypoints', qos),
            'descriptors': self.create_lifecycle_publisher(PointCloud2, 'skd/descriptors', qos),
            'diagnostics': self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics', 10),
        }

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start the worker, subscribe to ``points`` and start the report timers."""
        self._start_worker()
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
        self._pipeline = self._config = None

    # ----------------------------------------------------------------- scans
    def _process(self, item: tuple[PointCloud2, float]) -> None:
        """Worker thread: one scan in, keypoints and descriptors out (or a counted reason)."""
        msg, received_ms = item
        try:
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
            frame_id = self.get_parameter('frame_id').value or msg.header.frame_id
            header = Header(stamp=msg.header.stamp, frame_id=frame_id)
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

    def _reconfigure(self, config: PipelineConfig) -> None:
        """Worker thread: apply an accepted parameter change.

        ``num_keypoints`` is a per-call argument of ``Pipeline.run``; any other change builds a
        new pipeline (and reloads the model); when that fails the running one is kept.
        """
        if dataclasses.replace(config, num_keypoints=self._config.num_keypoints) != self._config:
            self._pipeline = Pipeline(config)
            self.get_logger().info(f'pipeline rebuilt: {config}')
        self._config = config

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
        publisher = self._outputs.get('diagnostics')  # None once cleaned up meanwhile
        if publisher is None:
            return
        publisher.publish(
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
    """Refuse (WeightsError) a changed weights file that is no torch zip: reads its directory.

    The executor never waits for a file: one that another process holds a lease on (opening it
    would wait for that process) is checked when it loads. The full check (CRC, unpickling,
    the model's shapes) is the load's, off the executor.
    """
    for name in WEIGHTS_FIELDS:
        path = changes.get(name)
        if not path:
            continue
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except BlockingIOError:
            continue
        except OSError as exc:
            raise WeightsError(f'{path}: cannot be opened ({exc.strerror})') from None
        with os.fdopen(fd, 'rb') as stream:
            try:
                with zipfile.ZipFile(stream) as archive:
                    records = archive.namelist()
            except (zipfile.BadZipFile, OSError) as exc:
                raise WeightsError(
                    f'{path}: not a torch weights file (no readable zip: {exc})'
                ) from None
        if not any(record.endswith('/data.pkl') for record in records):
            raise WeightsError(f'{path}: not a torch weights file (no data.pkl record)')


def _fmt(value: Any) -> str:
    if value is None:
        return 'n/a'
    return f'{value:.1f}' if isinstance(value, float) else str(value)


def main(args: list[str] | None = None) -> None:
    """Console script ``skd_detector``."""
    spin(DetectorNode, args)
