"""BagWriter -> RosbagDataset round trips in mcap, sqlite3 and ROS1, and the readers' errors."""

import numpy as np
import pytest

from skd_ros.cloud import points_from_xyz
from skd_ros.datasets import BagWriter, DatasetError, RosbagDataset, open_dataset
from skd_ros.datasets._geometry import pose_from_xyz_quat

STORAGES = {'mcap': 'bag_mcap', 'sqlite3': 'bag_sqlite', 'ros1': 'scans.bag'}
T0 = 1_700_000_000_123_456_789  # seconds and nanoseconds both non-trivial
PERIOD = 100_000_000
CLOUD = 'sensor_msgs/msg/PointCloud2'


def make_points(k: int, n: int = 200) -> np.ndarray:
    rng = np.random.default_rng(k)
    return points_from_xyz(
        rng.normal(size=(n, 3)).astype(np.float32),
        intensity=rng.random(n).astype(np.float32),
        ring=(np.arange(n) % 64).astype(np.uint16),
        time=np.linspace(0.0, 0.1, n),
    )


def make_pose(k: int) -> np.ndarray:
    angle = 0.2 * k
    return pose_from_xyz_quat([k, 0.5 * k, 0.1], [0, 0, np.sin(angle / 2), np.cos(angle / 2)])


def write_bag(path, storage, n=3, pose_kind='odometry', pose_offset_ns=0):
    with BagWriter(path, storage) as bag:
        for k in range(n):
            stamp = T0 + k * PERIOD
            bag.write_cloud('/lidar/points', stamp, 'os_sensor', make_points(k))
            pose = make_pose(k)
            bag.write_pose('/gt', stamp + pose_offset_ns, 'map', 'os_sensor', pose, pose_kind)
    return path


def assert_scan_is(scan, k, pose=True):
    expected = make_points(k)
    assert scan.stamp_ns == T0 + k * PERIOD
    assert scan.frame_id == 'os_sensor'
    assert scan.points.dtype == np.float32 and scan.points.shape == (200, 3)
    np.testing.assert_array_equal(scan.points[:, 0], expected['x'])
    np.testing.assert_array_equal(scan.points[:, 2], expected['z'])
    assert set(scan.fields) == {'intensity', 'ring', 'time'}
    for name in scan.fields:
        assert scan.fields[name].dtype == expected[name].dtype
        np.testing.assert_array_equal(scan.fields[name], expected[name])
    if pose:
        np.testing.assert_allclose(scan.pose, make_pose(k), atol=1e-12)
    else:
        assert scan.pose is None


@pytest.fixture(params=list(STORAGES))
def storage(request):
    return request.param


def test_round_trip_clouds_and_poses(tmp_path, storage):
    path = write_bag(tmp_path / STORAGES[storage], storage)
    with open_dataset(path, pose_topic='/gt') as ds:
        assert isinstance(ds, RosbagDataset)
        assert len(ds) == 3 and ds.topic == '/lidar/points'
        for k, scan in enumerate(ds):
            assert_scan_is(scan, k)
        assert_scan_is(ds[1], 1)
        assert_scan_is(ds[-1], 2)
        np.testing.assert_allclose(ds.poses, np.stack([make_pose(k) for k in range(3)]))
        with pytest.raises(IndexError):
            ds[3]


def test_pose_kinds_round_trip(tmp_path, storage):
    for kind in ('pose', 'transform'):
        path = write_bag(tmp_path / f'{kind}_{STORAGES[storage]}', storage, n=2, pose_kind=kind)
        with open_dataset(path, pose_topic='/gt') as ds:
            assert_scan_is(ds[1], 1)


def test_without_pose_topic_scans_have_no_pose(tmp_path):
    path = write_bag(tmp_path / 'bag', 'mcap')
    with open_dataset(path) as ds:
        assert ds.poses is None
        assert_scan_is(ds[0], 0, pose=False)


def test_poses_match_within_tolerance_only(tmp_path):
    path = write_bag(tmp_path / 'bag', 'sqlite3', pose_offset_ns=5_000_000)  # 5 ms late
    with open_dataset(path, pose_topic='/gt') as ds:  # default tolerance 10 ms
        np.testing.assert_allclose(ds[2].pose, make_pose(2), atol=1e-12)
    with open_dataset(path, pose_topic='/gt', pose_tolerance_s=0.004) as ds:
        assert ds[2].pose is None
        assert np.isnan(ds.poses).all()


