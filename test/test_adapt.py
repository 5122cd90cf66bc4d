"""skd_train adapt: the whole command on a tiny simulated bag, interrupted and resumed; bad input.

The simulator's poses given with --poses instead of KISS-ICP: the same run less the odometry.
The bags are real rosbag2 mcap files written by skd_simulate or BagWriter and read back through
the project's readers; training runs real steps (few, on small clouds: TINY).
"""

import functools
import json
import math
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from skd_ros.cloud import points_from_xyz
from skd_ros.datasets import BagWriter, open_dataset
from skd_ros.nn.featnet import DEFAULT_WEIGHTS
from skd_ros.nn.skd_fast_net import DEFAULT_FAST_WEIGHTS
from skd_ros.nn.skd_net import DEFAULT_SKD_WEIGHTS, SkdNet
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.registration import pose_errors
from skd_ros.tools.simulate import main as simulate_main
from skd_ros.tools.train import main as train_main
from skd_ros.train import adapt, adapt_data
from skd_ros.train.adapt_report import held_out_changes
from skd_ros.train.keep_best import keeps, outweighs
from skd_ros.train.skd_data import (
    REHEARSAL_ORIGIN,
    SkdDataConfig,
    cache_dir,
    load_cache,
    load_pairs,
)
from skd_ros.train.skd_loop import SkdTrainConfig, draw_weights, train_skd
from skd_ros.train.stages import Stage, StageRunner

TINY = ['--max-minutes', '1', '--pair-distance', '0.3', '10', '--max-eval-pairs', '2',
        '--featnet-steps', '2', '--skd-steps', '5', '--fast-steps', '5',
        '--num-candidates', '256', '--num-keypoints', '64', '--support-points', '2048',
        '--sample-points', '1024', '--num-clusters', '128',
        '--checkpoint-minutes', '0.01', '--guard-pairs', '2']  # fmt: skip


def _simulate(out, scans: int) -> str:
    args = ['--out', str(out), '--scans', str(scans), '--seed', '3', '--sensor', 'vlp16',
            '--world', 'indoor', '--rig', 'handheld', '--format', 'mcap',
            '--azimuth-steps', '900']  # fmt: skip
    assert simulate_main(args) == 0
    return str(out)


@pytest.fixture(scope='module')
def walk(tmp_path_factory):
    """Simulate a handheld VLP-16 walk indoors, 40 scans (4.7 m), as an mcap bag."""
    return _simulate(tmp_path_factory.mktemp('sim') / 'walk', 40)


def _write_poses(bag: str, path: Path, count: int | None = None) -> np.ndarray:
    """Write the bag's exact simulated poses (its odometry topic) in KITTI format; return them."""
    with open_dataset(bag, pose_topic='/ground_truth/odom') as dataset:
        poses = dataset.poses[:count]
    path.write_text(''.join(' '.join(f'{v:.9e}' for v in p[:3].ravel()) + '\n' for p in poses))
    return poses


def _adapt_fails(args: list[str]) -> str:
    """Run ``skd_train adapt ARGS``; it must exit non-zero: return its message."""
    with pytest.raises(SystemExit) as exc:
        train_main(['adapt', *args])
    assert isinstance(exc.value.code, str), 'exit with a message (status 1)'
    return exc.value.code


