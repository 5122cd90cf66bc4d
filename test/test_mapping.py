"""The keypoint map: map files, place recognition, loop closure and relocalisation on real runs.

The drives are simulated (a handheld VLP-16 on a construction site, a sensor never trained on),
two routes through one world in the world's frame; the pipeline is the shipped default.
"""

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from skd_ros.datasets import BagWriter
from skd_ros.mapping.keyframes import Keyframe, KeypointMap, MapError
from skd_ros.mapping.localise import Localiser
from skd_ros.mapping.map_file import descriptor_id, load_map, save_map
from skd_ros.mapping.mapper import Mapper, MapperConfig
from skd_ros.mapping.place import PlaceConfig, PlaceIndex, global_descriptor
from skd_ros.nn.featnet import DEFAULT_WEIGHTS, FeatNet
from skd_ros.nodes.odometry import OdometryChain, OdometryConfig
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.registration import pose_errors
from skd_ros.sim import Sequence, SequenceConfig
from skd_ros.trajectory_errors import ate

WORLD = dict(sensor='vlp16', world='construction', rig='handheld', world_seed=27101,
             rate_hz=1.0, pose_frame='world')  # fmt: skip


def _random_map(count: int = 4, seed: int = 0) -> KeypointMap:
    rng = np.random.default_rng(seed)
    keypoint_map = KeypointMap('map', info={'detector': 'skd_fast', 'num_keypoints': '64'})
    for i in range(count):
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(size=3)
        keypoint_map.add(Keyframe(10**9 * i + 7, 'lidar', pose, rng.normal(size=(64, 3)),
                                  rng.random(64), rng.normal(size=(64, 32))))  # fmt: skip
    return keypoint_map


def _run(config: SequenceConfig) -> dict:
    """Return the pipeline's keypoints of every scan of a drive, and its poses."""
    sequence, pipeline = Sequence(config), Pipeline()
    found = [pipeline.run(frame.scan.xyz) for frame in sequence]
    return {
        'xyz': [f.xyz for f in found],
        'score': [f.score for f in found],
        'descriptor': [f.descriptor for f in found],
        'poses': sequence.poses,
    }


@pytest.fixture(scope='module')
def loop_drive() -> dict:
    return _run(SequenceConfig(seed=11, n_scans=130, laps=2, **WORLD))


@pytest.fixture(scope='module')
def second_pass() -> dict:
    return _run(SequenceConfig(seed=12, n_scans=40, laps=1, **WORLD))


def test_map_file_round_trips_and_rosbags_reads_it(tmp_path):
    saved = _random_map()
    path = save_map(saved, tmp_path / 'map.mcap')
    loaded = load_map(path)
    assert loaded.map_frame == 'map' and loaded.info == saved.info and len(loaded) == 4
    np.testing.assert_allclose(loaded.poses(), saved.poses(), atol=1e-12)
    for a, b in zip(loaded.keyframes, saved.keyframes, strict=True):
        assert (a.stamp_ns, a.frame_id) == (b.stamp_ns, b.frame_id)
        np.testing.assert_array_equal(a.descriptor, b.descriptor)
        np.testing.assert_array_equal(a.xyz, b.xyz)
    with AnyReader([path]) as reader:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    assert topics == {
        '/skd_map/keyframes': ('sensor_msgs/msg/PointCloud2', 4),
        '/skd_map/poses': ('geometry_msgs/msg/PoseStamped', 4),
    }
    assert not list(tmp_path.glob('.*tmp'))  # written atomically