def test_stamps_come_from_headers_not_record_times(tmp_path):
    with BagWriter(tmp_path / 'bag', 'mcap') as bag:
        for k, header_ns in enumerate([T0 + 2 * PERIOD, T0, T0 + PERIOD]):
            msg = make_cloud_msg(bag, header_ns, f'frame{k}')
            bag.write('/points', CLOUD, T0 + 10 * k, msg)  # records in order, 10 ns apart
    with open_dataset(tmp_path / 'bag') as ds:
        assert [s.stamp_ns for s in ds] == [T0 + 2 * PERIOD, T0, T0 + PERIOD]
        assert [ds[k].frame_id for k in range(3)] == ['frame0', 'frame1', 'frame2']


def make_cloud_msg(bag, stamp_ns, frame_id, points=None):
    from skd_ros.cloud import create_cloud

    types = bag.typestore.types
    return create_cloud(
        bag.header(stamp_ns, frame_id),
        make_points(0) if points is None else points,
        msg_type=types[CLOUD],
        field_type=types['sensor_msgs/msg/PointField'],
    )


def test_equal_record_times_are_indexed_apart(tmp_path):
    with BagWriter(tmp_path / 'b.bag', 'ros1') as bag:
        for k in range(3):
            bag.write('/points', CLOUD, T0, make_cloud_msg(bag, T0 + k, 'lidar'))
    with open_dataset(tmp_path / 'b.bag') as ds:
        assert [ds[k].stamp_ns for k in range(3)] == [T0, T0 + 1, T0 + 2]


def test_nonfinite_points_are_dropped_with_their_fields(tmp_path):
    points = make_points(0, n=5)
    points['y'][1] = np.nan
    points['z'][3] = np.inf
    with BagWriter(tmp_path / 'bag', 'mcap') as bag:
        bag.write_cloud('/points', T0, 'lidar', points)
    with open_dataset(tmp_path / 'bag') as ds:
        scan = ds[0]
        np.testing.assert_array_equal(scan.fields['ring'], points['ring'][[0, 2, 4]])
        np.testing.assert_array_equal(scan.points[:, 0], points['x'][[0, 2, 4]])
    with open_dataset(tmp_path / 'bag', skip_nonfinite=False) as ds:
        assert len(ds[0].points) == 5


def test_bare_storage_files_open(tmp_path):
    for storage, suffix in (('mcap', '.mcap'), ('sqlite3', '.db3')):
        folder = write_bag(tmp_path / storage, storage, n=2)
        (file,) = folder.glob(f'*{suffix}')
        with open_dataset(file) as ds:
            assert len(ds) == 2
            assert_scan_is(ds[1], 1, pose=False)


def test_mcap_is_readable_by_mcap_ros2(tmp_path):
    reader = pytest.importorskip('mcap_ros2.reader')
    folder = write_bag(tmp_path / 'bag', 'mcap')
    (file,) = folder.glob('*.mcap')
    clouds = list(reader.read_ros2_messages(str(file), topics=['/lidar/points']))
    assert len(clouds) == 3
    for k, item in enumerate(clouds):
        msg = item.ros_msg
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == T0 + k * PERIOD
        assert msg.header.frame_id == 'os_sensor'
        assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'intensity', 'ring', 'time']
        assert msg.width == 200 and msg.height == 1
        assert bytes(msg.data) == make_points(k).tobytes()  # packed little-endian, no padding
    (odometry,) = list(reader.read_ros2_messages(str(file), topics=['/gt']))[1:2]
    position = odometry.ros_msg.pose.pose.position
    assert (position.x, position.y, position.z) == (1.0, 0.5, 0.1)
    assert odometry.ros_msg.child_frame_id == 'os_sensor'


# --- errors ------------------------------------------------------------------------------------


def test_two_cloud_topics_need_a_topic(tmp_path, storage):
    path = tmp_path / STORAGES[storage]
    with BagWriter(path, storage) as bag:
        bag.write_cloud('/front', T0, 'front', make_points(0))
        bag.write_cloud('/rear', T0, 'rear', make_points(1))
    with pytest.raises(DatasetError, match=r"several PointCloud2 topics \['/front', '/rear'\]"):
        open_dataset(path)
    with open_dataset(path, topic='/rear') as ds:
        assert len(ds) == 1 and ds[0].frame_id == 'rear'
    with pytest.raises(DatasetError, match=r'no PointCloud2 topic /top; topics: /front \(sensor'):
        open_dataset(path, topic='/top')