def test_adapt_end_to_end_interrupted_and_resumed(walk, tmp_path, monkeypatch):
    out = tmp_path / 'adapted'
    partial = tmp_path / 'adapted.partial'

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(adapt, 'train_skd', interrupt)  # Ctrl-C in the last training stage
    message = _adapt_fails([walk, '--out', str(out), *TINY])
    assert 'interrupted' in message and '--resume' in message
    assert not out.exists(), 'an interrupted run never looks complete'
    state = json.loads((partial / 'state.json').read_text())
    assert state['done'] == ['data', 'baseline', 'featnet', 'skd_cache']
    assert state['minutes']['skd'] > 0, 'the interrupted stage keeps its minutes'
    assert state['featnet_choice']['kept'] in ('shipped', 'fine-tuned')
    assert (partial / 'featnet' / 'checkpoint.pt').is_file()
    featnet_log = (partial / 'featnet' / 'log.jsonl').read_text()
    baseline = (partial / adapt.BASELINE_FILE).read_text()
    assert len(baseline.splitlines()) == 2 * 4, '2 held-out pairs x 3 learned + 1 classical'
    assert 'exists' in _adapt_fails([walk, '--out', str(out), *TINY])  # neither flag

    monkeypatch.undo()
    train_main(['adapt', walk, '--out', str(out), '--resume', *TINY])
    assert not partial.exists()
    for name in adapt.OUTPUTS:
        assert (out / name).is_file(), name
    assert not any((out / cache).exists() for cache in ('skd_cache', 'fast_cache', 'guard'))
    steps = [json.loads(line)['step'] for line in featnet_log.splitlines()]
    assert steps in ([1], [1, 2]), 'at most --featnet-steps, fewer when its minutes run out'
    assert (out / 'featnet' / 'log.jsonl').read_text() == featnet_log, 'not run again'
    assert (out / adapt.BASELINE_FILE).read_text() == baseline, 'not evaluated again'

    # the weights load in the pipeline: SKD trained for this 3DFeat-Net, the student from SKD
    weights = {
        f'{name}_weights': str(out / f'{name}.pt') for name in ('featnet', 'skd', 'skd_fast')
    }
    for detector in ('skd', 'skd_fast'):
        pipe = Pipeline(PipelineConfig(detector=detector, num_candidates=256, **weights))
        with open_dataset(walk) as dataset:
            kp = pipe.run(dataset[0].points, 32)
        assert len(kp) == 32 and np.isfinite(kp.descriptor).all()
    fast = [json.loads(line) for line in (out / 'fast' / 'log.jsonl').read_text().splitlines()]
    assert [row['step'] for row in fast if 'val_ms' in row][0] == 0, 'the shipped start scored'

    report = (out / 'report.md').read_text()
    for detector in ('skd_fast', 'skd', 'featnet'):
        for weights in ('shipped', 'adapted'):
            assert f'| {detector} ({weights}) |' in report
    assert 'oriented FPFH' in report and 'refined by ICP' in report
    assert 'KISS-ICP' in report and 'no ground truth' in report
    results = json.loads((out / 'results.json').read_text())
    assert results['held_out']['pairs'] == 2 and results['train_pairs'] >= adapt.MIN_SKD_PAIRS
    assert 'skd (adapted)' in results['rows']
    for detector in ('skd_fast', 'skd', 'featnet'):  # the pairs named agree with the counts
        shipped, adapted = (results['rows'][f'{detector} ({w})'] for w in ('shipped', 'adapted'))
        changes = adapted['registration_changes']
        change = adapted['registration']['successes'] - shipped['registration']['successes']
        assert change == len(changes['gained']) - len(changes['lost']), detector
        ms = adapted['matching_change']  # the same pooled score, from the per-pair rows
        if ms is None:  # undefined only where the shipped weights matched nothing
            assert shipped['matching_score_1m'] == 0, detector
        else:
            ratio = adapted['matching_score_1m'] / shipped['matching_score_1m'] - 1
            assert ms['relative'] == pytest.approx(ratio) and ms['low'] <= ratio <= ms['high']
        assert f'- {detector}: MS@1m ' in report
    guard = results['guard']  # what each kept model scores on the forgetting guard's pairs
    assert guard['pairs'] == 2 and 'Forgetting guard' in report
    for name in ('skd', 'skd_fast'):
        assert guard[name]['floor'] <= guard[name]['shipped']
        assert guard[name]['adapted'] >= guard[name]['floor'], name
    kept = results['kept_scans']
    assert len((out / 'trajectory.tum').read_text().splitlines()) == kept
    card = (out / 'MODEL_CARD.md').read_text()
    assert walk in card and 'VLP-16' in card and results['featnet_sha256'] in card

    before = (out / 'featnet.pt').read_bytes()
    assert 'exists' in _adapt_fails([walk, '--out', str(out), *TINY])
    assert 'complete' in _adapt_fails([walk, '--out', str(out), '--resume', *TINY])
    # --force with input that fails: the old result stays as it was
    assert '/nope' in _adapt_fails([walk, '--out', str(out), '--force', '--topic', '/nope'])
    assert (out / 'featnet.pt').read_bytes() == before and not partial.exists()


