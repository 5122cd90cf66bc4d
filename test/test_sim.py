"""Tests of the LiDAR simulator: worlds, scans, exact poses, outputs, pairs, CLI, statistics."""

import hashlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from conftest import shared_data

from skd_ros.datasets import open_dataset, read_pairs
from skd_ros.sim import (
    Label,
    PairSampler,
    SamplerConfig,
    Sequence,
    SequenceConfig,
    SimConfigError,
    WorldConfig,
    make_trajectory,
    make_world,
    sensor_model,
    write_bag,
    write_kitti,
)
from skd_ros.sim.stats import ground_mask, kitti_scans, ring_count
from skd_ros.sim.trajectory import _route
from skd_ros.tools import simulate

FAST = dict(n_scans=3, azimuth_steps=360)  # coarse sensor for tests that need no full scan


@pytest.fixture(scope='module')
def hdl64_sequence() -> Sequence:
    return Sequence(SequenceConfig(seed=3, n_scans=2))


def _tree_hashes(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob('*'))
        if p.is_file()
    }


def _plane_distance(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Distance of each point to the local plane at its nearest reference point."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reference.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(10))
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(reference.astype(np.float32)))
    nns.knn_index()
    index, _ = nns.knn_search(o3d.core.Tensor(points.astype(np.float32)), 1)
    nearest = index.numpy().ravel()
    offset = points - reference[nearest]
    return np.abs((offset * np.asarray(pc.normals)[nearest]).sum(1))


def test_sensor_presets_and_validation():
    hdl = sensor_model('hdl64')
    assert hdl.n_beams == 64 and hdl.n_azimuth == 2083 and hdl.max_range_m == 120.0
    assert max(hdl.elevations_deg) == pytest.approx(2.0)
    assert min(hdl.elevations_deg) == pytest.approx(-24.9)
    assert sensor_model('os1-128').n_beams == 128 and sensor_model('hdl32').n_beams == 32
    with pytest.raises(SimConfigError, match='sensor.*velodyne'):
        sensor_model('velodyne')
    with pytest.raises(SimConfigError, match='world'):
        WorldConfig('moon')
    with pytest.raises(SimConfigError, match='n_scans'):
        SequenceConfig(n_scans=0)
    with pytest.raises(SimConfigError, match='negative_min_m'):
        SamplerConfig(positive_max_m=10.0, negative_min_m=5.0)


def test_world_is_deterministic_and_has_every_kind_of_object():
    a = make_world(WorldConfig('urban', 7))
    make_world.cache_clear()
    b = make_world(WorldConfig('urban', 7))
    assert a is not b
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.mesh.triangles, b.mesh.triangles)
    present = set(np.unique(a.mesh.labels).tolist())
    assert present == {int(label) for label in Label if label <= Label.TRUNK}  # street labels
    other = make_world(WorldConfig('urban', 8))
    assert not np.array_equal(a.road_x, other.road_x)


def test_full_hdl64_scan_looks_like_kitti(hdl64_sequence):
    scan = hdl64_sequence.frame(0).scan
    p = scan.points
    assert p.dtype.names == ('x', 'y', 'z', 'intensity', 'ring', 'time')
    assert 100_000 <= len(p) <= 133_312
    assert len(np.unique(p['ring'])) == 64
    assert ring_count(scan.xyz) == 64  # ring-major, KITTI order
    assert p['time'].min() >= 0.0 and p['time'].max() < 0.1
    assert 0.0 <= p['intensity'].min() and p['intensity'].max() <= 1.0
    # The ground under the sensor is 1.73 m below it (slopes are gentle).
    road = np.isin(scan.labels, [Label.ROAD]) & (np.linalg.norm(scan.xyz[:, :2], axis=1) < 6)
    assert np.median(p['z'][road]) == pytest.approx(-1.73, abs=0.05)


def test_icp_between_consecutive_scans_stays_at_ground_truth(hdl64_sequence):
    """Point-to-plane ICP started at the true pose moves < 2 cm / 0.05 deg (real noise on)."""
    f0, f1 = hdl64_sequence.frame(0), hdl64_sequence.frame(1)
    truth = np.linalg.inv(f1.pose) @ f0.pose

    def cloud(xyz):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
        pc = pc.voxel_down_sample(0.1)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.5, max_nn=20))
        return pc

    reg = o3d.pipelines.registration
    result = reg.registration_icp(
        cloud(f0.scan.xyz), cloud(f1.scan.xyz), 0.5, truth,
        reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=50),
    )  # fmt: skip
    delta = np.linalg.inv(truth) @ result.transformation
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    assert np.linalg.norm(truth[:3, 3]) > 0.3  # the vehicle moved
    assert result.fitness > 0.8
    assert np.linalg.norm(delta[:3, 3]) < 0.02
    assert angle < 0.05


