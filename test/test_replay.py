"""skd_replay: pair sources, run folders, resume, bad input, and numbers against the metrics."""

import json
import math

import numpy as np
import pytest
from conftest import shared_data

from skd_ros.datasets import open_dataset
from skd_ros.evaluation import EvaluationConfig, evaluate_pairs, load_pairs
from skd_ros.metrics import matching_errors, matching_score, repeatability
from skd_ros.nodes.messages import descriptors_from_cloud
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.registration import RansacConfig, pose_errors, register
from skd_ros.replay_run import ReplayConfig, build_pairs, pairs_from_poses, parse_pair_mode
from skd_ros.tools.replay import main as replay_main
from skd_ros.tools.simulate import main as simulate_main

VOXEL = '0.4'  # coarser than the protocol's 0.2 m: a fast test, same code paths
ODOM = '/ground_truth/odom'


@pytest.fixture(scope='module')
def sim_bag(tmp_path_factory):
    """Simulate a tiny HDL-64 drive as mcap: 4 scans, 256 columns per turn."""
    out = tmp_path_factory.mktemp('sim') / 'drive'
    args = ['--out', str(out), '--scans', '4', '--seed', '7', '--format', 'mcap',
            '--azimuth-steps', '256']  # fmt: skip
    assert simulate_main(args) == 0
    return out


@pytest.fixture(scope='module')
def sim_run(sim_bag, tmp_path_factory):
    """One replay of the bag: random + 3DFeatNet and random + FPFH at K = 64, keypoint bag."""
    out = tmp_path_factory.mktemp('replay')
    bag = out / 'keypoints.mcap'
    args = [str(sim_bag), '--gt-topic', ODOM, '--detectors', 'random', '--reference',
            'random+fpfh', '--num-keypoints', '64', '--voxel-size', VOXEL, '--out', str(out),
            '--num-candidates', '1500',
            '--write-bag', str(bag), '--no-progress']  # fmt: skip
    assert replay_main(args) == 0
    return out / 'latest', bag


def test_pair_modes_follow_the_poses():
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, 0, 3] = [0, 1, 2, 3, 4, 10]
    poses[2] = np.nan  # scan 2 has no ground truth
    assert [(i, j) for i, j, _ in pairs_from_poses(poses, 'consecutive')] == [
        (0, 1), (1, 3), (3, 4), (4, 5)]  # fmt: skip
    assert [(i, j) for i, j, _ in pairs_from_poses(poses, 'every:2')] == [(0, 3), (3, 5)]
    within = pairs_from_poses(poses, 'within:2.5')
    assert [(i, j) for i, j, _ in within] == [(0, 1), (1, 3), (3, 4)]
    np.testing.assert_allclose(within[1][2][0, 3], 2.0)  # T_1_3 maps scan 3 into scan 1
    far = pairs_from_poses(poses, 'distance:5:9.5')
    assert [(i, j) for i, j, _ in far] == [(1, 5), (3, 5), (4, 5)]
    for bad in ('every:0', 'every:1.5', 'within:-1', 'nearest', 'consecutive:2', 'distance:5',
                'distance:9:5', 'distance:a:b'):  # fmt: skip
        with pytest.raises(ValueError, match='pair_mode'):
            parse_pair_mode(bad)


def test_distance_cap_spreads_over_the_range():
    poses = np.tile(np.eye(4), (40, 1, 1))
    poses[:, 0, 3] = np.arange(40.0)  # pair (i, j) is j - i metres apart
    pairs = pairs_from_poses(poses, 'distance:5:30', max_pairs=12)
    gaps = sorted(j - i for i, j, _ in pairs)
    assert len(pairs) == 12 and gaps[0] == 5 and gaps[-1] == 30
    assert len(set(gaps)) >= 10  # thinned over the range, not the first 12 pairs found


