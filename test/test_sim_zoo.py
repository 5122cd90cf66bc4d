"""Tests of the simulator's sensor zoo, rigs and scenes beyond streets."""

import numpy as np
import open3d as o3d
import pytest
from conftest import shared_data
from test_sim import _plane_distance

from skd_ros.sim import (
    Label,
    LidarSimulator,
    PairSampler,
    SamplerConfig,
    Sequence,
    SequenceConfig,
    SimConfigError,
    WorldConfig,
    make_world,
    sensor_model,
)
from skd_ros.sim.config import RIG_NAMES, SCENE_STYLES
from skd_ros.sim.lidar import box_entry
from skd_ros.sim.rig import MAX_TILT_DEG, rig_model
from skd_ros.sim.stats import compare, elevation_rings, kitti_scans
from skd_ros.tools import simulate

# name: (beams, lowest and highest elevation in deg) from the datasheets.
SPINNING = {
    'hdl64': (64, -24.9, 2.0),
    'os1-128': (128, -22.5, 22.5),
    'hdl32': (32, -30.67, 10.67),
    'vlp16': (16, -15.0, 15.0),
    'os0-128': (128, -45.0, 45.0),
    'os1-64': (64, -22.5, 22.5),
    'xt32': (32, -16.0, 15.0),
}


def _elevation_deg(xyz: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1)))


@pytest.mark.parametrize('name', sorted(SPINNING))
def test_spinning_sensor_rings_and_vertical_field(name):
    """Indoors (floor, walls, ceiling) every beam returns: all rings, the datasheet's field."""
    beams, low, high = SPINNING[name]
    sensor = sensor_model(name)
    assert sensor.n_beams == beams
    assert min(sensor.elevations_deg) == pytest.approx(low, abs=0.01)
    assert max(sensor.elevations_deg) == pytest.approx(high, abs=0.01)
    config = SequenceConfig(seed=0, n_scans=1, sensor=name, world='indoor', noise=False,
                            azimuth_steps=128)  # fmt: skip
    scan = Sequence(config).frame(0).scan
    assert len(np.unique(scan.points['ring'])) == beams
    elevation = _elevation_deg(scan.xyz)
    assert elevation.min() == pytest.approx(low, abs=0.05)
    assert elevation.max() == pytest.approx(high, abs=0.05)


def test_livox_rosette_stays_in_its_field_and_never_repeats():
    sensor = sensor_model('livox')
    assert sensor.rosette is not None and sensor.n_beams == 6
    elevation, azimuth = sensor.ray_angles(0.0)
    half_h, half_v = (np.radians(f) / 2 for f in sensor.rosette.field_deg)
    assert np.all((azimuth / half_h) ** 2 + (elevation / half_v) ** 2 <= 1.0 + 1e-9)
    assert np.abs(elevation).max() > 0.95 * half_v and np.abs(azimuth).max() > 0.95 * half_h

    def cells(*starts):  # 0.25-degree cells of the field that the scans' rays visit
        angles = [np.stack([v.ravel() for v in sensor.ray_angles(t)], 1) for t in starts]
        return len(np.unique(np.floor(4.0 * np.degrees(np.concatenate(angles))), axis=0))

    assert cells(0.0, 0.1) > 1.1 * cells(0.0)  # the next scan fills in new directions
    config = SequenceConfig(seed=1, n_scans=2, sensor='livox', world='indoor', rig='handheld')
    sequence = Sequence(config)
    scans = [sequence.frame(k).scan for k in range(2)]
    assert all(len(s.points) > 10_000 for s in scans)
    assert set(np.unique(scans[0].points['ring'])) == set(range(6))
    assert np.all(scans[0].xyz[:, 0] > 0.0)  # it looks forward only
    assert scans[0].points['time'].max() < 0.1


@pytest.mark.parametrize('rig', RIG_NAMES)
def test_rig_roll_pitch_bounds_speed_and_smoothness(rig):
    """On the flat indoor floor the sensor's roll and pitch are the rig's own motion."""
    model = rig_model(rig)
    config = SequenceConfig(seed=4, n_scans=300, world='indoor', rig=rig, azimuth_steps=8)
    trajectory = Sequence(config).trajectory
    t = np.arange(0.0, 30.0, 0.05)
    poses = trajectory.pose_at(t)
    roll = np.degrees(np.arctan2(poses[:, 2, 1], poses[:, 2, 2]))
    pitch = np.degrees(-np.arcsin(poses[:, 2, 0]))
    tilt = np.maximum(np.abs(roll), np.abs(pitch))
    assert tilt.max() <= min(MAX_TILT_DEG, max(map(model.max_tilt_deg, ('roll', 'pitch'))))
    assert np.abs(np.diff(roll)).max() / 0.05 < 60.0  # deg/s: smooth, no jumps
    assert np.abs(np.diff(pitch)).max() / 0.05 < 60.0
    speed = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1) / 0.05
    low, high = model.speed_ms or trajectory.world.cruise_speed_ms
    assert speed.max() < high + 0.1
    assert np.median(speed) > 0.6 * low
    height = poses[:, 2, 3]
    expected = model.sensor_height_m(sensor_model('hdl64').mount_height_m)
    assert np.median(height) == pytest.approx(expected, abs=0.05)
    if rig == 'car':
        assert tilt.max() < 1e-9  # the car only follows the (here flat) ground
    else:
        assert tilt.max() > {'handheld': 8.0, 'legged': 1.5}[rig]
        assert speed.max() < 1.6  # walking


