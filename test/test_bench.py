"""skd_bench: every pipeline reports every stage it has, with peak memory, on the same scans."""

import json
import time

import numpy as np
import pytest

from skd_ros.tools.bench import STAGES, format_report, measure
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


def test_measure_takes_each_stage_median_and_totals_them():
    # three runs of a pipeline with a preprocess and a RANSAC stage only: (wall ms, CPU ms)
    runs = iter([
        {'ransac': (10.0, 1.0), 'preprocess': (1.0, 4.0)},  # the warm-up run, not counted
        {'ransac': (30.0, 2.0), 'preprocess': (9.0, 6.0)},
        {'ransac': (40.0, 5.0), 'preprocess': (2.0, 9.0)},
        {'ransac': (35.0, 8.0), 'preprocess': (3.0, 7.0)},
    ])  # fmt: skip
    out = measure(lambda target, source: next(runs), None, None, repeats=3)
    assert list(out) == ['preprocess', 'ransac', 'total', 'load_average']  # STAGES order
    assert out['preprocess'] == {'wall_ms': 3.0, 'cpu_ms': 7.0}  # medians, not means
    assert out['ransac'] == {'wall_ms': 35.0, 'cpu_ms': 5.0}
    assert out['total'] == {'wall_ms': 38.0, 'cpu_ms': 12.0}


def test_missing_scan_is_exit_code_2(capsys):
    assert bench_main(['--target', '/nonexistent.bin']) == 2
    assert 'scan not found' in capsys.readouterr().err
    assert bench_main(['--wide', 'only_one.bin']) == 2
    assert 'TARGET.bin,SOURCE.bin' in capsys.readouterr().err
