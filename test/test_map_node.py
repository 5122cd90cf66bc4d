"""skd_registration's keypoint map over real DDS: build and save one, restart on it, relocalise.

Descriptor clouds of two simulated walks through one world (a handheld VLP-16 on a construction
site) come from the shipped pipeline in this process; the nodes are real processes.
"""

from __future__ import annotations

import signal
from contextlib import ExitStack

import numpy as np
import pytest

from skd_ros.mapping.keyframes import Keyframe, KeypointMap
from skd_ros.mapping.map_file import load_map, save_map
from skd_ros.nodes.messages import descriptors_cloud
from skd_ros.pipeline import Pipeline
from skd_ros.registration import pose_errors
from skd_ros.sim import Sequence, SequenceConfig

START_TIMEOUT_S = 120.0
SCAN_TIMEOUT_S = 60.0
ANSWER_S = 2.0  # a lifecycle or parameter request is answered within this, even while loading
WORLD = dict(sensor='vlp16', world='construction', rig='handheld', world_seed=27101,
             rate_hz=1.0, pose_frame='world')  # fmt: skip


def _ros():
    pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is needed for the node test')
    import ros_helpers

    return ros_helpers


def _walk(seed: int, scans: int) -> list[tuple[tuple, np.ndarray, np.ndarray]]:
    """(descriptor-cloud parts, true world pose) of every scan of a simulated walk."""
    sequence, pipeline = Sequence(SequenceConfig(seed=seed, n_scans=scans, **WORLD)), Pipeline()
    out = []
    for frame in sequence:
        found = pipeline.run(frame.scan.xyz)
        out.append(((found.xyz, found.score, found.descriptor), frame.pose))
    return out


def _feed(ros, tester, publisher, inbox, scans, first_sec: int) -> dict:
    """Publish each scan's descriptor cloud; return stamp -> the skd/map/pose answering it."""
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    answers = {}
    for k, (parts, _) in enumerate(scans):
        stamp = (first_sec + k, 0)
        msg = descriptors_cloud(Header(stamp=Time(sec=stamp[0]), frame_id='lidar'), *parts)

        def answered(_=None, stamp=stamp):
            return next((m for m in inbox if ros.stamp_of(m) == stamp), None)

        if k == 0:  # the first message of a fresh graph may go before discovery: resend
            got = tester.publish_until(lambda msg=msg: publisher.publish(msg), answered,
                                       SCAN_TIMEOUT_S)  # fmt: skip
        else:
            publisher.publish(msg)
            got = tester.spin_until(answered, SCAN_TIMEOUT_S)
        answers[stamp] = got
    return answers


def _matrix(pose) -> np.ndarray:
    from skd_ros.datasets._geometry import matrix_from_pose_msg

    return matrix_from_pose_msg(pose)


