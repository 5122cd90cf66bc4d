"""skd_detector over real DDS: the node runs as a process from its console script.

Keypoints and descriptors of simulated (and, when present, KITTI) scans, headers, runtime
parameters, bad inputs, and the lifecycle driven through its services.
"""

from __future__ import annotations

import array
import shutil
import signal
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from ros_helpers import (  # noqa: E402
    FileLease,
    LifecycleClient,
    ParameterClient,
    RosTester,
    node_process,
    random_domain,
    read_log,
    simulated_scans,
    stamp_of,
    weights_path,
)
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from skd_ros.cloud import create_cloud, points_from_xyz, read_points  # noqa: E402
from skd_ros.nodes.messages import descriptor_fields, descriptors_from_cloud  # noqa: E402

K = 128
ROS_BUILTIN = {'use_sim_time', 'start_type_description_service'}  # every rclpy node has them
START_TIMEOUT_S = 120.0  # torch import + model load on a busy 2-core machine
SCAN_TIMEOUT_S = 30.0
ANSWER_S = 2.0  # a lifecycle or parameter request is answered within this, even while loading
COMMON_ARGS = ['-p', f'num_keypoints:={K}', '-p', 'num_candidates:=1024', '-p', 'max_points:=8192']


@pytest.fixture(scope='module')
def tester():
    tester = RosTester(random_domain(), 'detector_tester')
    try:
        yield tester
    finally:
        tester.close()


@pytest.fixture(scope='module')
def weights(tmp_path_factory):
    return weights_path(tmp_path_factory.mktemp('weights'))


@pytest.fixture(scope='module')
def scans():
    return simulated_scans(2)


class Probe:
    """Publishes scans on one topic and collects the detector's outputs and diagnostics."""

    def __init__(self, tester: RosTester, topic: str, node_name: str = 'skd_detector') -> None:
        self.tester = tester
        self.publisher = tester.node.create_publisher(PointCloud2, topic, 10)
        self.keypoints = tester.inbox(PointCloud2, '/skd/keypoints')
        self.descriptors = tester.inbox(PointCloud2, '/skd/descriptors')
        self.diagnostics = tester.inbox(DiagnosticArray, '/diagnostics')
        self.node_name = node_name
        self._sec = 1000

    def publish(self, msg: PointCloud2) -> tuple[int, int]:
        """Publish ``msg`` with a new stamp; return the stamp."""
        self._sec += 1
        msg.header.stamp = Time(sec=self._sec, nanosec=500)
        self.publisher.publish(msg)
        return self._sec, 500

    def output(self, stamp: tuple[int, int]):
        """Return the (keypoints, descriptors) messages with ``stamp`` received so far, or None."""
        kp = [m for m in self.keypoints if stamp_of(m) == stamp]
        de = [m for m in self.descriptors if stamp_of(m) == stamp]
        return (kp[0], de[0]) if kp and de else None

    def wait_output(self, stamp: tuple[int, int], timeout: float = SCAN_TIMEOUT_S):
        """Return the (keypoints, descriptors) messages with ``stamp``, or None."""
        return self.tester.spin_until(lambda: self.output(stamp), timeout)

    def request(self, msg: PointCloud2, timeout: float = SCAN_TIMEOUT_S):
        """Publish ``msg`` (resent with a new stamp until answered); return its outputs or None.

        For the first scan after the graph changed, which DDS may drop before discovery.
        """
        return self.tester.publish_until(lambda: self.publish(msg), self.output, timeout)

    def latest(self) -> tuple[int, dict[str, str]] | None:
        """Return the node's newest diagnostics report: (its stamp in ns, its values), or None."""
        for array_msg in reversed(self.diagnostics):
            for status in array_msg.status:
                if status.name == f'{self.node_name}: keypoints':
                    stamp = array_msg.header.stamp
                    values = {v.key: v.value for v in status.values}
                    return stamp.sec * 10**9 + stamp.nanosec, values
        return None

    def counter(self, name: str) -> int:
        """Return the latest value of a diagnostics counter (-1: no diagnostics yet)."""
        latest = self.latest()
        return -1 if latest is None else int(latest[1][name])

    def wait_counter(self, name: str, at_least: int, timeout: float = SCAN_TIMEOUT_S) -> int:
        self.tester.spin_until(lambda: self.counter(name) >= at_least, timeout)
        return self.counter(name)

    def wait_report_after(self, time_ns: int, timeout: float = SCAN_TIMEOUT_S) -> bool:
        """Spin until a report made after ``time_ns`` came in (reports come at 1 Hz).

        Its counters hold every scan handled before then (the node stamps a report with the
        system clock, which the tests share: ``time.time_ns()``).
        """

        def made_after() -> bool:
            latest = self.latest()
            return latest is not None and latest[0] > time_ns

        return bool(self.tester.spin_until(made_after, timeout))

    def answered(self, stamp: tuple[int, int]) -> bool:
        """Whether any keypoints or descriptors message with ``stamp`` came in."""
        return any(stamp_of(m) == stamp for m in (*self.keypoints, *self.descriptors))