def test_results_folder_has_the_documented_files_and_shape(sim_run):
    run, _ = sim_run
    assert run.is_symlink()
    for name in ('results.json', 'summary.md', 'config.yaml', 'rows.jsonl',
                 'matching_curve.png', 'matching_vs_k.png', 'repeatability_vs_k.png'):  # fmt: skip
        assert (run / name).is_file(), name
    results = json.loads((run / 'results.json').read_text())
    assert results['pairs'] == 3 and set(results['detectors']) == {'random', 'random+fpfh'}
    entry = results['detectors']['random']['64']
    assert len(entry['matching_curve']) == 100
    assert entry['matching_curve']['1.0'] == entry['matching_score_1m']
    reg = entry['registration']
    assert 0 <= reg['success_rate'] <= 1 and set(reg['rte_m']) == {'mean', 'std'}
    assert set(entry['time_ms']) == {'detect', 'describe', 'ransac'}
    assert '| ours: drive | random + FPFH | 64 |' in (run / 'summary.md').read_text()
    accepted = entry['accepted']
    assert accepted['accepted'] == accepted['right'] + accepted['wrong'] <= accepted['pairs'] == 3
    assert (
        accepted['right'] <= accepted['registered'] <= 3
        and results['product_matching'] == 'mutual'
    )
    summary = (run / 'summary.md').read_text()
    row = f'| random + 3DFeatNet | 64 | {accepted["registered"]}/3 | {accepted["accepted"]}/3 |'
    assert row in summary and 'on mutual nearest-neighbour descriptor matches' in summary
    assert 'num_candidates: 1500' in (run / 'config.yaml').read_text()


def test_numbers_match_a_direct_call_of_the_metrics(sim_bag, sim_run):
    run, _ = sim_run
    results = json.loads((run / 'results.json').read_text())['detectors']['random']['64']
    pipeline = Pipeline(PipelineConfig(detector='random', voxel_size=float(VOXEL)))
    with open_dataset(sim_bag, pose_topic=ODOM) as dataset:
        scans = [scan.points for scan in dataset]
        poses = dataset.poses
    errors, rows = [], results['per_pair']
    for n in range(3):
        transform = np.linalg.inv(poses[n]) @ poses[n + 1]
        target, source = pipeline.run(scans[n], 64), pipeline.run(scans[n + 1], 64)
        source_cloud, _ = pipeline.preprocess(scans[n + 1])
        e = matching_errors(target.xyz, target.descriptor, source.xyz, source.descriptor,
                            source_cloud, transform)  # fmt: skip
        errors.append(e)
        reg = register(source.xyz, source.descriptor, target.xyz, target.descriptor,
                       RansacConfig(), mutual=False)  # the protocol's row  # fmt: skip
        product = register(source.xyz, source.descriptor, target.xyz, target.descriptor,
                           RansacConfig())  # skd_registration's matching  # fmt: skip
        assert rows[n]['repeatability_0.5m'] == pytest.approx(
            repeatability(target.xyz, source.xyz, transform)
        )
        assert rows[n]['rte_m'] == pytest.approx(pose_errors(reg.transform, transform).rte_m)
        assert rows[n]['iterations'] == reg.iterations
        product_errors = pose_errors(product.transform, transform)
        assert rows[n]['product_rte_m'] == pytest.approx(product_errors.rte_m)
        assert rows[n]['product_rre_deg'] == pytest.approx(product_errors.rre_deg)
    assert results['matching_score_1m'] == pytest.approx(matching_score(np.concatenate(errors)))


def test_keypoint_bag_has_clouds_and_the_node_layout(sim_bag, sim_run):
    _, bag = sim_run
    with open_dataset(bag, topic='/skd/descriptors') as descriptors:
        stamps = [scan.stamp_ns for scan in descriptors]
        raw = descriptors.reader
        connection = next(c for c in raw.connections if c.topic == '/skd/descriptors')
        _, _, data = next(raw.messages([connection]))
        xyz, score, descriptor = descriptors_from_cloud(raw.deserialize(data, connection.msgtype))
    with open_dataset(sim_bag) as original:
        assert stamps == [scan.stamp_ns for scan in original]  # header stamps, every scan
    assert xyz.shape == (64, 3) and score.shape == (64,) and descriptor.shape == (64, 64)
    np.testing.assert_allclose(np.linalg.norm(descriptor, axis=1), 1.0, atol=1e-5)
    with open_dataset(bag, topic='/skd/keypoints') as keypoints:
        assert set(next(iter(keypoints)).fields) == {'score'}


