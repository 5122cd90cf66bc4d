"""skd_demo: both nodes end to end over DDS on a sequence with ground truth.

Starts ``skd_detector`` and ``skd_registration`` as processes (their console scripts, on a
private ROS domain), publishes each scan of a KITTI-style sequence (e.g. one written by
``skd_simulate``) on ``points``, waits for the keypoints and the odometry of that scan, and
prints per-scan keypoints, latency and pose error against the ground truth, then a summary
table. Writes a top-down picture of the first scan with its keypoints. Scans are sent one at a
time (each after the previous one's odometry), so no scan is dropped and every pose counts.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from skd_ros.cloud import create_cloud, points_from_xyz
from skd_ros.datasets import DatasetError, open_dataset
from skd_ros.datasets._geometry import invert_pose, matrix_from_pose_msg
from skd_ros.nodes.messages import descriptors_from_cloud
from skd_ros.pipeline import PipelineConfig
from skd_ros.registration import pose_errors

START_TIMEOUT_S = 180.0  # torch import and model load on a busy 2-core machine
SCAN_TIMEOUT_S = 120.0


@dataclass
class ScanResult:
    """What the demo measured for one scan."""

    index: int
    keypoints: int
    latency_ms: float  # publish -> keypoints received
    odometry_ms: float  # publish -> odometry received
    rte_m: float
    rre_deg: float


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``skd_demo``."""
    parser = argparse.ArgumentParser(prog='skd_demo', description=__doc__.split('\n\n')[0])
    parser.add_argument('data', help='sequence with poses: KITTI-style folder or bag')
    parser.add_argument('--gt-topic', default=None, help='pose topic of a bag (ground truth)')
    parser.add_argument('--out', default='build/demo', help='folder for the picture')
    parser.add_argument('--scans', type=int, default=None, help='use the first N scans')
    parser.add_argument('--detector', default=PipelineConfig.detector)
    parser.add_argument('--num-keypoints', type=int, default=256)
    parser.add_argument('--num-candidates', type=int, default=PipelineConfig.num_candidates)
    args = parser.parse_args(argv)
    options = {} if args.gt_topic is None else {'pose_topic': args.gt_topic}
    try:
        dataset = open_dataset(args.data, **options)
    except DatasetError as error:
        print(f'skd_demo: {error}', file=sys.stderr)
        return 2
    if dataset.poses is None or not np.isfinite(dataset.poses).all():
        print(f'skd_demo: {args.data} has no ground-truth poses', file=sys.stderr)
        return 2
    count = len(dataset) if args.scans is None else min(args.scans, len(dataset))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    domain = random.SystemRandom().randint(1, 100)
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    node_args = [
        '-p', f'detector:={args.detector}',
        '-p', f'num_keypoints:={args.num_keypoints}',
        '-p', f'num_candidates:={args.num_candidates}',
        '-p', 'qos_reliability:=reliable',
    ]  # fmt: skip
    print(f'skd_demo: {count} scans of {args.data}, ROS_DOMAIN_ID={domain}, logs in {out}')
    with (
        _NodeProcess('skd_detector', node_args, out / 'skd_detector.log'),
        _NodeProcess('skd_registration', [], out / 'skd_registration.log'),
    ):
        results, first = _run(dataset, count)
    _print_summary(results)
    picture = out / 'demo_keypoints.png'
    _plot(first[0], first[1], picture)
    print(f'top-down picture of scan 0 with its keypoints: {picture}')
    return 0


