"""KISS-Matcher and KISS-ICP beside ours: the solver choice, the replay reference, odometry eval.

Real libraries on real (simulated) scans, no mocks; the data sets are tiny so this stays fast.
"""

from __future__ import annotations

import faulthandler
import json
import os

import numpy as np
import pytest

from skd_ros.kiss import KissError, KissIcpConfig, check_kiss_icp_input, run_isolated
from skd_ros.nodes.odometry import OdometryChain, OdometryConfig, OdometryConfigError
from skd_ros.registration import kiss_matcher_solve, register, to_matrix, transform_points
from skd_ros.tools.odometry_eval import main as odometry_main
from skd_ros.tools.replay import main as replay_main
from skd_ros.tools.simulate import main as simulate_main
from skd_ros.trajectory_errors import ate, kitti_drift, rpe, trajectory_errors

rng = np.random.default_rng(0)
WORLD = rng.uniform(-30, 30, (300, 3))
DESCRIPTORS = rng.normal(size=(300, 32))
DESCRIPTORS /= np.linalg.norm(DESCRIPTORS, axis=1, keepdims=True)


def _motion(yaw: float, x: float, y: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return to_matrix(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.array([x, y, 0.0]))


def _straight(n: int, step: float, scale: float = 1.0) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step * scale
    return poses


@pytest.fixture(scope='module')
def sim_kitti(tmp_path_factory):
    """Simulate a tiny HDL-64 drive as a KITTI folder with exact poses: 6 scans, 256 columns."""
    out = tmp_path_factory.mktemp('sim') / 'drive'
    args = ['--out', str(out), '--scans', '6', '--seed', '3', '--azimuth-steps', '256']
    assert simulate_main(args) == 0
    return out


# -- the solver of skd_registration -------------------------------------------------------------


def test_kiss_matcher_solver_recovers_the_transform_among_outliers():
    truth = _motion(0.8, 3.0, -1.5)
    noise = np.random.default_rng(1)
    source = noise.uniform(-30, 30, (200, 3))
    target = transform_points(source, truth) + noise.normal(0, 0.03, source.shape)
    target[:80] = noise.uniform(-30, 30, (80, 3))  # 40 % outliers
    result = kiss_matcher_solve(source, target)
    assert result.success and result.iterations == 0
    np.testing.assert_allclose(result.transform, truth, atol=0.05)
    assert 115 <= result.num_inliers <= 125 and result.inliers[80:].all()


@pytest.mark.parametrize('solver', ['ransac', 'kiss_matcher'])
def test_chain_follows_exact_motion_with_either_solver(solver):
    chain = OdometryChain(OdometryConfig(solver=solver))
    for k in range(4):
        pose = _motion(0.03 * k, 1.0 * k, 0.1 * k)
        local = transform_points(WORLD, np.linalg.inv(pose)).astype(np.float32)
        step = chain.step(local, DESCRIPTORS)
        assert step.ok, step.status
        np.testing.assert_allclose(step.pose, pose, atol=1e-3)


def test_a_bad_solver_is_refused_with_the_reason():
    with pytest.raises(OdometryConfigError, match=r"solver='magic': must be one of \('ransac'"):
        OdometryChain(OdometryConfig(solver='magic'))
    with pytest.raises(ValueError, match='solver'):
        register(WORLD, DESCRIPTORS, WORLD, DESCRIPTORS, solver='magic')


# -- trajectory errors ----------------------------------------------------------------------------


def test_trajectory_errors_of_known_trajectories():
    truth = _straight(160, 1.0)  # 159 m straight
    assert ate(truth, truth) == 0.0 and rpe(truth, truth) == (0.0, 0.0)
    long = _straight(160, 1.0, scale=1.01)  # 1 % too far every step
    assert rpe(long, truth)[0] == pytest.approx(0.01)
    drift = kitti_drift(long, truth)
    assert drift['lengths_m'] == [100] and drift['translation_pct'] == pytest.approx(1.0, abs=0.02)
    assert kitti_drift(truth[:50], truth[:50]) is None  # 49 m: too short for a 100 m segment
    shifted = np.linalg.inv(_motion(0.4, 5, 2)) @ truth  # another world frame: same errors
    assert trajectory_errors(long, shifted)['ate_m'] == pytest.approx(ate(long, truth))


# -- KISS-ICP's guards --------------------------------------------------------------------------


def test_kiss_icp_input_that_would_abort_it_is_refused_with_a_reason():
    scans = [WORLD, WORLD]
    with pytest.raises(KissError, match='same time'):
        check_kiss_icp_input(scans, [np.zeros(300)] * 2, KissIcpConfig(deskew=True))
    with pytest.raises(KissError, match='per-point times'):
        check_kiss_icp_input(scans, None, KissIcpConfig(deskew=True))
    bad = WORLD.copy()
    bad[5] = np.nan
    with pytest.raises(KissError, match='1 non-finite'):
        check_kiss_icp_input([WORLD, bad], None, KissIcpConfig())


def _abort_quietly() -> None:
    """Abort as a crashing C++ library would, without pytest's faulthandler trace in the log."""
    faulthandler.disable()
    os.abort()


def test_a_dependency_abort_in_the_isolated_child_is_an_error_here():
    with pytest.raises(KissError, match='KISS-ICP died .*SIGABRT'):
        run_isolated(_abort_quietly, what='KISS-ICP')
    assert run_isolated(lambda x: {'y': np.array(x) * 2}, 3, what='doubling')['y'] == 6


# -- the tools ------------------------------------------------------------------------------------


def test_replay_with_the_kiss_matcher_reference(sim_kitti, tmp_path):
    args = [str(sim_kitti), '--detectors', 'random', '--reference', 'kiss-matcher',
            '--num-keypoints', '64', '--voxel-size', '0.4', '--num-candidates', '1500',
            '--max-pairs', '2', '--random-yaw', '--out', str(tmp_path),
            '--no-progress']  # fmt: skip
    assert replay_main(args) == 0
    results = json.loads((tmp_path / 'latest' / 'results.json').read_text())
    assert set(results['detectors']) == {'random'}  # not a detector: a reference of its own
    kiss = results['references']['kiss-matcher']
    assert kiss['registration']['successes'] == 2  # sparse scans, random yaw: still registered
    assert kiss['matching_score_1m'] is None and kiss['registration']['iterations_mean'] is None
    assert [(r['i'], r['j']) for r in kiss['per_pair']] == [(0, 1), (1, 2)]
    assert kiss['time_per_pair_ms']['wall'] > 0
    summary = (tmp_path / 'latest' / 'summary.md').read_text()
    assert '| ours: drive | KISS-Matcher' in summary and 'not defined' in summary
    assert replay_main([str(sim_kitti), '--reference', 'kiss-matchr', '--out', str(tmp_path)]) == 2


def test_odometry_eval_on_a_short_simulated_drive(sim_kitti, tmp_path, capsys):
    args = [str(sim_kitti), '--detector', 'featnet', '--num-keypoints', '128',
            '--num-candidates', '1024', '--voxel-size', '0.4', '--out', str(tmp_path),
            '--no-progress']  # fmt: skip
    assert odometry_main(args) == 0
    run = tmp_path / 'latest'
    assert (run / 'trajectory.png').stat().st_size > 0 and (run / 'config.yaml').is_file()
    methods = json.loads((run / 'results.json').read_text())['methods']
    assert set(methods) == {'kiss-icp', 'skd_registration (ransac)',
                            'skd_registration (kiss_matcher)'}  # fmt: skip
    for entry in methods.values():
        errors = entry['errors']
        assert errors['path_length_m'] > 2 and errors['kitti_drift'] is None  # a few metres
        assert np.isfinite([errors['ate_m'], errors['rpe_m'], errors['rpe_deg']]).all()
        assert len(entry['poses']) == 6
    assert methods['skd_registration (ransac)']['errors']['ate_m'] < 0.6  # measured 0.16 m
    assert 'KISS-ICP (deskew off)' in capsys.readouterr().out
    # deskewing needs per-point times, which a KITTI .bin folder does not have
    assert odometry_main([*args, '--kiss-deskew']) == 2
    assert 'per-point times' in capsys.readouterr().err