def _in_map(saved, first, truth: np.ndarray) -> np.ndarray:
    """Where the map puts a scan with world pose ``truth``: by its nearest keyframe.

    The map's poses come from odometry (drifted a little, and in the first scan's frame), so a
    right fix agrees with the map locally: T_map_kf @ T_kf_scan, with T_kf_scan from the truth.
    """
    scans = [int(k.stamp_ns // 10**9) - 100 for k in saved.keyframes]  # stamps of _feed
    world = np.array([first[i][1] for i in scans])
    nearest = int(np.argmin(np.linalg.norm(world[:, :3, 3] - truth[:3, 3], axis=1)))
    return saved.keyframes[nearest].pose @ np.linalg.inv(world[nearest]) @ truth


def test_a_saved_map_relocalises_a_restarted_node_and_a_bad_one_is_refused(tmp_path):
    ros = _ros()
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import PointCloud2

    map_path = tmp_path / 'walk.mcap'
    tester = ros.RosTester(ros.random_domain(), 'map_tester')
    try:
        publisher = tester.node.create_publisher(PointCloud2, '/skd/descriptors', 10)
        poses = tester.inbox(PoseStamped, '/skd/map/pose')
        mapping = ['-p', 'mapping:=true', '-p', f'map_save_path:={map_path}', '-p',
                   'publish_tf:=false']  # fmt: skip
        with ExitStack() as stack:
            build = stack.enter_context(ros.node_process('skd_registration', mapping, 'map_build'))
            first, second = _walk(seed=21, scans=36), _walk(seed=22, scans=12)  # while it starts
            lifecycle = ros.LifecycleClient(tester, 'skd_registration')
            assert lifecycle.wait_for('active', START_TIMEOUT_S), ros.read_log('map_build')
            built = _feed(ros, tester, publisher, poses, first, 100)
            assert all(built.values()), ros.read_log('map_build')
            assert {m.header.frame_id for m in built.values()} == {'map'}
            assert lifecycle.change('deactivate'), ros.read_log('map_build')  # saves the map
            saved = load_map(map_path)
            assert len(saved) >= 10 and 'map saved to' in ros.read_log('map_build')

            # The node with a broken map (its own name) starts while the builder stops.
            broken = tmp_path / 'broken.mcap'
            broken.write_bytes(map_path.read_bytes()[:200])
            bad_args = ['-p', f'map_file:={broken}', '-r', '__node:=skd_registration_bad']
            bad = stack.enter_context(ros.node_process('skd_registration', bad_args, 'map_bad'))
            build.send_signal(signal.SIGINT)
            build.wait(timeout=30)

            poses.clear()
            use_args = ['-p', f'map_file:={map_path}']
            use = stack.enter_context(ros.node_process('skd_registration', use_args, 'map_use'))
            lifecycle = ros.LifecycleClient(tester, 'skd_registration')
            assert lifecycle.wait_for('active', START_TIMEOUT_S), ros.read_log('map_use')
            fixes = _feed(ros, tester, publisher, poses, second, 300)

            lifecycle = ros.LifecycleClient(tester, 'skd_registration_bad')
            assert lifecycle.wait_for('unconfigured', START_TIMEOUT_S)
            assert tester.spin_until(lambda: 'broken.mcap' in ros.read_log('map_bad'), 30.0)
            assert lifecycle.state() == 'unconfigured'  # still up, answering
            for process in (use, bad):  # both shut down at the same time
                process.send_signal(signal.SIGINT)
            for process in (use, bad):
                process.wait(timeout=30)
        errors = [
            pose_errors(_matrix(fixes[(300 + k, 0)].pose), _in_map(saved, first, truth))
            for k, (_, truth) in enumerate(second)
            if fixes[(300 + k, 0)] is not None
        ]
        good = [e.rte_m < 0.5 and e.rre_deg < 2.0 for e in errors]
        assert len(errors) >= 10 and np.mean(good) >= 0.8, errors
        assert 'localising in' in ros.read_log('map_use')
    finally:
        tester.close()


def _random_map(keyframes: int = 8, k: int = 64) -> KeypointMap:
    """Return a small map of random keypoints along a line: enough to load and localise in."""
    rng = np.random.default_rng(5)
    keypoint_map = KeypointMap()
    for n in range(keyframes):
        pose = np.eye(4)
        pose[0, 3] = 2.0 * n
        descriptor = rng.normal(size=(k, 32))
        keypoint_map.add(Keyframe(10**9 * (n + 1), 'lidar', pose, rng.uniform(-20, 20, (k, 3)),
                                  rng.uniform(size=k), descriptor / np.linalg.norm(
                                      descriptor, axis=1, keepdims=True)))  # fmt: skip
    return keypoint_map


def test_the_node_answers_while_autostart_loads_its_map(tmp_path):
    """The map file is held (leased) while autostart loads it: get_state and parameters answer."""
    ros = _ros()
    map_path = save_map(_random_map(), tmp_path / 'held.mcap')
    tester = ros.RosTester(ros.random_domain(), 'map_load_tester')
    args = ['-p', f'map_file:={map_path}', '-p', 'publish_tf:=false']
    try:
        with (
            ros.FileLease(map_path) as lease,
            ros.node_process('skd_registration', args, 'map_held'),
        ):
            lifecycle = ros.LifecycleClient(tester, 'skd_registration')
            parameters = ros.ParameterClient(tester, 'skd_registration')
            # autostart's load has begun, and waits for the file
            assert tester.spin_until(lease.opened, START_TIMEOUT_S), ros.read_log('map_held')
            assert lifecycle.state() == 'configuring'  # the first answer, after discovery
            assert parameters.get('map_file') == [str(map_path)]
            for _ in range(3):
                assert lifecycle.state(timeout=ANSWER_S) == 'configuring'
            assert parameters.get('map_file', timeout=ANSWER_S) == [str(map_path)]
            (result,) = parameters.set(timeout=ANSWER_S, min_inliers=12)
            assert result.successful, result.reason
            assert 'localising in' not in ros.read_log('map_held')
            lease.release()
            assert lifecycle.wait_for('active', START_TIMEOUT_S), ros.read_log('map_held')
            assert parameters.get('min_inliers') == [12]
        assert 'localising in' in ros.read_log('map_held')
    finally:
        tester.close()


def test_a_map_another_network_described_is_refused_until_the_node_names_it(tmp_path):
    """The map records its describing network; the node checks it against descriptor_weights."""
    ros = _ros()
    from skd_ros.mapping.map_file import descriptor_id

    theirs = tmp_path / 'their_featnet.pt'
    theirs.write_bytes(b'a fine-tune of their own')
    keypoint_map = _random_map()
    keypoint_map.info['descriptor'] = descriptor_id(theirs)
    map_path = save_map(keypoint_map, tmp_path / 'theirs.mcap')
    tester = ros.RosTester(ros.random_domain(), 'map_network_tester')
    shipped = ['-p', f'map_file:={map_path}', '-p', 'publish_tf:=false']
    named = [*shipped, '-p', f'descriptor_weights:={theirs}',
             '-r', '__node:=skd_registration_named']  # fmt: skip
    try:
        with (
            ros.node_process('skd_registration', shipped, 'map_shipped'),
            ros.node_process('skd_registration', named, 'map_named'),
        ):
            refused = ros.LifecycleClient(tester, 'skd_registration')
            accepted = ros.LifecycleClient(tester, 'skd_registration_named')
            assert accepted.wait_for('active', START_TIMEOUT_S), ros.read_log('map_named')
            assert refused.wait_for('unconfigured', START_TIMEOUT_S)
            assert tester.spin_until(
                lambda: 'described by the network' in ros.read_log('map_shipped'), 30.0
            ), ros.read_log('map_shipped')
            assert refused.state() == 'unconfigured'
    finally:
        tester.close()