def test_bag_without_pointcloud2(tmp_path):
    bag = tmp_path / 'poses_only'
    with BagWriter(bag, 'mcap') as writer:
        for n in range(40):
            writer.write_pose('/odom', n * 10**8, 'odom', 'base', np.eye(4))
    message = _adapt_fails([str(bag), '--out', str(tmp_path / 'out')])
    assert 'no PointCloud2 topic' in message
    assert not (tmp_path / 'out').exists() and not (tmp_path / 'out.partial').exists()


def test_unknown_topic(walk, tmp_path):
    message = _adapt_fails([walk, '--topic', '/velodyne_points', '--out', str(tmp_path / 'o')])
    assert 'no PointCloud2 topic /velodyne_points' in message and '/points' in message


def test_too_few_scans(tmp_path):
    bag = _simulate(tmp_path / 'short', 12)
    message = _adapt_fails([bag, '--out', str(tmp_path / 'out')])
    assert '12 scans, need at least 30' in message
    assert not (tmp_path / 'out.partial').exists()


def test_odometry_failing_on_most_scans(tmp_path):
    """Clouds of scattered points: KISS-ICP returns poses, but no scan fits the previous ones."""
    bag = tmp_path / 'noise'
    rng = np.random.default_rng(0)
    with BagWriter(bag, 'mcap') as writer:
        for n in range(12):
            xyz = rng.uniform([-80, -80, -5], [80, 80, 5], (3000, 3)).astype(np.float32)
            writer.write_cloud('/points', n * 10**8, 'lidar', points_from_xyz(xyz))
    message = _adapt_fails([str(bag), '--out', str(tmp_path / 'out'), '--min-scans', '10'])
    assert 'odometry (KISS-ICP) failed on most of the recording' in message
    assert not (tmp_path / 'out.partial').exists()


def test_existing_output_without_flags(walk, tmp_path):
    out = tmp_path / 'mine'
    out.mkdir()
    (out / 'keep.txt').write_text('user data')
    message = _adapt_fails([walk, '--out', str(out)])
    assert str(out) in message and '--force' in message and '--resume' in message
    assert (out / 'keep.txt').read_text() == 'user data'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['mine']


def test_no_disk_space_for_checkpoints(walk, tmp_path, monkeypatch):
    """A full disk is refused up front (faked: a real full file system is not at hand)."""
    usage = type(adapt.shutil.disk_usage(tmp_path))
    monkeypatch.setattr(
        adapt.shutil, 'disk_usage', lambda path: usage(10**9, 10**9 - 2**20, 2**20)
    )
    message = _adapt_fails([walk, '--out', str(tmp_path / 'out')])
    assert '1 MiB free' in message and 'checkpoints' in message
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_bad_poses_file(walk, tmp_path):
    """Each refused with its problem before anything is written."""
    out = ['--out', str(tmp_path / 'out')]
    assert 'no such file' in _adapt_fails([walk, '--poses', str(tmp_path / 'nope.txt'), *out])
    short = tmp_path / 'short_line.txt'
    _write_poses(walk, short)
    short.write_text(short.read_text() + '1 0 0 0 0 1 0 0 0 0 1\n')  # 11 numbers
    message = _adapt_fails([walk, '--poses', str(short), *out])
    assert str(short) in message and '12 numbers' in message
    skewed = tmp_path / 'skewed.txt'
    skewed.write_text('1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n')
    assert 'pose 2 (of 2) is not a rigid transform' in _adapt_fails(
        [walk, '--poses', str(skewed), *out]
    )
    fewer = tmp_path / 'fewer.txt'
    _write_poses(walk, fewer, 39)
    message = _adapt_fails([walk, '--poses', str(fewer), *out])
    assert f'{fewer}: 39 poses for the 40 scans of {walk}' in message
    assert sorted(p.name for p in tmp_path.iterdir()) == ['fewer.txt', 'short_line.txt',
                                                          'skewed.txt']  # fmt: skip