def test_resume_continues_an_interrupted_run(sim_run, capsys):
    run, _ = sim_run
    before = json.loads((run / 'results.json').read_text())
    rows = (run / 'rows.jsonl').read_text().splitlines()
    kept = [json.dumps({**json.loads(row), 'kept': True}) for row in rows[:2]]  # a marker
    (run / 'rows.jsonl').write_text('\n'.join(kept) + '\n' + rows[2][:20])  # then a torn line
    (run / 'results.json').unlink()
    assert replay_main(['--resume', str(run), '--no-progress']) == 0
    after = json.loads((run / 'results.json').read_text())
    resumed = (run / 'rows.jsonl').read_text().splitlines()
    assert resumed[:2] == kept and len(resumed) == len(rows)  # kept, not recomputed; rest redone
    untimed = [[{k: v for k, v in json.loads(r).items() if k != 'time_ms'} for r in part]
               for part in (resumed[2:], rows[2:])]  # fmt: skip
    assert untimed[0] == untimed[1]  # the redone rows: the same numbers, each readable again
    for method in ('random', 'random+fpfh'):
        a, b = before['detectors'][method]['64'], after['detectors'][method]['64']
        assert (
            a['matching_curve'] == b['matching_curve'] and a['registration'] == b['registration']
        )
    assert 'summary in' in capsys.readouterr().out


def test_workers_give_the_same_numbers(sim_bag, sim_run):
    run, _ = sim_run
    before = json.loads((run / 'results.json').read_text())['detectors']['random']['64']
    evaluation = EvaluationConfig(methods=('random',), num_keypoints=(64,), workers=2,
                                  pipeline=PipelineConfig(voxel_size=float(VOXEL)))  # fmt: skip
    pairs = build_pairs(ReplayConfig(str(sim_bag), gt_topic=ODOM, evaluation=evaluation)).pairs
    after = evaluate_pairs(pairs, evaluation, progress=False)['detectors']['random']['64']
    assert after['matching_curve'] == {float(d): v for d, v in before['matching_curve'].items()}
    assert after['registration'] == before['registration']


def test_kitti_pairs_file_with_random_yaw_equals_load_pairs():
    data = shared_data('kitti00')
    config = ReplayConfig(str(data), pairs_file=str(data / 'pairs_refined.txt'),
                          random_yaw=True, max_pairs=3)  # fmt: skip
    ours, reference = build_pairs(config).pairs, load_pairs(data)[:3]
    for a, b in zip(ours, reference, strict=True):
        assert (a.i, a.j) == (b.i, b.j) and a.yaw_rad == pytest.approx(b.yaw_rad)
        np.testing.assert_array_equal(a.source, b.source)
        np.testing.assert_allclose(a.T_target_source, b.T_target_source)


def test_kitti00_replay_writes_results(tmp_path):
    data = shared_data('kitti00')
    args = [str(data), '--pairs', str(data / 'pairs_refined.txt'), '--random-yaw',
            '--max-pairs', '1', '--detectors', 'random', '--reference', 'none',
            '--num-keypoints', '64', '--voxel-size', '0.6', '--out', str(tmp_path),
            '--no-progress']  # fmt: skip
    assert replay_main(args) == 0
    results = json.loads((tmp_path / 'latest' / 'results.json').read_text())
    assert results['pairs'] == 1
    assert math.isclose(results['detectors']['random']['64']['per_pair'][0]['yaw_deg'], 229,
                        abs_tol=1)  # fmt: skip


@pytest.mark.parametrize(
    'args, message',
    [
        (['/nonexistent/bag.mcap'], 'does not exist'),
        (['{bag}'], 'no ground truth'),
        (['{bag}', '--topic', '/nope', '--gt-topic', ODOM], 'no PointCloud2 topic /nope'),
        (['{bag}', '--gt-topic', '/nope'], 'no pose topic /nope'),
        (['{bag}', '--gt-topic', ODOM, '--detectors', 'magic'], 'magic'),
        (['{bag}', '--gt-topic', ODOM, '--pair-mode', 'every:x'], 'pair_mode'),
        (['{empty}'], 'empty'),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(sim_bag, tmp_path, capsys, args, message):
    empty = tmp_path / 'empty.bin'
    empty.write_bytes(b'')
    args = [a.format(bag=sim_bag, empty=empty) for a in args]
    assert replay_main([*args, '--out', str(tmp_path / 'out'), '--no-progress']) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith('skd_replay: error:') and message in err and '\n' not in err


def test_an_appended_log_cuts_a_torn_last_line_first(tmp_path):
    from skd_ros.jsonl import open_appending

    path = tmp_path / 'log.jsonl'
    path.write_text('{"step": 1}\n{"step": 2}\n{"st')  # killed while writing step 3
    with open_appending(path) as log:
        log.write('{"step": 3}\n')
    assert [json.loads(line)['step'] for line in path.read_text().splitlines()] == [1, 2, 3]
    with open_appending(tmp_path / 'new.jsonl') as log:  # a new file is just created
        log.write('{"step": 1}\n')
    assert (tmp_path / 'new.jsonl').read_text() == '{"step": 1}\n'
