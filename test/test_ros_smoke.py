"""A cloud from create_cloud crosses real DDS: publisher in a subprocess, subscriber here."""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from skd_ros.cloud import points_from_xyz, read_points, xyz  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TOPIC = 'skd_smoke_points'
TIMEOUT_S = 20.0

# Builds the same cloud in both processes (the publisher runs this source too).
CLOUD_SOURCE = """
import numpy as np
def smoke_points(points_from_xyz):
    n = 1000
    i = np.arange(n)
    return points_from_xyz(
        np.stack([i * 0.01, -i * 0.02, np.sin(i)], axis=1),
        intensity=(i % 256).astype(np.float32),
        ring=(i % 64).astype(np.uint16),
        time=1_700_000_000.0 + i * 1e-6,
    )
"""

PUBLISHER = (
    CLOUD_SOURCE
    + """
import sys
import rclpy
from rclpy.executors import ExternalShutdownException
from std_msgs.msg import Header
from sensor_msgs.msg import PointCloud2
from skd_ros.cloud import create_cloud, points_from_xyz

rclpy.init()
node = rclpy.create_node('skd_smoke_publisher')
publisher = node.create_publisher(PointCloud2, sys.argv[1], 10)
msg = create_cloud(Header(frame_id='smoke_lidar'), smoke_points(points_from_xyz))
# Publish repeatedly: the subscriber may be discovered after the first messages went out.
node.create_timer(0.1, lambda: publisher.publish(msg))
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
node.destroy_node()
rclpy.try_shutdown()
"""
)


def smoke_points():
    namespace = {}
    exec(CLOUD_SOURCE, namespace)
    return namespace['smoke_points'](points_from_xyz)


@pytest.fixture
def ros_env(monkeypatch):
    """Isolate this run: its own domain, Fast DDS, discovery on this host only."""
    domain = random.randint(100, 200)  # concurrent test runs on one host must not cross-talk
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')  # the one RMW wheel installed
    # Discovery works here with the default range too (measured); LOCALHOST keeps this test's
    # traffic off the network, so other machines and CI runners on the subnet never see it.
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    return domain


def test_create_cloud_over_dds(ros_env):
    publisher = subprocess.Popen(
        [sys.executable, '-c', PUBLISHER, TOPIC],
        cwd=ROOT,
        env=dict(os.environ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    context = Context()
    rclpy.init(context=context, domain_id=ros_env, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('skd_smoke_subscriber', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    received = []
    node.create_subscription(PointCloud2, TOPIC, received.append, 10)
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while not received and time.monotonic() < deadline and publisher.poll() is None:
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        publisher.send_signal(signal.SIGINT)
        try:
            output, _ = publisher.communicate(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            publisher.kill()
            output, _ = publisher.communicate()
    assert received, f'no PointCloud2 within {TIMEOUT_S} s; publisher said:\n{output}'
    assert publisher.returncode == 0, f'publisher did not shut down cleanly:\n{output}'

    msg = received[0]
    expected = smoke_points()
    assert msg.header.frame_id == 'smoke_lidar'
    assert (msg.height, msg.width, msg.point_step) == (1, 1000, 26)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, 7, 1),
        ('y', 4, 7, 1),
        ('z', 8, 7, 1),
        ('intensity', 12, 7, 1),
        ('ring', 16, 4, 1),
        ('time', 18, 8, 1),
    ]
    points = read_points(msg)
    for name in expected.dtype.names:
        assert np.array_equal(points[name], expected[name]), name
    assert np.array_equal(xyz(msg), np.stack([expected[c] for c in 'xyz'], axis=1))