def test_given_poses_replace_kiss_icp(walk, tmp_path, monkeypatch):
    """--poses: no KISS-ICP, the poses' source in the cache, report, results and card.

    The training stages are stubbed (the shipped weights stand for the adapted ones): they read
    only ``Odometry.poses``, whatever the source, and run for real in the end-to-end test.
    """
    poses_file = tmp_path / 'poses.txt'
    truth = _write_poses(walk, poses_file)
    out = tmp_path / 'adapted'
    args = [walk, '--poses', str(poses_file), '--no-refine', '--out', str(out), *TINY]

    def no_kiss_icp(*args, **kwargs):
        raise AssertionError('KISS-ICP runs although --poses was given')

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    def shipped(run, deadline):
        work, state = run.work, run.state
        for folder, weights in (('featnet', DEFAULT_WEIGHTS), ('skd', DEFAULT_SKD_WEIGHTS),
                                ('fast', DEFAULT_FAST_WEIGHTS)):  # fmt: skip
            (work / folder).mkdir()
            shutil.copyfile(weights, work / folder / weights.name)
        (work / 'featnet' / 'log.jsonl').write_text('')
        shutil.copyfile(DEFAULT_WEIGHTS, work / 'featnet.pt')
        state['skd_pairs'] = 0
        state['featnet_choice'] = {
            'val_pairs': 1,
            'kept': 'shipped',
            'matching_score_1m': {'shipped': 0.2, 'fine-tuned': 0.1},
            'guard': {'skd_ms': {'shipped': 0.3, 'fine-tuned': 0.3}, 'skd_floor': 0.285},
        }
        state['fast_guard'] = {'ms': {'shipped': 0.3, 'start': 0.3}, 'floor': 0.285}

    def stages(stage):
        return lambda run: [Stage('train', functools.partial(stage, run), 1.0)]

    monkeypatch.setattr(adapt_data, 'kiss_icp_poses', no_kiss_icp)
    monkeypatch.setattr(adapt, '_training_stages', stages(interrupt))
    assert 'interrupted' in _adapt_fails(args)
    partial = tmp_path / 'adapted.partial'
    with np.load(partial / 'odometry.npz') as saved:
        assert str(saved['source']) == str(poses_file)
    message = _adapt_fails([walk, '--out', str(out), '--resume', '--no-refine', *TINY])
    assert f'started with the poses of {poses_file}, not the KISS-ICP poses' in message
    message = _adapt_fails([walk, '--poses', str(poses_file), '--out', str(out), '--resume',
                            *TINY])  # fmt: skip
    assert 'started without the ICP refinement' in message and '--no-refine' in message
    assert partial.is_dir() and not out.exists()

    monkeypatch.setattr(adapt, '_training_stages', stages(shipped))
    train_main(['adapt', *args, '--resume'])
    results = json.loads((out / 'results.json').read_text())
    assert results['poses'] == results['config']['poses'] == str(poses_file)
    assert results['reference'] == f'poses of {poses_file} (--poses, instead of KISS-ICP)'
    report = (out / 'report.md').read_text()
    assert f'Reference poses: {poses_file} (given with --poses' in report
    assert 'no ground truth' not in report
    card = (out / 'MODEL_CARD.md').read_text()
    assert f'apart by the poses of {poses_file}' in card and 'not KISS-ICP odometry' in card
    # the trajectory is the simulator's, relative to the first scan, over the kept scans
    rows = np.loadtxt(out / 'trajectory.tum', ndmin=2)
    assert len(rows) == results['kept_scans'] >= 30
    relative = np.linalg.inv(truth[0]) @ truth
    with np.load(out / 'odometry.npz') as saved:
        assert np.allclose(saved['poses'], relative)
        assert np.allclose(rows[:, 1:4], relative[saved['kept'], :3, 3], atol=1e-6)
    # --no-refine: the held-out reference is the given poses' relative transform itself
    with np.load(out / 'pairs.npz') as saved:
        for (i, j), transform in zip(saved['tail_ij'], saved['tail_T'], strict=True):
            assert np.allclose(transform, np.linalg.inv(relative[i]) @ relative[j])
    assert 'refined by ICP' not in report