def cloud(points: np.ndarray, frame: str = 'lidar') -> PointCloud2:
    return create_cloud(Header(frame_id=frame), points)


@pytest.fixture(scope='module')
def held_weights(weights, tmp_path_factory) -> Path:
    """Copy the weights for skd_detector_slow: its test leases the copy to hold the load."""
    held = tmp_path_factory.mktemp('held') / 'featnet_held.pt'
    shutil.copyfile(weights, held)
    return held


def _own_names(node: str, topics: str) -> list[str]:
    """Remappings that give a node its own name and topics under ``/<topics>/``."""
    return ['-r', f'__node:={node}', '-r', f'points:=/{topics}/points',
            '-r', f'skd/keypoints:=/{topics}/keypoints',
            '-r', f'skd/descriptors:=/{topics}/descriptors']  # fmt: skip


@pytest.fixture(scope='module')
def processes(tester, weights, held_weights):
    """Start the module's three detector processes at once: their start-ups (imports) overlap.

    Log name -> process: 'detector' (autostarted), 'detector_slow' and 'detector_lc' (both
    autostart:=false, for the tests of their names). Reliable input: best effort loses MB
    clouds that UDP fragments.
    """
    reliable = ['-p', 'qos_reliability:=reliable']
    launches = {
        'detector': [*COMMON_ARGS, *reliable, '-p', f'featnet_weights:={weights}',
                     '-r', 'points:=/det/points'],
        'detector_slow': [*COMMON_ARGS, *reliable, '-p', 'autostart:=false',
                          '-p', f'featnet_weights:={held_weights}',
                          *_own_names('skd_detector_slow', 'slow')],
        'detector_lc': [*COMMON_ARGS, *reliable, '-p', 'autostart:=false',
                        '-p', 'featnet_weights:=/nonexistent/featnet.pt',
                        *_own_names('skd_detector_lc', 'lc')],
    }  # fmt: skip
    with ExitStack() as stack:
        yield {
            name: stack.enter_context(node_process('skd_detector', args, name))
            for name, args in launches.items()
        }


@pytest.fixture(scope='module')
def detector(tester, processes):
    """Wait for the autostarted detector on /det/points (for the big cloud); its probe, process."""
    probe = Probe(tester, '/det/points')
    state = LifecycleClient(tester, 'skd_detector').state
    assert tester.spin_until(lambda: state() == 'active', START_TIMEOUT_S), read_log('detector')
    return probe, processes['detector']


def test_keypoints_and_descriptors_of_a_simulated_scan(detector, scans):
    probe, _ = detector
    points, _ = scans[0]
    output = probe.request(cloud(points, 'velodyne'))
    assert output, read_log('detector')
    keypoints, descriptors = output
    for msg in (keypoints, descriptors):
        assert msg.header.frame_id == 'velodyne'
        assert msg.width == K and msg.height == 1
    assert [f.name for f in keypoints.fields] == ['x', 'y', 'z', 'score']
    assert [f.name for f in descriptors.fields] == ['x', 'y', 'z', 'score', *descriptor_fields(64)]
    assert all(f.datatype == PointField.FLOAT32 and f.count == 1 for f in descriptors.fields)
    xyz, score, descriptor = descriptors_from_cloud(descriptors)
    kp = read_points(keypoints)
    np.testing.assert_array_equal(np.stack([kp['x'], kp['y'], kp['z']], axis=1), xyz)
    np.testing.assert_array_equal(kp['score'], score)
    np.testing.assert_allclose(np.linalg.norm(descriptor, axis=1), 1.0, atol=1e-5)
    # Keypoints are voxel averages (0.2 m) of the input: each lies close to an input point.
    cloud_xyz = np.stack([points['x'], points['y'], points['z']], axis=1)
    gap = np.min(np.linalg.norm(xyz[:, None] - cloud_xyz[None, ::4], axis=2), axis=1)
    assert np.median(gap) < 0.3