def _run(dataset, count: int) -> tuple[list[ScanResult], tuple[np.ndarray, np.ndarray]]:
    """Publish the scans one by one; collect keypoints and odometry for each."""
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('skd_demo', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    keypoints: dict[tuple[int, int], tuple[float, PointCloud2]] = {}
    odometry: dict[tuple[int, int], tuple[float, Odometry]] = {}
    node.create_subscription(
        PointCloud2, 'skd/descriptors', lambda m: keypoints.setdefault(_stamp(m), (_now(), m)), 10
    )
    node.create_subscription(
        Odometry, 'skd/odometry', lambda m: odometry.setdefault(_stamp(m), (_now(), m)), 10
    )
    publisher = node.create_publisher(PointCloud2, 'points', 10)
    poses = dataset.poses
    world_from_first = invert_pose(poses[0])
    results: list[ScanResult] = []
    first = (np.empty((0, 3)), np.empty((0, 3)))
    try:
        _wait(executor, lambda: publisher.get_subscription_count() > 0, START_TIMEOUT_S, 'nodes')
        _wait(executor, lambda: node.count_publishers('skd/odometry') > 0, START_TIMEOUT_S, 'odom')
        # skd_registration must be subscribed to the descriptors before the first scan (volatile
        # QoS: a late subscriber misses it); we are the other subscriber.
        _wait(
            executor,
            lambda: node.count_subscribers('skd/descriptors') >= 2,
            START_TIMEOUT_S,
            'registration subscription',
        )
        executor.spin_once(timeout_sec=1.0)
        for i in range(count):
            scan = dataset[i]
            stamp = (1_000 + i // 10, (i % 10) * 100_000_000)
            header = Header(frame_id='lidar')
            header.stamp.sec, header.stamp.nanosec = stamp
            intensity = scan.fields.get('intensity', np.zeros(len(scan.points), np.float32))
            msg = create_cloud(header, points_from_xyz(scan.points, intensity=intensity))
            sent = _now()
            publisher.publish(msg)  # reliable, and matched above: delivered once
            _wait(executor, lambda s=stamp: s in keypoints, SCAN_TIMEOUT_S, f'keypoints {i}')
            _wait(executor, lambda s=stamp: s in odometry, SCAN_TIMEOUT_S, f'odometry {i}')
            kp_time, kp_msg = keypoints[stamp]
            odom_time, odom_msg = odometry[stamp]
            truth = world_from_first @ poses[i]
            errors = pose_errors(matrix_from_pose_msg(odom_msg.pose.pose), truth)
            xyz, _, _ = descriptors_from_cloud(kp_msg)
            if i == 0:
                first = (scan.points, xyz)
            result = ScanResult(
                i, len(xyz), kp_time - sent, odom_time - sent, errors.rte_m, errors.rre_deg
            )
            results.append(result)
            print(
                f'scan {i:3d}: {result.keypoints:4d} keypoints, detector {result.latency_ms:7.0f}'
                f' ms, odometry {result.odometry_ms:7.0f} ms, pose error {result.rte_m:6.3f} m'
                f' {result.rre_deg:6.3f} deg',
                flush=True,
            )
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return results, first


def _print_summary(results: list[ScanResult]) -> None:
    """Print the closing table: medians and the final pose error."""
    if not results:
        return
    latency = np.median([r.latency_ms for r in results[1:]] or [results[0].latency_ms])
    odom = np.median([r.odometry_ms for r in results[1:]] or [results[0].odometry_ms])
    rte = np.array([r.rte_m for r in results])
    rre = np.array([r.rre_deg for r in results])
    print(
        '\n| scans | keypoints (median) | detector ms (median) | odometry ms (median) '
        '| final pose error m / deg | max pose error m / deg |'
    )
    print('|---|---|---|---|---|---|')
    print(
        f'| {len(results)} | {int(np.median([r.keypoints for r in results]))} | {latency:.0f} '
        f'| {odom:.0f} | {rte[-1]:.3f} / {rre[-1]:.3f} | {rte.max():.3f} / {rre.max():.3f} |'
    )
    print('(latencies exclude scan 0, which pays for warm-up)')


def _plot(points: np.ndarray, keypoints: np.ndarray, path: Path) -> None:
    """Top-down view of a scan (grey) and its keypoints (red)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    ax.scatter(points[::3, 0], points[::3, 1], s=0.2, c='0.6', linewidths=0)
    ax.scatter(keypoints[:, 0], keypoints[:, 1], s=6, c='tab:red', linewidths=0)
    ax.set_aspect('equal')
    ax.set_xlim(-50, 50)
    ax.set_ylim(-50, 50)
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.set_title(f'scan 0: {len(points)} points, {len(keypoints)} keypoints')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


class _NodeProcess:
    """Run a console script of this environment as a node process; stop it on exit."""

    def __init__(self, executable: str, args: list[str], log: Path) -> None:
        self._command = [str(Path(sys.executable).parent / executable), '--ros-args', *args]
        self._log_path = log

    def __enter__(self) -> subprocess.Popen:
        self._log = open(self._log_path, 'w')  # closed in __exit__
        env = dict(os.environ, PYTHONUNBUFFERED='1')
        self._popen = subprocess.Popen(
            self._command, stdout=self._log, stderr=subprocess.STDOUT, env=env
        )
        return self._popen

    def __exit__(self, *exc: object) -> None:
        if self._popen.poll() is None:
            self._popen.send_signal(signal.SIGINT)
            try:
                self._popen.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self._popen.kill()
                self._popen.wait()
        self._log.close()


def _wait(executor: SingleThreadedExecutor, predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f'skd_demo: no {what} after {timeout:.0f} s (see the node logs)')
        executor.spin_once(timeout_sec=0.05)


def _stamp(msg) -> tuple[int, int]:
    return msg.header.stamp.sec, msg.header.stamp.nanosec


def _now() -> float:
    return time.monotonic() * 1e3


if __name__ == '__main__':
    sys.exit(main())