def test_refine_pairs_undoes_odometry_drift(walk):
    """Poses 3 deg and 0.2 m off over a pair's metres: ICP brings the transform back."""
    recording = adapt_data.read_recording(walk, None, 1000)
    with open_dataset(walk, pose_topic='/ground_truth/odom') as dataset:
        truth = np.linalg.inv(dataset.poses[0]) @ dataset.poses
    drift = adapt_data.yaw_matrix(np.radians(3.0))
    drift[:3, 3] = (0.2, -0.1, 0.0)
    drifted = truth.copy()
    drifted[20:] = truth[20:] @ drift  # every scan from 20 on: the drift between 10 and 30
    pairs = [(10, 30), (5, 25), (12, 22)]
    refined = adapt_data.refine_pairs(recording, drifted, pairs, progress=False)
    assert list(refined) == pairs
    for (i, j), guess in adapt_data.pair_transforms(drifted, pairs).items():
        exact = adapt_data.relative_pose(truth, i, j)
        assert pose_errors(guess, exact).rre_deg > 2.9
        error = pose_errors(refined[(i, j)], exact)
        assert error.rre_deg < 0.5 and error.rte_m < 0.05, (i, j, error)


def test_skd_cache_describes_each_scan_once_and_rehearses_the_shipped_streams(walk, tmp_path):
    """Pairs name their scans (one file each, shared once loaded); then the simulated pairs.

    Validation files stay the walk's; the rehearsal pairs are drawn at SKD's rate.
    """
    recording = adapt_data.read_recording(walk, None, 1000)
    with open_dataset(walk, pose_topic='/ground_truth/odom') as dataset:
        truth = np.linalg.inv(dataset.poses[0]) @ dataset.poses
    pairs = adapt_data.pair_transforms(truth, [(i, i + 6) for i in range(0, 30, 3)])
    validation = adapt_data.pair_transforms(truth, [(35, 39)])
    data = SkdDataConfig(featnet_weights=str(DEFAULT_WEIGHTS), cache=str(tmp_path),
                         num_candidates=128, threads=1)  # fmt: skip
    written = adapt_data.write_skd_cache(recording, pairs, validation, data, math.inf, 10, 3)
    assert written == 10 + 1 + 3
    folder = cache_dir(data)
    assert len(list(folder.glob('scan_*.pt'))) == 12 + 2, 'scans 0, 3, ..., 33 and 35, 39'
    train, val = load_cache(folder)
    origins = [p['origin'] for p in train]
    assert origins[:10] == [f'{walk}:{i}-{j}' for i, j in adapt_data.spread_order(pairs)]
    assert all(o.startswith(REHEARSAL_ORIGIN) for o in origins[10:]) and len(origins) == 13
    assert origins[:2] == [f'{walk}:0-6', f'{walk}:6-12']
    assert train[0]['source'] is train[1]['target'], 'scan 6: one cloud for its two pairs'

    def misfit(transform: torch.Tensor) -> float:  # median gap of scan 6 on scan 0, moved so
        moved = train[0]['source']['cloud'] @ transform[:3, :3].T + transform[:3, 3]
        return float(torch.cdist(moved, train[0]['target']['cloud']).min(dim=1).values.median())

    # each scan at its own yaw, the pair's transform turned with them
    assert misfit(train[0]['T_target_source']) < 0.2  # the 0.2 m grid
    assert misfit(torch.from_numpy(pairs[(0, 6)]).float()) > 0.5
    assert [p['origin'] for p in val] == [f'{walk}:35-39'], 'the validation block only'
    for blob in train + val:  # the clouds the student's features need are kept
        cloud = blob['source']
        assert torch.equal(cloud['cloud'][cloud['candidates']], cloud['xyz'])
    weights = draw_weights(train, 0.2)
    assert torch.allclose(weights[10:].sum(), torch.tensor(0.2)) and len(weights) == 13
    assert torch.allclose(weights.sum(), torch.tensor(1.0))
    assert draw_weights(train, 0.0) is None and draw_weights(train[:10], 0.2) is None


