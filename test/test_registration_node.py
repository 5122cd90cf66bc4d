"""skd_registration: the odometry chain on its own, then detector + registration over real DDS.

The ROS test runs skd_detector and two skd_registration processes (RANSAC only, and RANSAC + ICP
on the raw clouds) on a simulated drive with exact poses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from skd_ros.cloud import create_cloud, points_from_xyz
from skd_ros.nodes.messages import descriptors_cloud, descriptors_from_cloud
from skd_ros.nodes.odometry import OdometryChain, OdometryConfig, OdometryConfigError
from skd_ros.pipeline import PipelineConfig
from skd_ros.registration import pose_errors

rng = np.random.default_rng(0)
WORLD = rng.uniform(-30, 30, (300, 3))
DESCRIPTORS = rng.normal(size=(300, 32))
DESCRIPTORS /= np.linalg.norm(DESCRIPTORS, axis=1, keepdims=True)


def motion(yaw: float, x: float, y: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    transform = np.eye(4)
    transform[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    transform[:3, 3] = [x, y, 0.0]
    return transform


def observe(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the world keypoints seen from ``pose`` (sensor frame) and their descriptors."""
    local = (np.linalg.inv(pose) @ np.c_[WORLD, np.ones(len(WORLD))].T).T[:, :3]
    return local.astype(np.float32), DESCRIPTORS


def garbage(width: int = 32) -> tuple[np.ndarray, np.ndarray]:
    noise = np.random.default_rng(7)
    descriptor = noise.normal(size=(300, width))
    return noise.uniform(-30, 30, (300, 3)), descriptor / np.linalg.norm(descriptor, axis=1)[
        :, None
    ]


POSES = [motion(0.03 * k, 1.0 * k, 0.1 * k) for k in range(6)]


def test_chain_recovers_exact_motion():
    chain = OdometryChain(OdometryConfig())
    for pose in POSES:
        step = chain.step(*observe(pose))
        assert step.ok
        np.testing.assert_allclose(step.pose, pose, atol=1e-5)


def test_descriptors_of_another_width_re_anchor_the_chain_at_once():
    """A detector that starts describing otherwise (describe_radii) does not stall the chain."""
    chain = OdometryChain(OdometryConfig())
    for pose in POSES[:3]:
        assert chain.step(*observe(pose)).ok
    xyz, descriptor = observe(POSES[3])
    wider = np.tile(descriptor, 2) / np.sqrt(2)  # the same scan, 64-D
    step = chain.step(xyz, wider)
    assert not step.ok and 'changed from 32-D to 64-D' in step.status
    assert 're-anchored at this scan' in step.status
    following = chain.step(*[observe(POSES[4])[0], wider])
    assert following.ok, following.status


def test_inliers_on_one_source_point_count_once():
    """A dense cluster of reference keypoints matched to one scan point is one inlier."""
    xyz, descriptor = observe(np.eye(4))
    scan_xyz, scan_descriptor = xyz[:8], descriptor[:8]
    # the reference: the same 8 points, and 20 more keypoints within 0.3 m of the first one,
    # whose descriptors are nearest to its descriptor
    cluster = xyz[0] + rng.uniform(-0.15, 0.15, (20, 3)).astype(np.float32)
    near = descriptor[0] + 0.05 * rng.normal(size=(20, descriptor.shape[1]))
    near /= np.linalg.norm(near, axis=1, keepdims=True)
    reference = np.r_[xyz[:8], cluster], np.r_[descriptor[:8], near]
    chain = OdometryChain(OdometryConfig(min_inliers=12, mutual=False))  # mutual: one match each
    assert chain.step(*reference).ok  # the first scan anchors the chain
    step = chain.step(scan_xyz, scan_descriptor)
    assert step.result.num_inliers == 28 and step.result.distinct_inliers == 8
    assert not step.ok and '8 distinct inliers < min_inliers 12' in step.status
    product = OdometryChain(OdometryConfig(min_inliers=12))  # the default: mutual matches
    assert product.step(*reference).ok
    assert product.step(scan_xyz, scan_descriptor).result.num_inliers == 8  # one per scan point


def test_a_pose_that_moves_few_keypoints_onto_keypoints_is_refused():
    """30 inliers, yet only 10 % of the scan's keypoints land on reference keypoints."""
    reference = observe(np.eye(4))
    xyz, descriptor = observe(POSES[1])
    unseen = np.random.default_rng(3).uniform(-30, 30, (270, 3)).astype(np.float32) + 80.0
    scan = np.r_[xyz[:30], unseen], np.r_[descriptor[:30], garbage()[1][:270]]
    strict = OdometryChain(OdometryConfig())
    strict.step(*reference)
    step = strict.step(*scan)
    assert step.result.distinct_inliers >= 30
    assert not step.ok and 'keypoint overlap 0.100 < min_keypoint_overlap 0.2' in step.status
    loose = OdometryChain(OdometryConfig(min_keypoint_overlap=0.05))
    loose.step(*reference)
    assert loose.step(*scan).ok