def test_body_occludes_the_rays_it_meets():
    boxes = np.array([[1.0, -0.5, -0.5, 2.0, 0.5, 0.5], [-3.0, -1.0, -1.0, -2.0, 1.0, 1.0]])
    dirs = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.4, 0.0]])
    np.testing.assert_allclose(box_entry(dirs / np.linalg.norm(dirs, axis=1)[:, None], boxes),
                               [1.0, 2.0, np.inf, np.hypot(1.0, 0.4)])  # fmt: skip
    sequence = Sequence(SequenceConfig(seed=2, n_scans=1, sensor='vlp16', world='indoor',
                                       rig='handheld', noise=False))  # fmt: skip
    pose = sequence.trajectory.pose_at(0.0)
    bare = LidarSimulator(sequence.world.mesh, sequence.sensor)
    rng = np.random.default_rng(0)
    clear, hidden = (sim.scan(pose, rng).xyz for sim in (bare, sequence.simulator))
    behind = np.abs(np.degrees(np.arctan2(clear[:, 1], -clear[:, 0]))) < 10.0
    assert behind.sum() > 100  # without a body the sensor sees behind itself
    assert np.sum(np.abs(np.degrees(np.arctan2(hidden[:, 1], -hidden[:, 0]))) < 10.0) == 0
    assert len(hidden) < len(clear)


@pytest.mark.parametrize(
    'world, rig, median_m, under_20m, labels',
    [
        ('indoor', 'handheld', (1.0, 12.0), 0.85, {Label.FLOOR, Label.CEILING, Label.WALL}),
        ('construction', 'handheld', (2.0, 15.0), 0.7, {Label.TERRAIN, Label.CLUTTER}),
        ('forest', 'legged', (2.0, 25.0), 0.5, {Label.TERRAIN, Label.TRUNK}),
    ],
)
def test_scene_returns_at_the_expected_ranges(world, rig, median_m, under_20m, labels):
    config = SequenceConfig(seed=5, n_scans=1, sensor='vlp16', world=world, rig=rig,
                            azimuth_steps=720)  # fmt: skip
    scan = Sequence(config).frame(0).scan
    distance = np.linalg.norm(scan.xyz, axis=1)
    assert len(scan.points) > 5000
    assert median_m[0] < np.median(distance) < median_m[1]
    assert np.mean(distance < 20.0) > under_20m
    assert labels <= set(np.unique(scan.labels).tolist())


def test_scenes_are_deterministic_and_distinct():
    make_world.cache_clear()
    meshes = {style: make_world(WorldConfig(style, 3)).mesh for style in SCENE_STYLES}
    make_world.cache_clear()
    again = make_world(WorldConfig('indoor', 3)).mesh
    assert np.array_equal(again.vertices, meshes['indoor'].vertices)
    assert (
        Label.CEILING in meshes['indoor'].labels
        and Label.SCAFFOLD in meshes['construction'].labels
    )
    assert Label.CEILING not in meshes['forest'].labels


@pytest.mark.parametrize(
    'sensor, world, rig',
    [('vlp16', 'construction', 'handheld'), ('os0-128', 'forest', 'legged'),
     ('livox', 'indoor', 'handheld'), ('os1-64', 'indoor', 'car')],
)  # fmt: skip
def test_every_point_lies_on_the_world_at_its_scans_pose(sensor, world, rig):
    """Exact poses: rays from a scan's pose towards its noise-free points hit them (< 0.1 mm).

    The test's rays are float32: one grazing a face can land farther off (0.15 mm at 25 m, one
    of 20,340 os0-128 rays on an AVX2-only CPU), so 0.1 mm holds for 99.9 % and 1 mm for all.
    And `Sequence.poses` are those world poses relative to scan 0's.
    """
    config = SequenceConfig(seed=6, n_scans=2, sensor=sensor, world=world, rig=rig,
                            noise=False, azimuth_steps=256)  # fmt: skip
    sequence = Sequence(config)
    mesh = sequence.world.mesh
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))  # fmt: skip
    world_pose = sequence.trajectory.pose_at(sequence.times)
    for k in range(2):
        xyz = sequence.frame(k).scan.xyz.astype(np.float64)
        distance = np.linalg.norm(xyz, axis=1)
        dirs = (xyz / distance[:, None]) @ world_pose[k, :3, :3].T
        origin = np.broadcast_to(world_pose[k, :3, 3], dirs.shape)
        rays = o3d.core.Tensor(np.concatenate([origin, dirs], 1).astype(np.float32))
        hit = scene.cast_rays(rays)['t_hit'].numpy()
        error = np.abs(hit - distance)
        assert len(xyz) > 1000 and np.quantile(error, 0.999) < 1e-4 and error.max() < 1e-3
        np.testing.assert_allclose(sequence.poses[k], np.linalg.inv(world_pose[0]) @ world_pose[k],
                                   atol=1e-9)  # fmt: skip