def test_kitti_scan(detector):
    from conftest import shared_data

    path = shared_data('kitti00') / '000000.bin'
    raw = np.fromfile(path, np.float32).reshape(-1, 4)
    probe, _ = detector
    output = probe.request(cloud(points_from_xyz(raw[:, :3], intensity=raw[:, 3]), 'velo_link'))
    assert output, read_log('detector')
    xyz, _, descriptor = descriptors_from_cloud(output[1])
    assert output[1].header.frame_id == 'velo_link'
    assert len(xyz) == K and descriptor.shape == (K, 64)
    assert np.all(np.linalg.norm(xyz, axis=1) <= 80.0 + 1e-3)  # max_range default


def test_runtime_parameters(detector, tester, scans):
    probe, _ = detector
    rejected = {
        'num_keypoints': 0,  # outside the declared integer range
        'detector': 'no_such_detector',
        'featnet_weights': '/nonexistent/featnet.pt',
        'max_range': -1.0,
        'describe_radii': [2.0, 2.0],  # a radius twice
        'qos_depth': 3,  # read-only
    }
    for name, value in rejected.items():
        (result,) = tester.set_parameters('skd_detector', **{name: value})
        assert not result.successful, name
        assert result.reason, name
    (result,) = tester.set_parameters('skd_detector', detector='no_such_detector')
    assert 'detector' in result.reason and 'featnet' in result.reason

    (result,) = tester.set_parameters('skd_detector', describe_radii=[2.0, 2.0])
    assert 'describe_radii' in result.reason and 'distinct' in result.reason

    results = tester.set_parameters(
        'skd_detector', num_keypoints=40, frame_id='override', describe_radii=[2.0]
    )
    assert all(r.successful for r in results), results
    try:
        output = probe.request(cloud(scans[1][0]))
        assert output, read_log('detector')
        assert output[0].width == 40 and output[1].width == 40
        assert output[0].header.frame_id == 'override'
        assert descriptors_from_cloud(output[1])[2].shape == (40, 32)  # the 2 m part alone
    finally:
        tester.set_parameters(
            'skd_detector', num_keypoints=K, frame_id='', describe_radii=[2.0, 4.0]
        )