@pytest.mark.parametrize('policy', ['hold', 'constant_velocity'])
def test_failed_scan_gets_a_prediction_and_never_becomes_the_reference(policy):
    chain = OdometryChain(OdometryConfig(on_failure=policy))
    steps = [chain.step(*observe(pose)) for pose in POSES[:3]]
    failed = chain.step(*garbage())
    assert not failed.ok and 'min_inliers' in failed.status
    expected = steps[-1].pose if policy == 'hold' else steps[-1].pose @ steps[-1].relative
    np.testing.assert_allclose(failed.pose, expected, atol=1e-9)
    # The next good scan registers against the last good reference: exact again.
    step = chain.step(*observe(POSES[3]))
    assert step.ok
    np.testing.assert_allclose(step.pose, POSES[3], atol=1e-5)


def test_reanchor_after_max_failures():
    chain = OdometryChain(OdometryConfig(on_failure='hold', max_failures=2))
    chain.step(*observe(POSES[0]))
    chain.step(*observe(POSES[1]))
    assert 're-anchored' not in chain.step(*garbage()).status
    assert 're-anchored' in chain.step(*garbage()).status
    # The garbage scan is the reference now: a real scan cannot register against it.
    assert not chain.step(*observe(POSES[2])).ok


def test_keyframe_mode_keeps_the_reference_until_it_moved_enough():
    chain = OdometryChain(OdometryConfig(match_to='keyframe', keyframe_distance=2.5))
    for pose in POSES:
        step = chain.step(*observe(pose))
        assert step.ok
        np.testing.assert_allclose(step.pose, pose, atol=1e-5)
    # Keyframes at scans 0 and 3 (3 m from 0): scan 5 was registered to scan 3.
    np.testing.assert_allclose(chain._reference.pose, POSES[3], atol=1e-5)


@pytest.mark.parametrize(
    ('field', 'value'),
    [
        ('min_inliers', 2),
        ('on_failure', 'guess'),
        ('match_to', 'first'),
        ('max_failures', 0),
        ('min_keypoint_overlap', 1.5),
    ],  # fmt: skip
)
def test_config_errors_name_the_field(field, value):
    with pytest.raises(OdometryConfigError, match=field):
        OdometryChain(OdometryConfig(**{field: value}))


def test_descriptor_layouts_round_trip():
    from std_msgs.msg import Header

    xyz, descriptor = observe(POSES[1])
    score = np.arange(len(xyz), dtype=np.float32)
    scalar_fields = descriptors_cloud(Header(frame_id='f'), xyz, score, descriptor)
    one_field = create_cloud(Header(), points_from_xyz(xyz, score=score, descriptor=descriptor))
    for msg in (scalar_fields, one_field):
        got_xyz, got_score, got_descriptor = descriptors_from_cloud(msg)
        np.testing.assert_array_equal(got_xyz, xyz)
        np.testing.assert_array_equal(got_score, score)
        np.testing.assert_allclose(got_descriptor, descriptor, atol=1e-7)


# ---------------------------------------------------------------------------- over ROS
K = 128
ROS_BUILTIN = {'use_sim_time', 'start_type_description_service'}  # every rclpy node has them
SCANS = 7  # 0..5 follow the drive; a garbage cloud then scan 6 test the failure policy
SCAN_TIMEOUT_S = 60.0
START_TIMEOUT_S = 120.0  # torch import + model load on a busy 2-core machine


def _ros():
    pytest.importorskip('rclpy')
    import ros_helpers

    return ros_helpers


def _matrix(pose) -> np.ndarray:
    x, y, z, w = pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w
    rotation = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return transform