def test_trajectory_is_drivable_and_revisits():
    world = make_world(WorldConfig('urban', 5))
    traj = make_trajectory(world, np.random.default_rng(1), 120.0, 1.73)
    t = np.arange(0.0, 120.0, 0.1)
    poses = traj.pose_at(t)
    xyz = poses[:, :3, 3]
    speed = np.linalg.norm(np.diff(xyz, axis=0), axis=1) / 0.1
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    assert 1.0 < speed.min() and speed.max() < 12.5
    assert np.abs(np.diff(yaw) / 0.1).max() < 0.6  # rad/s
    distance = np.linalg.norm(xyz[:, None] - xyz[None], axis=-1)
    far_in_time = np.abs(np.arange(len(t))[:, None] - np.arange(len(t))[None]) > 300
    assert np.any((distance < 5.0) & far_in_time)  # the opening loop comes back


def test_laps_revisit_the_first_block_and_a_shared_world_shares_its_frame():
    base = SequenceConfig(
        seed=1,
        n_scans=200,
        world='indoor',
        rig='legged',
        rate_hz=1.0,
        world_seed=7,
        laps=3,
        pose_frame='world',
        **{'azimuth_steps': 360},
    )
    one = Sequence(base)
    nodes = _route(one.world, np.random.default_rng(0), min_length=1.0, laps=3)
    assert nodes[:5] == nodes[4:9] == nodes[8:13] and nodes[0] == nodes[4]  # 3 laps of a block
    two = Sequence(replace(base, seed=2))
    assert np.array_equal(one.world.mesh.vertices, two.world.mesh.vertices)  # one world
    assert not np.allclose(one.poses[:5], two.poses[:5])  # another route
    first = Sequence(replace(base, pose_frame='first'))
    np.testing.assert_allclose(first.poses, np.linalg.inv(one.poses[0]) @ one.poses, atol=1e-9)
    assert not np.array_equal(Sequence(replace(base, world_seed=None)).world.mesh.vertices,
                              one.world.mesh.vertices)  # fmt: skip
    with pytest.raises(SimConfigError, match='pose_frame'):
        replace(base, pose_frame='odom')


def test_kitti_output_is_deterministic_and_reads_back(tmp_path):
    config = SequenceConfig(seed=11, **FAST)
    for name in ('a', 'b'):
        write_kitti(Sequence(config), tmp_path / name, config)
    assert _tree_hashes(tmp_path / 'a') == _tree_hashes(tmp_path / 'b')
    other = replace(config, seed=12)
    write_kitti(Sequence(other), tmp_path / 'c', other)
    assert _tree_hashes(tmp_path / 'a') != _tree_hashes(tmp_path / 'c')
    sequence = Sequence(config)
    with open_dataset(tmp_path / 'a') as data:
        assert len(data) == 3
        np.testing.assert_allclose(data.poses, sequence.poses, atol=1e-8)
        scan = data[2]
        expected = sequence.frame(2).scan
        np.testing.assert_array_equal(scan.points, expected.xyz)
        np.testing.assert_array_equal(scan.fields['intensity'], expected.points['intensity'])
    assert 'SENSOR' in (tmp_path / 'a' / 'README.md').read_text()
    assert not (tmp_path / 'a' / 'calib.txt').exists()


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_output_carries_clouds_and_ground_truth(tmp_path, storage):
    config = SequenceConfig(seed=4, **FAST)
    sequence = Sequence(config)
    write_bag(sequence, tmp_path / 'bag', storage)
    with open_dataset(tmp_path / 'bag', topic='/points', pose_topic='/ground_truth/odom') as data:
        scans = list(data)
        assert len(scans) == 3
        frame = sequence.frame(1)
        np.testing.assert_array_equal(scans[1].points, frame.scan.xyz)
        np.testing.assert_array_equal(scans[1].fields['ring'], frame.scan.points['ring'])
        np.testing.assert_array_equal(scans[1].fields['time'], frame.scan.points['time'])
        np.testing.assert_allclose(data.poses, sequence.poses, atol=1e-9)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_payloads_are_deterministic(tmp_path, storage):
    from rosbags.rosbag2 import Reader

    config = SequenceConfig(seed=4, n_scans=2, azimuth_steps=128)
    for name in ('a', 'b'):
        write_bag(Sequence(config), tmp_path / name, storage)
    payloads = []
    for name in ('a', 'b'):
        with Reader(tmp_path / name) as reader:
            payloads.append([(c.topic, t, raw) for c, t, raw in reader.messages()])
    assert len(payloads[0]) == 4 and payloads[0] == payloads[1]