def test_the_report_words_a_change_by_its_interval():
    """Higher / lower only where the interval excludes 0; the pairs lost and gained by name."""

    def row(low: float, high: float, lost: list) -> dict:
        change = {'relative': (low + high) / 2, 'low': low, 'high': high, 'level': 0.95}
        return {'matching_change': change,
                'registration_changes': {'lost': lost, 'gained': []}}  # fmt: skip

    text = held_out_changes({
        'skd (shipped)': {}, 'skd (adapted)': row(0.017, 0.077, []),
        'skd_fast (adapted)': row(-0.003, 0.109, [(3, 9)]), 'featnet (adapted)': row(0, 0, []),
        'iss (adapted)': row(-0.063, -0.016, []),
    })  # fmt: skip
    lines = text.splitlines()[1:]
    assert lines[0] == ('- skd: MS@1m higher, +4.7 % (+1.7 % to +7.7 %); registrations lost '
                        'none, gained none')  # fmt: skip
    assert lines[1].startswith('- skd_fast: MS@1m no clear change, +5.3 %')
    assert lines[1].endswith('registrations lost 3-9, gained none')
    assert lines[2].startswith('- featnet: MS@1m unchanged on every pair;')
    assert lines[3].startswith('- iss: MS@1m lower, -4.0 %') and len(lines) == 4


def test_an_skd_cache_cut_short_spans_the_recording(walk, tmp_path):
    """Out of time after 4 of 10 pairs, the cache holds pairs from the walk's start to its end.

    In the pairs' own order the 4 would be scans 0-15 of 0-33; coarse to fine they reach 24,
    and every training pair is in the order once.
    """
    recording = adapt_data.read_recording(walk, None, 1000)
    pairs = {(i, i + 6): np.eye(4) for i in range(0, 30, 3)}
    order = adapt_data.spread_order(pairs)
    assert sorted(order) == sorted(pairs)
    assert order[:5] == [(0, 6), (6, 12), (12, 18), (18, 24), (24, 30)]
    data = SkdDataConfig(featnet_weights=str(DEFAULT_WEIGHTS), cache=str(tmp_path),
                         num_candidates=64, threads=1)  # fmt: skip
    assert adapt_data.write_skd_cache(recording, pairs, {}, data, 0.0, 4) == 4
    described = sorted(int(path.stem[5:]) for path in cache_dir(data).glob('scan_*.pt'))
    assert described == [0, 6, 12, 18, 24]