def test_corrupt_truncated_and_foreign_files_are_refused(tmp_path):
    path = save_map(_random_map(), tmp_path / 'map.mcap')
    data = path.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(MapError, match='cut.mcap'):
        load_map(cut)
    flipped = bytearray(data)
    flipped[len(data) // 3 : len(data) // 3 + 64] = bytes(64)
    (tmp_path / 'flipped.mcap').write_bytes(bytes(flipped))
    with pytest.raises(MapError, match='flipped.mcap'):
        load_map(tmp_path / 'flipped.mcap')
    (tmp_path / 'text.mcap').write_text('not a map')
    with pytest.raises(MapError, match='unreadable map file'):
        load_map(tmp_path / 'text.mcap')
    with BagWriter(tmp_path / 'bag', storage='mcap') as bag:  # a valid mcap, but a bag
        bag.write_cloud('/points', 5, 'lidar', np.zeros(4, [('x', 'f4'), ('y', 'f4'),
                                                             ('z', 'f4')]))  # fmt: skip
    foreign = next((tmp_path / 'bag').glob('*.mcap'))
    with pytest.raises(MapError, match='not an skd_ros map'):
        load_map(foreign)
    with pytest.raises(MapError, match='no such map file'):
        load_map(tmp_path / 'absent.mcap')
    with pytest.raises(MapError, match='.mcap'):
        save_map(_random_map(), tmp_path / 'map.bag')


def test_keyframes_refuse_what_does_not_fit():
    keypoint_map = _random_map(1)
    with pytest.raises(MapError, match='do not agree'):
        Keyframe(0, 'lidar', np.eye(4), np.zeros((5, 3)), np.zeros(5), np.zeros((4, 32)))
    with pytest.raises(MapError, match='finite'):
        Keyframe(0, 'lidar', np.full((4, 4), np.nan), np.zeros((5, 3)), np.zeros(5),
                 np.zeros((5, 32)))  # fmt: skip
    with pytest.raises(MapError, match='16-D descriptors in a map of 32-D'):
        keypoint_map.add(Keyframe(0, 'l', np.eye(4), np.zeros((5, 3)), np.zeros(5),
                                  np.zeros((5, 16))))  # fmt: skip


def test_global_descriptor_turns_with_nothing_and_the_index_ranks_by_it():
    rng = np.random.default_rng(3)
    xyz, descriptor = rng.normal(scale=10, size=(200, 3)), rng.normal(size=(200, 32))
    yaw = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    config = PlaceConfig()
    a = global_descriptor(xyz, descriptor, config)
    np.testing.assert_allclose(global_descriptor(xyz @ yaw.T, descriptor, config), a, atol=1e-6)
    index = PlaceIndex(config)
    assert index.query(a, 3) == []
    others = [global_descriptor(xyz, rng.normal(size=(200, 32)), config) for _ in range(20)]
    for vector in others[:10] + [a] + others[10:]:
        index.add(vector)
    assert index.query(a, 1)[0][0] == 10
    allowed = np.ones(21, bool)
    allowed[10] = False
    assert 10 not in [i for i, _ in index.query(a, 5, allowed)]


def test_loops_are_closed_right_and_shrink_the_drift(loop_drive):
    chain = OdometryChain(OdometryConfig())
    odometry = np.array([chain.step(x, d).pose
                         for x, d in zip(loop_drive['xyz'], loop_drive['descriptor'],
                                         strict=True)])  # fmt: skip
    truth = np.linalg.inv(loop_drive['poses'][0]) @ loop_drive['poses']
    mapper = Mapper(MapperConfig())
    keyframe_scans, latest = [], []
    for i, pose in enumerate(odometry):
        update = mapper.add(i, 'lidar', pose, loop_drive['xyz'][i], loop_drive['score'][i],
                            loop_drive['descriptor'][i])  # fmt: skip
        if update.keyframe is not None:
            keyframe_scans.append(i)
        latest.append(len(mapper.map) - 1)
    assert len(mapper.loops) >= 3
    for loop in mapper.loops:
        source, target = truth[keyframe_scans[loop.source]], truth[keyframe_scans[loop.target]]
        error = pose_errors(loop.transform, np.linalg.inv(target) @ source)
        assert error.rte_m < 1.0 and error.rre_deg < 5.0, (loop.source, loop.target, error)
    optimised, raw = mapper.map.poses(), mapper.odometry
    corrected = np.array(
        [optimised[k] @ np.linalg.inv(raw[k]) @ odometry[i] for i, k in enumerate(latest)]
    )
    assert ate(corrected, truth) < 0.7 * ate(odometry, truth)
    off = Mapper(MapperConfig(loop_closure=False))
    for i, pose in enumerate(odometry):
        off.add(i, 'lidar', pose, loop_drive['xyz'][i], loop_drive['score'][i],
                loop_drive['descriptor'][i])  # fmt: skip
    assert not off.loops and np.array_equal(off.map.poses(), off.odometry)


def test_a_second_pass_localises_in_the_first_ones_map_and_recovers_from_a_kidnap(
    loop_drive, second_pass, tmp_path
):
    mapper = Mapper(MapperConfig(loop_closure=False))
    for i, pose in enumerate(loop_drive['poses']):
        mapper.add(i, 'lidar', pose, loop_drive['xyz'][i], loop_drive['score'][i],
                   loop_drive['descriptor'][i])  # fmt: skip
    localiser = Localiser(load_map(save_map(mapper.map, tmp_path / 'first.mcap')))
    order = list(range(20)) + list(range(30, 40))  # scan 20: carried 10 scans on, unseen
    good = []
    for j in order:
        fix = localiser.localise(second_pass['xyz'][j], second_pass['descriptor'][j])
        error = None if fix.pose is None else pose_errors(fix.pose, second_pass['poses'][j])
        good.append(error is not None and error.rte_m <= 0.3 and error.rre_deg <= 1.0)
    assert good[0] and np.mean(good) >= 0.9
    assert all(good[21:25])  # found again within one scan of the kidnap
    described_otherwise = np.tile(second_pass['descriptor'][0], 2)  # twice the map's width
    width = localiser.map.descriptor_dim
    with pytest.raises(MapError, match=f'descriptors are {2 * width}-D, the map.s {width}-D'):
        localiser.localise(second_pass['xyz'][0], described_otherwise)
    with pytest.raises(MapError, match='empty map'):
        Localiser(KeypointMap())


def test_skd_map_builds_prints_and_localises_a_recording(tmp_path, capsys):
    import json

    from skd_ros.tools import map as skd_map
    from skd_ros.tools import simulate

    drive = tmp_path / 'drive'
    assert simulate.main(['--out', str(drive), '--scans', '14', '--seed', '11', '--laps', '1',
                          '--sensor', 'vlp16', '--world', 'construction', '--rig', 'handheld',
                          '--world-seed', '27101', '--rate-hz', '1', '--pose-frame', 'world',
                          ]) == 0  # fmt: skip
    assert skd_map.main(['build', str(drive), '--out', str(tmp_path / 'drive.bag'),
                         '--no-progress']) == 2  # fmt: skip
    assert 'a map file is .mcap' in capsys.readouterr().err
    map_path = tmp_path / 'maps' / 'drive.mcap'  # its folder is made
    assert skd_map.main(['build', str(drive), '--use-poses', '--out', str(map_path),
                         '--no-progress']) == 0  # fmt: skip
    assert skd_map.main(['info', str(map_path)]) == 0
    printed = capsys.readouterr().out
    assert 'keyframes:' in printed and 'MB per 100 keyframes' in printed
    assert 'describe_samples: 128' in printed
    assert skd_map.main(['localise', str(map_path), str(drive), '--out', str(tmp_path / 'x'),
                         '--describe-samples', '64', '--no-progress']) == 2  # fmt: skip
    assert 'described with 128 samples' in capsys.readouterr().err
    assert 'describe_radii: 2 4' in printed
    assert skd_map.main(['localise', str(map_path), str(drive), '--out', str(tmp_path / 'x'),
                         '--describe-radii', '2', '--no-progress']) == 2  # fmt: skip
    assert 'described with balls of radii 2 4 m' in capsys.readouterr().err
    shipped = descriptor_id(Pipeline(PipelineConfig()).descriptor_weights)
    assert f'descriptor:   {shipped}' in printed
    other = tmp_path / 'other.pt'  # another descriptor network
    FeatNet.load(DEFAULT_WEIGHTS).save(other, note='another file')
    assert skd_map.main(['localise', str(map_path), str(drive), '--out', str(tmp_path / 'x'),
                         '--descriptor-weights', str(other), '--no-progress']) == 2  # fmt: skip
    assert 'described by the network' in capsys.readouterr().err
    out = tmp_path / 'localised'
    assert skd_map.main(['localise', str(map_path), str(drive), '--out', str(out),
                         '--kidnap-at', '4', '--kiss-matcher', str(drive),
                         '--no-progress']) == 0  # fmt: skip
    results = json.loads((out / 'results.json').read_text())
    assert results['scans'] == 4 + 14 - (4 + 7) and results['first_fix'] == 0
    assert results['localised'] == results['scans']  # its own map, truth in its frame
    assert results['kidnap']['recovered_after_scans'] == 0 and (out / 'localisation.png').is_file()
    assert {'rte_m', 'rre_deg', 'mode', 'localised'} <= set(results['per_scan'][0])
    assert results['kiss_matcher']['candidates'] == 3
    assert 0 <= results['kiss_matcher']['localised'] <= results['scans']
    (tmp_path / 'bad.mcap').write_text('no map')
    assert skd_map.main(['info', str(tmp_path / 'bad.mcap')]) == 2
    assert 'skd_map: error: ' in capsys.readouterr().err


def test_the_map_stops_growing_at_max_keyframes():
    mapper = Mapper(MapperConfig(max_keyframes=3, loop_closure=False))
    rng = np.random.default_rng(0)
    for i in range(6):
        pose = np.eye(4)
        pose[0, 3] = 5.0 * i  # a keyframe's distance apart each time
        update = mapper.add(i, 'lidar', pose, rng.normal(size=(20, 3)), np.ones(20),
                            rng.normal(size=(20, 32)))  # fmt: skip
        assert (update.keyframe is not None) == (i < 3)
    assert len(mapper.map) == 3
    np.testing.assert_allclose(mapper.map_pose(pose), pose)  # later scans still map
    with pytest.raises(ValueError, match='max_keyframes'):
        MapperConfig(max_keyframes=0).validate()