def test_motion_distortion_moves_late_columns_only():
    """Each column is cast from the pose at its own firing time, as the config says.

    The first column is the undistorted scan's; the last quarter lies on the world's surfaces
    from its firing poses, and off them by about the sensor's motion from the stamp pose.
    """
    config = SequenceConfig(seed=2, n_scans=1, azimuth_steps=720, noise=False)
    still = Sequence(config).frame(0).scan.points
    sequence = Sequence(replace(config, motion_distortion=True))
    moving = sequence.frame(0).scan.points
    first = moving[moving['time'] == 0]
    assert len(first) > 0 and np.array_equal(first, still[still['time'] == 0])

    period = 1.0 / sequence.sensor.rate_hz
    late = moving[moving['time'] > 0.75 * period]
    fired = sequence.trajectory.pose_at(late['time'].astype(np.float64))  # scan 0 is at t=0
    stamp = np.broadcast_to(sequence.trajectory.pose_at(0.0), fired.shape)
    origin = sequence.trajectory.pose_at(np.array([0.0, 0.75 * period, period]))[:, :3, 3]
    motion_late, motion_end = np.linalg.norm(origin[1:] - origin[0], axis=1)
    assert motion_late > 0.5  # the drive moves the sensor enough to see
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(sequence.world.mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(sequence.world.mesh.triangles.astype(np.uint32)),
    )

    def off_mesh(poses: np.ndarray) -> np.ndarray:
        xyz = np.stack([late['x'], late['y'], late['z']], axis=1).astype(np.float64)
        world = np.einsum('nij,nj->ni', poses[:, :3, :3], xyz) + poses[:, :3, 3]
        return scene.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()

    assert off_mesh(fired).max() < 1e-2
    moved = np.percentile(off_mesh(stamp), 99)
    assert 0.5 * motion_late < moved < 1.5 * motion_end


def test_pair_sampler_distances_transforms_and_determinism():
    config = SamplerConfig(
        seed=5, n_worlds=2, positive_max_m=5.0, negative_min_m=50.0, num_pairs=3,
        azimuth_steps=512, noise=False,
    )  # fmt: skip
    sampler = PairSampler(config)
    pairs = list(sampler)
    assert len(pairs) == len(sampler) == 3
    for pair in pairs:
        t = pair.T_target_source
        assert 0.0 <= pair.distance_m <= 5.0
        assert np.linalg.norm(t[:3, 3]) == pytest.approx(pair.distance_m, abs=1e-9)
        assert pair.source.dtype == np.float32 and pair.source.shape[1] == 3
        moved = pair.source @ t[:3, :3].T + t[:3, 3]
        near = np.linalg.norm(pair.source[:, :2], axis=1) < 20.0  # well inside the overlap
        d_true = _plane_distance(moved[near], pair.target)
        wrong = moved + np.array([0.2, 0.2, 0.2], dtype=np.float32)
        d_wrong = _plane_distance(wrong[near], pair.target)
        assert np.median(d_true) < 0.02
        assert np.median(d_wrong) > 5.0 * np.median(d_true)
        assert pair.negative is not None and len(pair.negative) > 1000
        assert pair.negative_distance_m > 50.0
    again = PairSampler(config).pair(1)
    np.testing.assert_array_equal(again.source, pairs[1].source)
    np.testing.assert_array_equal(again.T_target_source, pairs[1].T_target_source)


def test_pair_sampler_negatives_are_far_and_max_points_applies():
    sampler = PairSampler(
        SamplerConfig(seed=6, n_worlds=1, azimuth_steps=256, max_points=2000, num_pairs=2)
    )
    world = sampler._world(0)[0]
    for index in range(2):
        pair = sampler.pair(index)
        assert len(pair.source) == len(pair.target) == len(pair.negative) == 2000
        assert pair.world_seed == world.config.seed
    with pytest.raises(TypeError, match='endless'):
        len(PairSampler(SamplerConfig()))