def test_a_fine_tune_replaces_its_start_only_for_more_gain_than_guard_loss():
    """The keep rule on the walk300_s7 student's log: +1.3 % on validation, -3.9 % on the guard."""
    start = {'val_ms': 0.319, 'guard_ms': 0.334}
    floor = 0.318
    assert not keeps({'val_ms': 0.323, 'guard_ms': 0.321}, 0.319, floor, start), 'more lost'
    assert keeps({'val_ms': 0.323, 'guard_ms': 0.321}, 0.319, floor), 'no start: floor alone'
    assert keeps({'val_ms': 0.357, 'guard_ms': 0.321}, 0.319, floor, start), '+12 % > -3.9 %'
    assert keeps({'val_ms': 0.330, 'guard_ms': 0.340}, 0.319, floor, start), 'the guard rose'
    assert not keeps({'val_ms': 0.357, 'guard_ms': 0.317}, 0.319, floor, start), 'under the floor'
    assert not keeps({'val_ms': 0.357, 'guard_ms': 0.334}, 0.360, floor, start), 'not the best'
    assert keeps({'val_ms': 0.357}, 0.319, floor, {'val_ms': 0.319}), 'no guard: the best alone'
    assert outweighs(0.2, 0.0, 0.1, 0.3), 'a start scoring 0 is beaten'


def test_forgetting_guard_holds_a_fine_tune_at_its_floor(walk, tmp_path):
    """SKD's fine-tune keeps a better checkpoint only while it scores >= the floor on the guard.

    The same run twice: without a floor it keeps the best validation step whose gain over the
    start outweighs its guard loss, judged against the start across a resume (run to step 8,
    then to 16); with a floor no step can reach, it keeps the shipped start (step 0).
    """
    recording = adapt_data.read_recording(walk, None, 1000)
    with open_dataset(walk, pose_topic='/ground_truth/odom') as dataset:
        truth = np.linalg.inv(dataset.poses[0]) @ dataset.poses
    pairs = adapt_data.pair_transforms(truth, [(i, i + 8) for i in range(0, 30, 3)])
    validation = adapt_data.pair_transforms(truth, [(30, 38), (31, 39)])
    data = SkdDataConfig(featnet_weights=str(DEFAULT_WEIGHTS), cache=str(tmp_path / 'cache'),
                         num_candidates=128, threads=1)  # fmt: skip
    adapt_data.write_skd_cache(recording, pairs, validation, data, 0.0, 10)
    guard = adapt_data.write_guard_cache(data, tmp_path / 'guard', 2)
    blobs = load_pairs(guard)
    assert len(blobs) == 2 and all(b['origin'].startswith('guard:') for b in blobs)
    for floor in (0.0, 1.01):  # seed 3: steps after the resume beat the start (checked below)
        run = SkdTrainConfig(init_weights=str(DEFAULT_SKD_WEIGHTS), out=str(tmp_path / str(floor)),
                             data=data, lr=0.02, context_lr=0.005, max_steps=16, val_every=1,
                             val_k=16, guard=str(guard), guard_floor=floor, threads=1,
                             seed=3)  # fmt: skip
        train_skd(replace(run, max_steps=8))
        train_skd(run, resume=True)
        rows = [json.loads(line) for line in (tmp_path / str(floor) / 'log.jsonl').open()]
        scored = [row for row in rows if 'val_ms' in row]
        assert [row['step'] for row in scored] == list(range(17))
        assert all(0.0 <= row['guard_ms'] <= 1.0 for row in scored)
        kept = SkdNet.load(tmp_path / str(floor) / 'skd.pt').metadata['step']
        best = scored[0]
        for row in scored[1:]:  # the loop's choice, against the step-0 start
            if keeps(row, best['val_ms'], floor, scored[0]):
                best = row
        assert kept == (best['step'] if floor == 0.0 else 0)
        if floor == 0.0:  # after the resume a step beat the start: the loop had to judge it
            assert max(row['val_ms'] for row in scored[9:]) > scored[0]['val_ms']