@pytest.mark.parametrize('angle', [0.0, 0.5, np.pi / 2, np.pi - 1e-9, np.pi])
def test_quaternion_round_trip(angle):
    pytest.importorskip('rclpy')
    from skd_ros.nodes.registration_node import _pose

    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    transform = np.eye(4)
    transform[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    transform[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(_matrix(_pose(transform)), transform, atol=1e-9)


@pytest.fixture(scope='module')
def graph(tmp_path_factory):
    """Detector + two registration nodes on a random domain, and the test node."""
    ros = _ros()
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import PointCloud2

    tester = ros.RosTester(ros.random_domain(), 'registration_tester')
    weights = ros.weights_path(tmp_path_factory.mktemp('weights'))
    detector_args = [
        '-p', f'num_keypoints:={K}', '-p', 'num_candidates:=1024', '-p', 'max_points:=8192',
        '-p', f'featnet_weights:={weights}', '-p', 'qos_reliability:=reliable',
        '-r', 'points:=/reg/points',
    ]  # fmt: skip
    icp_args = [
        '-r', '__node:=skd_registration_icp', '-p', 'icp_refine:=true',
        '-r', 'points:=/reg/points', '-p', 'points_qos_reliability:=reliable',
        '-r', 'skd/odometry:=/icp/odometry', '-r', 'skd/pose:=/icp/pose',
        '-r', 'skd/relative_pose:=/icp/relative_pose',
    ]  # fmt: skip
    try:
        with (
            ros.node_process('skd_detector', detector_args, 'reg_detector'),
            ros.node_process('skd_registration', [], 'registration') as registration,
            ros.node_process('skd_registration', icp_args, 'registration_icp'),
        ):
            for name in ('skd_detector', 'skd_registration', 'skd_registration_icp'):
                assert ros.LifecycleClient(tester, name).wait_for('active', START_TIMEOUT_S), name
            yield {
                'ros': ros,
                'tester': tester,
                'process': registration,
                'points': tester.node.create_publisher(PointCloud2, '/reg/points', 10),
                'descriptors': tester.node.create_publisher(PointCloud2, '/skd/descriptors', 10),
                'odometry': tester.inbox(Odometry, '/skd/odometry'),
                'icp': tester.inbox(Odometry, '/icp/odometry'),
                'pose': tester.inbox(_pose_type(), '/skd/pose'),
                'relative': tester.inbox(_pose_type(), '/skd/relative_pose'),
                'diagnostics': tester.inbox(_diagnostics_type(), '/diagnostics'),
            }
    finally:
        tester.close()


def _pose_type():
    from geometry_msgs.msg import PoseStamped

    return PoseStamped


def _diagnostics_type():
    from diagnostic_msgs.msg import DiagnosticArray

    return DiagnosticArray


INBOXES = ('odometry', 'icp', 'pose', 'relative')


def _found(graph, stamp, inboxes=INBOXES):
    """Return the first message with ``stamp`` in each inbox, or None while one is missing."""
    got = [[m for m in graph[name] if graph['ros'].stamp_of(m) == stamp] for name in inboxes]
    return [g[0] for g in got] if all(got) else None


def _wait(graph, stamp, inboxes=INBOXES):
    """Return the message with ``stamp`` from each inbox, or fail with the node logs."""
    ros, tester = graph['ros'], graph['tester']
    messages = tester.spin_until(lambda: _found(graph, stamp, inboxes), SCAN_TIMEOUT_S)
    assert messages, ros.read_log('registration') + ros.read_log('reg_detector')
    return messages


def _registration_status(graph, stamp, node='skd_registration'):
    for array_msg in graph['diagnostics']:
        for status in array_msg.status:
            if (
                status.name == f'{node}: registration'
                and graph['ros'].stamp_of(array_msg) == stamp
            ):
                return status
    return None


def test_odometry_follows_the_simulated_drive(graph):
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    ros, tester = graph['ros'], graph['tester']
    scans = ros.simulated_scans(SCANS)
    poses = []
    for k, (points, truth) in enumerate(scans[:6]):
        header = Header(stamp=Time(sec=50 + k, nanosec=1000), frame_id='lidar')
        msg = create_cloud(header, points)
        if k == 0:  # the first scan of a fresh graph may be dropped before DDS discovery
            tester.publish_until(
                lambda msg=msg: graph['points'].publish(msg), lambda _: _found(graph, (50, 1000)),
                SCAN_TIMEOUT_S,
            )  # fmt: skip
        else:
            graph['points'].publish(msg)
        odometry, icp, pose, relative = _wait(graph, (50 + k, 1000))
        assert odometry.header.frame_id == 'odom' and odometry.child_frame_id == 'lidar'
        assert pose.header.frame_id == 'odom'
        np.testing.assert_allclose(_matrix(pose.pose), _matrix(odometry.pose.pose), atol=1e-9)
        poses.append((_matrix(odometry.pose.pose), _matrix(icp.pose.pose), truth))
        if k == 0:
            np.testing.assert_allclose(poses[0][0], np.eye(4), atol=1e-9)
            continue
        # Every RANSAC step succeeds by the protocol's criterion (RTE <= 2 m, RRE <= 5 deg) ...
        step_truth = np.linalg.inv(poses[-2][2]) @ truth
        errors = pose_errors(_matrix(relative.pose), step_truth)
        assert errors.rte_m <= 2.0 and errors.rre_deg <= 5.0, (k, errors)
        np.testing.assert_allclose(
            _matrix(relative.pose), np.linalg.inv(poses[-2][0]) @ poses[-1][0], atol=1e-6
        )
        status = tester.spin_until(lambda k=k: _registration_status(graph, (50 + k, 1000)), 10.0)
        assert status is not None and status.level == status.OK, status
        keys = {v.key for v in status.values}
        assert {'inliers', 'inlier_ratio', 'iterations', 'ransac_time_ms'} <= keys
    ransac, refined, truth = poses[-1]
    travelled = np.linalg.norm(truth[:3, 3])
    print(f'after 5 scans ({travelled:.2f} m): RANSAC {pose_errors(ransac, truth)}')
    print(f'after 5 scans ({travelled:.2f} m): RANSAC + ICP {pose_errors(refined, truth)}')
    # ... the RANSAC-only chain stays within half the distance travelled (a frozen pose fails),
    assert pose_errors(ransac, truth).rte_m < 0.5 * travelled
    # ... and with ICP on the raw clouds, 5 scans later it is within 0.25 m and 0.5 deg
    # (measured: 0.06 m, 0.14 deg).
    errors = pose_errors(refined, truth)
    assert errors.rte_m < 0.25 and errors.rre_deg < 0.5, errors
    assert '/tf disabled' in ros.read_log('registration')

    # A cloud that cannot register: warned, predicted by constant velocity, chain intact.
    xyz, descriptor = garbage(width=32 * len(PipelineConfig().describe_radii))  # the detector's
    header = Header(stamp=Time(sec=80, nanosec=0), frame_id='lidar')
    graph['descriptors'].publish(
        descriptors_cloud(header, xyz, np.zeros(len(xyz), np.float32), descriptor)
    )
    odometry, relative = _wait(graph, (80, 0), ('odometry', 'relative'))
    previous_relative = np.linalg.inv(poses[-2][0]) @ poses[-1][0]
    np.testing.assert_allclose(_matrix(relative.pose), previous_relative, atol=1e-6)
    status = tester.spin_until(lambda: _registration_status(graph, (80, 0)), 10.0)
    assert status.level == status.WARN and 'failed' in status.message
    header = Header(stamp=Time(sec=81, nanosec=0), frame_id='lidar')
    graph['points'].publish(create_cloud(header, scans[6][0]))
    (odometry,) = _wait(graph, (81, 0), ('odometry',))
    step = np.linalg.inv(poses[-1][0]) @ _matrix(odometry.pose.pose)  # from scan 5, not 80
    errors = pose_errors(step, np.linalg.inv(scans[5][1]) @ scans[6][1])
    assert errors.rte_m <= 2.0 and errors.rre_deg <= 5.0, errors
    status = tester.spin_until(lambda: _registration_status(graph, (81, 0)), 10.0)
    assert status.level == status.OK, status
    assert graph['process'].poll() is None
    assert 'registration failed' in ros.read_log('registration')


def test_runtime_parameters_are_validated(graph):
    tester = graph['tester']
    (result,) = tester.set_parameters('skd_registration', on_failure='guess')
    assert not result.successful and 'on_failure' in result.reason
    (result,) = tester.set_parameters('skd_registration', inlier_threshold=-1.0)
    assert not result.successful and 'inlier_threshold' in result.reason
    (result,) = tester.set_parameters('skd_registration', solver='magic')
    assert not result.successful and "solver='magic': must be one of" in result.reason
    (result,) = tester.set_parameters('skd_registration', icp_refine=True)  # read-only
    assert not result.successful
    results = tester.set_parameters('skd_registration', on_failure='hold', min_inliers=12)
    assert all(r.successful for r in results), results


def test_config_file_matches_the_declared_defaults(graph):
    import yaml

    from skd_ros.nodes.registration_node import RegistrationNode

    path = Path(__file__).resolve().parents[1] / 'config' / 'registration.yaml'
    values = yaml.safe_load(path.read_text())['skd_registration']['ros__parameters']
    node = RegistrationNode('yaml_check', context=graph['tester'].context)
    try:
        parameters = node.get_parameters_by_prefix('')
        declared = {n: p.value for n, p in parameters.items() if n not in ROS_BUILTIN}
    finally:
        node.destroy_node()
    assert values == declared