def test_cli_writes_kitti_and_refuses_non_empty_output(tmp_path, capsys):
    out = tmp_path / 'seq'
    args = ['--out', str(out), '--scans', '2', '--azimuth-steps', '64', '--seed', '1']
    assert simulate.main(args) == 0
    assert sorted(p.name for p in (out / 'velodyne').iterdir()) == ['000000.bin', '000001.bin']
    assert len((out / 'poses.txt').read_text().splitlines()) == 2
    assert simulate.main(args) == 2
    assert 'not empty' in capsys.readouterr().err
    assert simulate.main([*args, '--overwrite', '--scans', '1']) == 0
    assert sorted(p.name for p in (out / 'velodyne').iterdir()) == ['000000.bin']
    assert simulate.main([*args, '--scans', '0', '--out', str(tmp_path / 'x')]) == 2
    assert 'n_scans' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        simulate.main(['--out', str(tmp_path / 'y'), '--sensor', 'lidar9000'])
    assert 'invalid choice' in capsys.readouterr().err


def test_cli_pair_set_reads_back_with_its_exact_transforms(tmp_path, capsys):
    out = tmp_path / 'wide'
    args = ['--out', str(out), '--pairs', '2', '--pair-distance', '6:9', '--seed', '3',
            '--azimuth-steps', '256', '--no-noise']  # fmt: skip
    assert simulate.main(args) == 0
    pairs = read_pairs(out / 'pairs.txt')
    assert [(p.i, p.j) for p in pairs] == [(0, 1), (2, 3)]
    sampler = PairSampler(
        SamplerConfig(
            seed=3,
            positive_min_m=6.0,
            positive_max_m=9.0,
            negative_min_m=None,
            num_pairs=2,
            noise=False,
            azimuth_steps=256,
        )  # fmt: skip
    )
    with open_dataset(out) as dataset:
        scans = [np.asarray(scan.points)[:, :3] for scan in dataset]
    assert len(scans) == 4
    for pair, written in zip(sampler, pairs, strict=True):
        assert 6.0 <= np.linalg.norm(written.T_i_j[:3, 3]) <= 9.0
        np.testing.assert_array_equal(written.T_i_j, pair.T_target_source)
        np.testing.assert_array_equal(scans[written.i], pair.target)
        np.testing.assert_array_equal(scans[written.j], pair.source)
    assert simulate.main(args) == 2  # refuses to overwrite
    assert simulate.main([*args, '--overwrite', '--pair-distance', '9:6']) == 2
    assert 'positive_max_m' in capsys.readouterr().err


def test_cli_bag_and_non_bag_folder_protection(tmp_path, capsys):
    bag = tmp_path / 'bag'
    args = ['--out', str(bag), '--scans', '1', '--azimuth-steps', '64', '--format', 'mcap']
    assert simulate.main(args) == 0
    assert (bag / 'metadata.yaml').exists()
    assert simulate.main([*args, '--overwrite']) == 0
    keep = tmp_path / 'mine'
    keep.mkdir()
    (keep / 'notes.txt').write_text('precious')
    args = ['--out', str(keep), '--scans', '1', '--format', 'sqlite3', '--overwrite']
    assert simulate.main(args) == 2
    assert 'not a rosbag2 folder' in capsys.readouterr().err
    assert (keep / 'notes.txt').read_text() == 'precious'


def test_stats_estimators_on_kitti_and_simulation(hdl64_sequence):
    real = kitti_scans(shared_data('kitti00'))
    assert len(real) == 6
    assert ring_count(real[0][:, :3]) == 64
    assert 0.3 < ground_mask(real[0][:, :3]).mean() < 0.9
    scan = hdl64_sequence.frame(0).scan
    truth = np.isin(scan.labels, [Label.ROAD, Label.SIDEWALK, Label.TERRAIN]).mean()
    assert ground_mask(scan.xyz).mean() == pytest.approx(truth, abs=0.05)


def test_every_style_names_registered_block_kinds_and_finisher():
    from skd_ros.sim.world import _STYLES, BLOCK_KINDS, SCENE_FINISHERS

    for name, style in _STYLES.items():
        assert set(style.block_kinds) <= set(BLOCK_KINDS), name
        assert style.scene in SCENE_FINISHERS, name