def test_pose_topic_errors(tmp_path):
    path = write_bag(tmp_path / 'bag', 'mcap', n=1)
    with pytest.raises(DatasetError, match='no pose topic /odom; topics: /gt'):
        open_dataset(path, pose_topic='/odom')
    with pytest.raises(DatasetError, match='pose topic /lidar/points is'):
        open_dataset(path, pose_topic='/lidar/points')


def test_bag_without_clouds_lists_its_topics(tmp_path):
    with BagWriter(tmp_path / 'bag', 'sqlite3') as bag:
        bag.write_pose('/gt', T0, 'map', 'base', np.eye(4))
    with pytest.raises(DatasetError, match=r'no PointCloud2 topic; topics: /gt \(nav_msgs'):
        open_dataset(tmp_path / 'bag')


def test_empty_bag_is_an_error(tmp_path, storage):
    path = tmp_path / STORAGES[storage]
    with BagWriter(path, storage):
        pass
    with pytest.raises(DatasetError, match='empty bag'):
        open_dataset(path)


def test_missing_and_garbage_bags_are_errors(tmp_path):
    with pytest.raises(DatasetError, match='gone.mcap: does not exist'):
        open_dataset(tmp_path / 'gone.mcap')
    for name in ('junk.mcap', 'junk.db3', 'junk.bag'):
        (tmp_path / name).write_bytes(b'\x00garbage, not a bag' * 50)
        with pytest.raises(DatasetError, match=f'{name}: not a readable bag'):
            open_dataset(tmp_path / name)
    (tmp_path / 'broken').mkdir()
    (tmp_path / 'broken' / 'metadata.yaml').write_text('rosbag2_bagfile_information: [1, 2')
    with pytest.raises(DatasetError, match='broken: not a readable bag'):
        open_dataset(tmp_path / 'broken')


# --- writer ------------------------------------------------------------------------------------


def test_writer_refuses_to_overwrite_unless_asked(tmp_path, storage):
    path = write_bag(tmp_path / STORAGES[storage], storage, n=1)
    with pytest.raises(FileExistsError, match='pass overwrite=True'):
        with BagWriter(path, storage) as bag:
            bag.write_cloud('/points', T0, 'lidar', make_points(0))
    with open_dataset(path) as ds:  # the old bag is intact
        assert len(ds) == 1
    with BagWriter(path, storage, overwrite=True) as bag:
        for k in range(2):
            bag.write_cloud('/other', T0 + k, 'lidar', make_points(0))
    with open_dataset(path) as ds:
        assert ds.topic == '/other' and len(ds) == 2


def test_overwrite_never_deletes_a_folder_that_is_not_a_bag(tmp_path):
    (tmp_path / 'data').mkdir()
    (tmp_path / 'data' / 'thesis.tex').write_text('precious')
    with pytest.raises(FileExistsError, match='does not look like a bag'):
        with BagWriter(tmp_path / 'data', 'mcap', overwrite=True):
            pass
    assert (tmp_path / 'data' / 'thesis.tex').read_text() == 'precious'


def test_writer_argument_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown storage 'zip'"):
        BagWriter(tmp_path / 'b', 'zip')
    with pytest.raises(ValueError, match="storage='ros1' and a .bag name"):
        BagWriter(tmp_path / 'b.bag', 'mcap')
    with pytest.raises(ValueError, match="storage='ros1' and a .bag name"):
        BagWriter(tmp_path / 'b', 'ros1')
    writer = BagWriter(tmp_path / 'b', 'mcap')
    with pytest.raises(RuntimeError, match='not open'):
        writer.write_cloud('/points', T0, 'lidar', make_points(0))
    with BagWriter(tmp_path / 'c', 'mcap') as bag:
        with pytest.raises(ValueError, match='negative stamp'):
            bag.write_cloud('/points', -1, 'lidar', make_points(0))
        with pytest.raises(ValueError, match="unknown pose kind 'twist'"):
            bag.write_pose('/gt', T0, 'map', 'lidar', np.eye(4), kind='twist')
        with pytest.raises(ValueError, match='finite 4x4'):
            bag.write_pose('/gt', T0, 'map', 'lidar', np.eye(3))
        bag.write_cloud('/points', T0, 'lidar', make_points(0))
        with pytest.raises(ValueError, match='carries sensor_msgs/msg/PointCloud2'):
            bag.write_pose('/points', T0, 'map', 'lidar', np.eye(4))