def _bad_clouds() -> dict[str, tuple[PointCloud2, str]]:
    """Name -> (cloud, the counter it must raise)."""
    rng = np.random.default_rng(1)
    good = points_from_xyz(rng.uniform(-20, 20, (5000, 3)))
    no_xyz = np.zeros(100, [('a', np.float32), ('b', np.float32), ('c', np.float32)])
    truncated = cloud(good)
    truncated.data = array.array('B', bytes(truncated.data)[: len(truncated.data) // 2])
    nan = good.copy()
    nan['x'] = np.nan
    partly = good.copy()
    partly['y'][::3] = np.inf
    partly['z'][1::3] = np.nan
    return {
        'no x/y/z': (cloud(no_xyz), 'malformed'),
        'truncated': (truncated, 'malformed'),
        'all NaN': (cloud(nan), 'empty'),
        'empty': (cloud(good[:0]), 'empty'),
        'NaN/inf points': (cloud(partly), 'nonfinite'),
        'fewer points than K': (cloud(good[:30]), 'few_keypoints'),
    }


def test_bad_inputs_are_counted_and_survived(detector, scans):
    probe, process = detector
    for name, (msg, counter) in _bad_clouds().items():
        before = probe.wait_counter(counter, 0)
        probe.publish(msg)
        assert probe.wait_counter(counter, before + 1) == before + 1, (name, read_log('detector'))
        assert process.poll() is None, name
    # A 2-million-point cloud is subsampled to max_input_points and still gives K keypoints.
    rng = np.random.default_rng(2)
    huge = points_from_xyz(rng.uniform(-60, 60, (2_000_000, 3)), intensity=np.ones(2_000_000))
    stamp = probe.publish(cloud(huge))
    output = probe.wait_output(stamp, timeout=90.0)
    assert output, read_log('detector')
    assert output[0].width == K
    assert probe.wait_counter('oversize', 1) >= 1  # diagnostics come at 1 Hz
    # ... and good scans still go through.
    stamp = probe.publish(cloud(scans[0][0]))
    assert probe.wait_output(stamp), read_log('detector')
    log = read_log('detector')
    for text in ('malformed PointCloud2 skipped', 'empty scan', 'NaN/inf', 'subsampled'):
        assert text in log, text


def _rss_mb(pid: int) -> float:
    """Resident memory of a process in MiB, from /proc."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f'no VmRSS for pid {pid}')


def test_backpressure_newest_wins_and_memory_is_bounded(detector, scans, weights, tmp_path):
    """A burst while the worker is provably busy: drops counted, newest processed, bounded.

    The worker is held in a pipeline rebuild (its weights file leased here, so its open waits)
    while the burst arrives: of the scan in its hands and the burst, all but that scan and the
    newest are dropped, whatever the machine's speed. The node answers meanwhile.
    """
    probe, process = detector
    held = tmp_path / 'featnet_held.pt'
    shutil.copyfile(weights, held)
    lifecycle = LifecycleClient(probe.tester, 'skd_detector')
    parameters = ParameterClient(probe.tester, 'skd_detector')
    assert probe.request(cloud(scans[0][0])), read_log('detector')  # warm: the model has run
    warm = time.time_ns()
    assert parameters.get('featnet_weights') == [str(weights)]
    # The executor never waits for a weights file: a set is answered while the file is held.
    with FileLease(held):
        (result,) = parameters.set(timeout=ANSWER_S, featnet_weights=str(held))
    assert result.successful, result.reason
    try:
        _burst_against_a_busy_worker(probe, process, scans, held, lifecycle, parameters, warm)
    finally:
        parameters.set(featnet_weights=str(weights))


def _burst_against_a_busy_worker(probe, process, scans, held, lifecycle, parameters, warm) -> None:
    assert probe.wait_report_after(warm)  # a baseline that holds every scan before the burst
    received = probe.wait_counter('received', 1)
    dropped = probe.wait_counter('dropped', 0)
    rss_before = _rss_mb(process.pid)
    burst = 60  # 3 s of scans at 20 Hz, each ~3 MB: an unbounded queue would hold ~180 MB
    with FileLease(held) as lease:
        first = probe.publish(cloud(scans[1][0]))  # the worker takes it, rebuilds, waits
        assert probe.tester.spin_until(lease.opened, SCAN_TIMEOUT_S), read_log('detector')
        assert lifecycle.state(timeout=ANSWER_S) == 'active'
        assert parameters.get('featnet_weights', timeout=ANSWER_S) == [str(held)]
        stamps = []
        for i in range(burst):
            stamps.append(probe.publish(cloud(scans[i % 2][0])))
            probe.tester.spin_until(lambda: False, 0.05)
        # Every scan that arrives arrives before the let-go: the node's reader has acknowledged
        # all the burst the publisher still holds, and its executor has had a second (and a
        # report) to take them from the reader.
        assert probe.publisher.wait_for_all_acked(Duration(seconds=SCAN_TIMEOUT_S))
        assert probe.wait_report_after(time.time_ns() + 10**9)
        assert probe.output(first) is None, 'the worker was to be busy'
    last = probe.wait_output(stamps[-1], timeout=60.0)
    assert last, read_log('detector')  # the newest scan is always processed
    assert probe.wait_report_after(time.time_ns())  # counters of the whole burst
    new_received = probe.counter('received') - received
    new_drops = probe.counter('dropped') - dropped
    outputs = {stamp_of(m) for m in probe.keypoints} & {first, *stamps}
    assert new_received > burst // 2, new_received  # reliable QoS: most of the burst arrives
    assert outputs == {first, stamps[-1]}, sorted(outputs)
    assert new_drops == new_received - 2, (new_drops, new_received)
    assert _rss_mb(process.pid) - rss_before < 150.0


def test_the_node_answers_while_it_loads_its_weights(tester, processes, held_weights, scans):
    """A configure that waits for its weights file: get_state and parameters still answer.

    A parameter set during the load is applied from the first scan.
    """
    held, name = held_weights, 'skd_detector_slow'
    lifecycle = LifecycleClient(tester, name)
    parameters = ParameterClient(tester, name)
    assert lifecycle.wait_for('unconfigured', START_TIMEOUT_S), read_log('detector_slow')
    assert parameters.get('num_keypoints') == [K]
    probe = Probe(tester, '/slow/points', name)
    probe.keypoints = tester.inbox(PointCloud2, '/slow/keypoints')
    probe.descriptors = tester.inbox(PointCloud2, '/slow/descriptors')
    with FileLease(held) as lease:
        configure = lifecycle.change_async('configure')
        # the load has begun, and waits for the file
        assert tester.spin_until(lease.opened, SCAN_TIMEOUT_S), read_log('detector_slow')
        for _ in range(3):
            assert lifecycle.state(timeout=ANSWER_S) == 'configuring'
        assert parameters.get('featnet_weights', timeout=ANSWER_S) == [str(held)]
        (result,) = parameters.set(timeout=ANSWER_S, num_keypoints=40)
        assert result.successful, result.reason
        assert not configure.done()
    assert tester.spin_until(configure.done, START_TIMEOUT_S), read_log('detector_slow')
    assert configure.result().success, read_log('detector_slow')
    assert lifecycle.state() == 'inactive'
    assert lifecycle.change('activate')
    output = probe.request(cloud(scans[0][0]))
    assert output, read_log('detector_slow')
    assert output[0].width == 40  # the change made while loading
    processes['detector_slow'].send_signal(signal.SIGINT)  # it stops while the next test runs


def test_lifecycle_through_services(tester, processes, weights, scans):
    """autostart:=false; a failed configure; configure, activate, deactivate, cleanup."""
    process = processes['detector_lc']
    lifecycle = LifecycleClient(tester, 'skd_detector_lc')
    assert lifecycle.wait_for('unconfigured', START_TIMEOUT_S), read_log('detector_lc')
    probe = Probe(tester, '/lc/points', 'skd_detector_lc')
    probe.keypoints = tester.inbox(PointCloud2, '/lc/keypoints')
    probe.descriptors = tester.inbox(PointCloud2, '/lc/descriptors')
    assert lifecycle.state() == 'unconfigured'

    assert lifecycle.change('configure') is False  # the weights file does not exist
    assert lifecycle.state() == 'unconfigured'
    assert process.poll() is None
    assert 'configure failed' in read_log('detector_lc')

    (result,) = tester.set_parameters('skd_detector_lc', featnet_weights=str(weights))
    assert result.successful, result.reason
    assert lifecycle.change('configure')
    assert lifecycle.state() == 'inactive'
    unheard = probe.publish(cloud(scans[0][0]))  # inactive: no output
    _activate_and_request(lifecycle, probe, cloud(scans[0][0]), 'detector_lc')
    assert not probe.answered(unheard)

    assert lifecycle.change('deactivate')
    assert lifecycle.state() == 'inactive'
    unheard = probe.publish(cloud(scans[1][0]))  # inactive again: no output
    _activate_and_request(lifecycle, probe, cloud(scans[1][0]), 'detector_lc')
    assert not probe.answered(unheard)
    assert lifecycle.change('deactivate')

    assert lifecycle.change('cleanup')
    assert lifecycle.state() == 'unconfigured'
    assert lifecycle.change('configure')  # configurable again after cleanup

    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=20) == 0
    log = read_log('detector_lc')
    assert 'Traceback' not in log, log


def _activate_and_request(
    lifecycle: LifecycleClient, probe: Probe, msg: PointCloud2, log: str
) -> None:
    """Activate; the node (its log: ``log``) answers ``msg``.

    One worker and one writer per output topic: an output of a scan sent before (while
    inactive) would have come in before this answer.
    """
    assert lifecycle.change('activate')
    assert lifecycle.state() == 'active'
    assert probe.tester.spin_until(lambda: probe.publisher.get_subscription_count(), 30.0)
    assert probe.request(msg), read_log(log)


def test_config_file_matches_the_declared_defaults(tester):
    import yaml

    from skd_ros.nodes.detector_node import DetectorNode

    path = Path(__file__).resolve().parents[1] / 'config' / 'detector.yaml'
    values = yaml.safe_load(path.read_text())['skd_detector']['ros__parameters']
    node = DetectorNode('yaml_check', context=tester.context)
    try:
        parameters = node.get_parameters_by_prefix('')
        declared = {n: p.value for n, p in parameters.items() if n not in ROS_BUILTIN}
    finally:
        node.destroy_node()
    assert values == declared