def test_icp_at_ground_truth_on_a_handheld_os0_indoors():
    """Point-to-plane ICP started at the true pose stays there (noise and rig motion on)."""
    sequence = Sequence(SequenceConfig(seed=3, n_scans=2, sensor='os0-128', world='indoor',
                                       rig='handheld'))  # fmt: skip
    f0, f1 = sequence.frame(0), sequence.frame(1)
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
    turn = np.degrees(np.arccos(np.clip((np.trace(truth[:3, :3]) - 1) / 2, -1, 1)))
    assert np.linalg.norm(truth[:3, 3]) > 0.05 and turn > 0.05  # it moved and tilted
    assert result.fitness > 0.8
    assert np.linalg.norm(delta[:3, 3]) < 0.02
    assert angle < 0.05  # measured 2.0 mm / 0.029 deg (noise-free 2.1 mm / 0.016 deg)


def test_handheld_pairs_in_a_scene_align_at_the_exact_transform():
    config = SamplerConfig(seed=7, sensor='xt32', world='construction', rig='handheld',
                           n_worlds=1, num_pairs=1, negative_min_m=None, azimuth_steps=720,
                           noise=False)  # fmt: skip
    pair = PairSampler(config).pair(0)
    t = pair.T_target_source
    moved = pair.source @ t[:3, :3].T + t[:3, 3]
    near = np.linalg.norm(pair.source[:, :2], axis=1) < 10.0
    d_true = _plane_distance(moved[near], pair.target)
    d_wrong = _plane_distance(moved[near] + np.float32(0.2), pair.target)
    assert np.median(d_true) < 0.02
    assert np.median(d_wrong) > 5.0 * np.median(d_true)
    tilt = np.degrees(np.arccos(np.clip(t[2, 2], -1.0, 1.0)))
    assert tilt > 0.5  # the two handheld poses are tilted differently


def test_config_and_cli_validate_the_new_options(tmp_path, capsys):
    with pytest.raises(SimConfigError, match='rig.*bicycle'):
        SequenceConfig(rig='bicycle')
    with pytest.raises(SimConfigError, match='world.*moon'):
        SamplerConfig(world='moon')
    out = tmp_path / 'walk'
    args = ['--out', str(out), '--scans', '2', '--azimuth-steps', '64', '--sensor', 'vlp16',
            '--world', 'forest', '--rig', 'legged']  # fmt: skip
    assert simulate.main(args) == 0
    assert len((out / 'poses.txt').read_text().splitlines()) == 2
    assert 'rig: legged' in (out / 'sim.yaml').read_text()
    for option, bad in (('--rig', 'bicycle'), ('--world', 'moon'), ('--sensor', 'vlp17')):
        with pytest.raises(SystemExit):
            simulate.main(['--out', str(tmp_path / 'x'), option, bad])
        err = capsys.readouterr().err
        assert f'argument {option}: invalid choice' in err and bad in err


def test_elevation_rings_on_real_sequences():
    vlp16 = kitti_scans(shared_data('real_sequences/vlp16_indoor'))[0]
    assert elevation_rings(vlp16[:, :3]) == 16
    hdl32 = kitti_scans(shared_data('real_sequences/hdl32_garage'))[0]
    assert elevation_rings(hdl32[:, :3]) == 32


def test_stats_compare_a_simulated_walk_with_the_real_handheld_sequence():
    real = shared_data('real_sequences/hilti_xt32_handheld')
    config = SequenceConfig(seed=1, n_scans=3, sensor='xt32', world='indoor', rig='handheld',
                            azimuth_steps=256)  # fmt: skip
    table, sim, scan = compare(real, config, crop_min_m=3.0)
    cells = [[c.strip() for c in line.strip('|').split('|')] for line in table.splitlines()[2:]]
    rows = {name: values for name, *values in cells}
    assert rows['scans'] == ['3', '30']
    assert rows['rings with returns (elevation peaks)'][0] == '32'
    assert 'step rotation (deg, median / p90)' in rows  # the real folder has poses
    assert np.linalg.norm(sim[:, :3], axis=1).min() >= 3.0
    assert np.linalg.norm(scan[:, :3], axis=1).min() >= 3.0
