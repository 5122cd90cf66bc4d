"""skd_bench: every pipeline reports every stage it has, with peak memory, on the same scans."""

import json
import time

import numpy as np
import pytest

from skd_ros.tools.bench import STAGES, format_report
from skd_ros.tools.bench import main as bench_main


def _scene(path, seed):
    """Write a floor, two walls and poles as a KITTI .bin (N x 4 float32)."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-15, 15, (3000, 2)), rng.normal(0, 0.02, 3000)]
    wall = np.c_[rng.uniform(-15, 15, 1500), np.full(1500, 6.0), rng.uniform(0, 3, 1500)]
    poles = np.c_[rng.normal(0, 0.1, (600, 2)) + rng.uniform(-10, 10, (600, 2)).round(),
                  rng.uniform(0, 4, 600)]  # fmt: skip
    xyz = np.concatenate([floor, wall, poles]).astype(np.float32)
    np.c_[xyz, np.zeros(len(xyz), np.float32)].astype(np.float32).tofile(path)
    return str(path)


@pytest.fixture(scope='module')
def bench_results(tmp_path_factory):
    folder = tmp_path_factory.mktemp('bench')
    out = folder / 'bench.json'
    a, b = _scene(folder / 'a.bin', 0), _scene(folder / 'b.bin', 1)
    args = ['--target', a, '--source', b, '--wide', f'{b},{_scene(folder / "c.bin", 2)}',
            '--detectors', 'random', '--num-keypoints', '64', '--repeats', '1',
            '--scaling', 'random', '--points', '2000', '--k-sweep', '32',
            '--json', str(out)]  # fmt: skip
    started = time.perf_counter()
    assert bench_main(args) == 0
    return {**json.loads(out.read_text()), 'elapsed_ms': 1000 * (time.perf_counter() - started)}


def test_every_pipeline_reports_its_stages_and_memory(bench_results):
    methods = bench_results['methods']
    assert list(methods) == ['random', 'iss+fpfh', 'kiss-matcher', 'fpfh']
    for name in ('random', 'iss+fpfh'):
        stages = methods[name]['stages']
        assert set(STAGES) <= set(stages)
        # measured, not made up: every stage took time, and a pair fits in the whole run's
        assert all(stages[s]['wall_ms'] > 0 for s in STAGES), stages
        assert stages['total']['wall_ms'] < bench_results['elapsed_ms']
        assert methods[name]['peak_rss_mb'] >= methods[name]['rss_after_load_mb'] > 0
    assert set(methods['fpfh']['stages']) >= {'preprocess', 'describe', 'ransac'}
    kiss = methods['kiss-matcher']
    assert set(kiss['stages']) >= {'preprocess', 'describe', 'match', 'ransac', 'total'}
    assert kiss['peak_rss_mb'] >= kiss['rss_after_load_mb'] > 0


def test_sweeps_and_report(bench_results):
    random = bench_results['methods']['random']
    assert list(random['points_sweep']) == ['2000'] and list(random['k_sweep']) == [
        '32']  # fmt: skip
    assert 'points_sweep' not in bench_results['methods']['iss+fpfh']
    report = format_report(bench_results)
    assert '| iss+fpfh |' in report and 'x first' in report and 'vs input points' in report
    for name in ('random', 'iss+fpfh', 'kiss-matcher'):
        assert bench_results['methods'][name]['wide_stages']['total']['wall_ms'] > 0
    assert report.count('| kiss-matcher |') == 2 and 'Wide baseline (' in report


def test_missing_scan_is_exit_code_2(capsys):
    assert bench_main(['--target', '/nonexistent.bin']) == 2
    assert 'scan not found' in capsys.readouterr().err
    assert bench_main(['--wide', 'only_one.bin']) == 2
    assert 'TARGET.bin,SOURCE.bin' in capsys.readouterr().err