def test_the_stage_runner_resumes_after_the_finished_stages_within_the_budget(capsys):
    """A resumed run skips the finished stages (the every-run one excepted) and gets what is left.

    10 minutes, of which data and baseline spent 3 and the report reserves 1 (its estimate):
    the training stages share 6, a quarter to ``a`` and the rest (and what ``a`` left) to
    ``b``, which, interrupted after 2 minutes, gets the 4 left on resume.
    """
    calls: list[tuple[str, float]] = []
    saved: list[dict] = []

    def stage(name: str, interrupt: bool = False):
        def run(deadline: float) -> None:
            calls.append((name, (deadline - time.monotonic()) / 60))
            if interrupt:
                raise KeyboardInterrupt

        return run

    def stages(interrupt: bool) -> list:
        return [
            Stage('data', stage('data'), every_run=True),
            Stage('baseline', stage('baseline')),
            Stage('a', stage('a'), 0.25),
            Stage('b', stage('b', interrupt), 0.75),
            Stage('report', stage('report'), estimate=lambda: 1.0),
        ]

    state = {'done': [], 'minutes': {'data': 2.0, 'baseline': 1.0}}
    runner = StageRunner(state, lambda: saved.append(json.loads(json.dumps(state))), 10)
    with pytest.raises(KeyboardInterrupt):
        runner.run(stages(interrupt=True))
    assert [name for name, _ in calls] == ['data', 'baseline', 'a', 'b']
    assert state['done'] == ['data', 'baseline', 'a'] and saved[-1] == state
    assert calls[2][1] == pytest.approx(0.25 * 6, abs=0.01)
    assert calls[3][1] == pytest.approx(6 - state['minutes']['a'], abs=0.01)
    assert calls[0][1] == calls[1][1] == math.inf, 'no deadline outside training'

    state['minutes']['b'] += 2.0  # as if b had run 2 minutes before the interrupt
    calls.clear()
    resumed = StageRunner(state, lambda: saved.append(json.loads(json.dumps(state))), 10)
    resumed.run(stages(interrupt=False))
    assert [name for name, _ in calls] == ['data', 'b', 'report']
    assert calls[1][1] == pytest.approx(6 - state['minutes']['a'] - 2.0, abs=0.01)
    assert state['done'] == ['data', 'baseline', 'a', 'b', 'report'] and saved[-1] == state
    assert list(resumed.minutes()) == ['data', 'baseline', 'a', 'b', 'report']
    assert 'skd_train adapt: b took 0.00 min of 4.00 allowed' in capsys.readouterr().out


def test_the_whole_run_keeps_to_max_minutes(walk, tmp_path, capsys):
    """--max-minutes bounds the whole run (data, baseline, training, report) to +5 % and 10 s.

    No step caps: the budget ends every training stage. The 10 s: past its deadline a stage
    finishes the training step and the checkpoint it is in (a few seconds on 2 busy cores), and
    the report's estimate (the baseline's minutes) may err by a little.
    """
    budget = 0.75  # the fixed work (data, the 3DFeat-Net choice, report): ~0.4 min here
    poses = tmp_path / 'poses.txt'  # exact poses, not refined: less fixed work, a smaller budget
    _write_poses(walk, poses)
    args = [walk, '--out', str(tmp_path / 'out'), '--max-minutes', str(budget),
            '--poses', str(poses), '--no-refine', *TINY[2:]]  # fmt: skip
    for cap in ('--featnet-steps', '--skd-steps', '--fast-steps'):
        at = args.index(cap)
        del args[at : at + 2]
    start = time.monotonic()
    train_main(['adapt', *args])
    elapsed = (time.monotonic() - start) / 60
    assert elapsed <= 1.05 * budget + 10 / 60, capsys.readouterr().out
    minutes = json.loads((tmp_path / 'out' / 'results.json').read_text())['minutes']
    stages = ['data', 'baseline', *adapt.BUDGET, 'report']
    assert list(minutes) == [*stages, 'total']
    assert minutes['total'] == pytest.approx(elapsed, abs=0.05), 'every minute is booked'
    assert all(minutes[name] > 0 for name in stages), minutes
    log = capsys.readouterr().out
    assert f'min of a {budget:g} min budget (data ' in log
    report = (tmp_path / 'out' / 'report.md').read_text()
    assert f'of a {budget:g} min budget for the whole run (data ' in report
