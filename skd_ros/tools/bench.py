"""skd_bench: per-stage latency and peak memory of every pipeline on the same scans, one run.

    skd_bench [--target 000000.bin --source 000001.bin] [--wide TARGET.bin,SOURCE.bin | none]
        [--detectors skd_fast,skd,featnet,elf,iss,random]
        [--num-keypoints 512] [--points 10000,30000,60000,90000,130000] [--k-sweep 128,...]
        [--repeats 3] [--device cpu|cuda] [--json OUT.json]

Pipelines: each detector + 3DFeat-Net descriptors (the node's ``Pipeline``); ``iss+fpfh`` (Open3D
ISS keypoints, Open3D FPFH of the preprocessed cloud at them, the same matching and RANSAC); and
``fpfh`` (FPFH only, the classical Open3D global registration: voxel grid, normals, FPFH at
every point, ``registration_ransac_based_on_feature_matching``); ``kiss-matcher`` (KISS-Matcher
on the raw scans, voxel 0.3 m; the pair's wall and CPU time split in the proportions of its
own stage timers). Stages: preprocess, detect, describe, match (the product's: mutual nearest
neighbours), RANSAC; the median of
``--repeats`` runs after one warm-up (sweeps: one run each, in the warm process), wall and CPU time
(``time.process_time``: the CPU may be shared; the load average is printed beside every timing).
Each pipeline runs in its own subprocess, so its peak RSS (and CUDA peak) is its own. Scaling:
the default (``skd_fast``) pipeline and ``iss+fpfh`` on 10k-130k input points (scan pair
merged, then subsampled) and over K. Ratios are printed against the first detector. Wide
baseline: the same stages on a second pair taken far apart (``--wide``; default the kitti00_wide
scans 000000 and 000006, 11.7 m apart, where relocalisation and loop closure match), measured
in the same processes.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[3] / 'shared' / 'data' / 'kitti00'
WIDE_DATA = DATA.parent / 'kitti00_wide'
WIDE_PAIR = f'{WIDE_DATA / "000000.bin"},{WIDE_DATA / "000006.bin"}'
STAGES = ('preprocess', 'detect', 'describe', 'match', 'ransac')
FPFH_ONLY = 'fpfh'
ISS_FPFH = 'iss+fpfh'
KISS_MATCHER = 'kiss-matcher'


def parser() -> argparse.ArgumentParser:
    """Build the command line (see the module docstring)."""
    p = argparse.ArgumentParser(
        prog='skd_bench', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument('--target', default=str(DATA / '000000.bin'), help='KITTI .bin scan')
    p.add_argument('--source', default=str(DATA / '000001.bin'), help='KITTI .bin scan')
    p.add_argument('--detectors', default='skd_fast,skd,featnet,elf,iss,random')
    p.add_argument(
        '--wide',
        default=WIDE_PAIR if WIDE_DATA.is_dir() else 'none',
        help="TARGET.bin,SOURCE.bin taken far apart, or 'none' (default: kitti00_wide 0 and 6)",
    )
    p.add_argument('--num-keypoints', type=int, default=512)
    p.add_argument('--points', default='10000,30000,60000,90000,130000')
    p.add_argument('--k-sweep', default='128,256,512,1024')
    p.add_argument(
        '--scaling', default=f'skd_fast,{ISS_FPFH}', help="pipelines to sweep, or 'none'"
    )
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--device', default='cpu')
    p.add_argument('--json', default=None, help='also write the results here')
    p.add_argument('--worker', default=None, help=argparse.SUPPRESS)  # one pipeline, JSON out
    return p


# -- one pipeline, in its own process ----------------------------------------------------------


def timed(fn: Callable[[], object]) -> tuple[object, float, float]:
    """Run ``fn``; return its value, wall ms and CPU ms (this process, all threads)."""
    wall, cpu = time.perf_counter(), time.process_time()
    value = fn()
    _sync()
    return value, (time.perf_counter() - wall) * 1e3, (time.process_time() - cpu) * 1e3


def make_runner(method: str, k: int, device: str) -> Callable[[np.ndarray, np.ndarray], dict]:
    """Return a function (target, source points) -> {stage: (wall ms, cpu ms)}."""
    from skd_ros.evaluation import fpfh_features
    from skd_ros.pipeline import Pipeline, PipelineConfig
    from skd_ros.registration import PRODUCT_MUTUAL, RansacConfig, match_descriptors, ransac

    if method == FPFH_ONLY:
        return _fpfh_only_runner()
    if method == KISS_MATCHER:
        return _kiss_matcher_runner()
    detector = 'iss' if method == ISS_FPFH else method
    pipeline = Pipeline(PipelineConfig(detector=detector, device=device))
    ransac_config = RansacConfig()

    def keypoints(points: np.ndarray, t: dict) -> tuple[np.ndarray, np.ndarray]:
        (cloud, rows), *ms = timed(lambda: pipeline.preprocess(points))
        _add(t, 'preprocess', ms)
        if method != ISS_FPFH:
            found, wall, cpu = timed(lambda: pipeline.run_preprocessed(cloud, rows, k))
            share = found.timings_ms['detect'] / max(wall, 1e-9)  # split CPU by wall share
            _add(t, 'detect', (found.timings_ms['detect'], cpu * share))
            _add(t, 'describe', (wall - found.timings_ms['detect'], cpu * (1 - share)))
            return found.xyz, found.descriptor
        import torch

        tensor = torch.from_numpy(cloud)
        selection, *ms = timed(lambda: pipeline.detector.select(tensor, pipeline.model, k))
        _add(t, 'detect', ms)
        index = selection.index.numpy()
        features, *ms = timed(lambda: fpfh_features(cloud, 2.0, 100, 1.0)[index])
        _add(t, 'describe', ms)
        return cloud[index], features

    def run(target: np.ndarray, source: np.ndarray) -> dict:
        t: dict = {}
        target_xyz, target_desc = keypoints(target, t)
        source_xyz, source_desc = keypoints(source, t)
        matches, *ms = timed(
            lambda: match_descriptors(target_desc, source_desc, mutual=PRODUCT_MUTUAL)
        )
        _add(t, 'match', ms)
        _, *ms = timed(
            lambda: ransac(source_xyz[matches[:, 1]], target_xyz[matches[:, 0]], ransac_config)
        )
        _add(t, 'ransac', ms)
        return t

    return run


def _fpfh_only_runner() -> Callable[[np.ndarray, np.ndarray], dict]:
    """Open3D's global registration: its tutorial's pipeline and checkers, 0.2 m voxels."""
    import open3d as o3d

    reg = o3d.pipelines.registration

    def prepare(points: np.ndarray, t: dict) -> tuple[object, object]:
        def down() -> object:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
            cloud = cloud.voxel_down_sample(0.2)
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(1.0, 30))
            cloud.orient_normals_towards_camera_location(np.zeros(3))  # as evaluation.py
            return cloud

        cloud, *ms = timed(down)
        _add(t, 'preprocess', ms)
        feature, *ms = timed(
            lambda: reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(2.0, 100))
        )
        _add(t, 'describe', ms)
        return cloud, feature

    def run(target: np.ndarray, source: np.ndarray) -> dict:
        t: dict = {}
        target_cloud, target_feature = prepare(target, t)
        source_cloud, source_feature = prepare(source, t)
        _, *ms = timed(
            lambda: reg.registration_ransac_based_on_feature_matching(
                source_cloud, target_cloud, source_feature, target_feature, False, 1.0,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                 reg.CorrespondenceCheckerBasedOnDistance(1.0)],
                reg.RANSACConvergenceCriteria(10_000, 0.99),
            )
        )  # fmt: skip
        _add(t, 'ransac', ms)  # matching happens inside Open3D's RANSAC
        return t

    return run


def _kiss_matcher_runner() -> Callable[[np.ndarray, np.ndarray], dict]:
    """KISS-Matcher on the raw scans: wall and CPU split in the proportions of its stage timers.

    Its timers are not our wall clock (they sum to more than the measured wall time under
    load), so only their proportions are used.
    """
    from skd_ros.kiss import kiss_matcher_pair

    def run(target: np.ndarray, source: np.ndarray) -> dict:
        result = kiss_matcher_pair(target, source)
        timers = result.stages_ms
        scale = 1.0 / max(sum(timers.values()), 1e-9)
        return {
            stage: (result.wall_ms * ms * scale, result.cpu_ms * ms * scale)
            for stage, ms in timers.items()
        }

    return run


def measure(
    run: Callable, target: np.ndarray, source: np.ndarray, repeats: int, warm_up: bool = True
) -> dict:
    """Warm up once, then the median over ``repeats`` of each stage (ms), with load averages.

    The sweeps run in a process that is already warm (torch, Open3D), so they skip it.
    """
    if warm_up:
        run(target, source)
    load_before = os.getloadavg()[0]
    samples = [run(target, source) for _ in range(repeats)]
    out = {}
    for stage in STAGES:
        if stage in samples[0]:
            wall = [s[stage][0] for s in samples]
            cpu = [s[stage][1] for s in samples]
            out[stage] = {'wall_ms': float(np.median(wall)), 'cpu_ms': float(np.median(cpu))}
    out['total'] = {key: float(sum(v[key] for v in out.values())) for key in ('wall_ms', 'cpu_ms')}
    out['load_average'] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    return out


def worker(args: argparse.Namespace) -> dict:
    """Measure one pipeline (``args.worker``): the main pair, then the sweeps; JSON-able."""
    from skd_ros.datasets.kitti import read_bin

    target = read_bin(args.target, 'kitti')[0]
    source = read_bin(args.source, 'kitti')[0]
    base_rss = _rss_mb()
    run = make_runner(args.worker, args.num_keypoints, args.device)
    result = {
        'method': args.worker,
        'input_points': [len(target), len(source)],
        'stages': measure(run, target, source, args.repeats),
        'rss_after_load_mb': base_rss,
        'peak_rss_mb': _rss_mb(),
    }
    if args.wide != 'none':
        far_target, far_source = (read_bin(path, 'kitti')[0] for path in args.wide.split(','))
        result['wide_stages'] = measure(run, far_target, far_source, args.repeats)
    if args.device.startswith('cuda'):
        import torch

        result['cuda_peak_mb'] = torch.cuda.max_memory_allocated() / 2**20
    scaling = [] if args.scaling == 'none' else args.scaling.split(',')
    if args.worker in scaling:
        pool = np.concatenate([target, source])  # ~250k points of one street
        rng = np.random.default_rng(0)
        result['points_sweep'] = {}
        for n in [int(x) for x in args.points.split(',')]:
            a = pool[rng.choice(len(pool), min(n, len(pool)), replace=False)]
            b = pool[rng.choice(len(pool), min(n, len(pool)), replace=False)]
            result['points_sweep'][str(n)] = measure(run, a, b, 1, warm_up=False)
        result['k_sweep'] = {}
        for k in [int(x) for x in args.k_sweep.split(',')]:
            sweep_run = make_runner(args.worker, k, args.device)
            result['k_sweep'][str(k)] = measure(sweep_run, target, source, 1, warm_up=False)
    return result


# -- the driver ---------------------------------------------------------------------------------


def run_all(args: argparse.Namespace) -> dict:
    """Run every pipeline in a subprocess, one after the other; collect their JSON."""
    methods = [m for m in args.detectors.split(',') if m] + [ISS_FPFH, KISS_MATCHER, FPFH_ONLY]
    out = {
        'machine': {
            'cpus': os.cpu_count(),
            'host': os.uname().nodename,
            'load_average_start': list(os.getloadavg()),
        },  # fmt: skip
        'command': ' '.join(['skd_bench', *sys.argv[1:]]),
        'wide': args.wide,
        'num_keypoints': args.num_keypoints,
        'device': args.device,
        'methods': {},
    }
    base = [sys.executable, '-m', 'skd_ros.tools.bench']
    passed = ['--target', args.target, '--source', args.source, '--num-keypoints',
              str(args.num_keypoints), '--points', args.points, '--k-sweep', args.k_sweep,
              '--scaling', args.scaling, '--repeats', str(args.repeats),
              '--device', args.device, '--wide', args.wide]  # fmt: skip
    for method in methods:
        print(f'skd_bench: {method} ...', file=sys.stderr, flush=True)
        done = subprocess.run(
            [*base, *passed, '--worker', method], capture_output=True, text=True, check=False
        )
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ['no output'])[-1]
            out['methods'][method] = {'error': last}
            print(f'skd_bench: {method} failed: {last}', file=sys.stderr)
            continue
        out['methods'][method] = json.loads(done.stdout.strip().splitlines()[-1])
    out['machine']['load_average_end'] = list(os.getloadavg())
    return out


def format_report(results: dict) -> str:
    """Markdown tables: stages per pipeline with ratios, then the sweeps."""
    methods = {m: r for m, r in results['methods'].items() if 'error' not in r}
    if not methods:
        return 'no pipeline ran\n'
    first = next(iter(methods.values()))['stages']['total']['wall_ms']
    k = results['num_keypoints']
    lines = [
        f'Two scans per run (target + source), K = {k}, median ms (wall / CPU). '
        f'{results["machine"]["cpus"]} CPUs, device {results["device"]}.',
        '',
        *_stage_table(methods, 'stages', first),
    ]
    wide = {m: r for m, r in methods.items() if 'wide_stages' in r}
    if wide:
        wide_first = next(iter(wide.values()))['wide_stages']['total']['wall_ms']
        lines += ['', f'Wide baseline ({results["wide"]}): the same stages on a pair taken far '
                  'apart, in the same processes.', '',
                  *_stage_table(wide, 'wide_stages', wide_first)]  # fmt: skip
    for method, r in methods.items():
        for sweep, label in (('points_sweep', 'input points'), ('k_sweep', 'K')):
            if sweep not in r:
                continue
            lines += ['', f'{method}: total wall / CPU ms per pair vs {label}', '',
                      f'| {label} | wall ms | CPU ms | load avg |',
                      '|---|---|---|---|']  # fmt: skip
            for x, m in r[sweep].items():
                t = m['total']
                lines.append(
                    f'| {x} | {t["wall_ms"]:.0f} | {t["cpu_ms"]:.0f} | {m["load_average"]} |'
                )
    errors = {m: r['error'] for m, r in results['methods'].items() if 'error' in r}
    lines += [f'\n{m} failed: {e}' for m, e in errors.items()]
    return '\n'.join(lines) + '\n'


def _stage_table(methods: dict, key: str, first: float) -> list[str]:
    """Markdown rows of the stages in ``key`` of each pipeline, with the ratio to ``first``."""
    lines = [
        '| pipeline | ' + ' | '.join(STAGES) + ' | total | x first | peak RSS MB | load avg |',
        '|---' * (len(STAGES) + 5) + '|',
    ]
    for method, r in methods.items():
        s = r[key]
        cells = [
            f'{s[x]["wall_ms"]:.0f} / {s[x]["cpu_ms"]:.0f}' if x in s else '-' for x in STAGES
        ]
        lines.append(
            f'| {method} | ' + ' | '.join(cells) + f' | {s["total"]["wall_ms"]:.0f} / '
            f'{s["total"]["cpu_ms"]:.0f} | {s["total"]["wall_ms"] / first:.2f} | '
            f'{r["peak_rss_mb"]:.0f} | {s["load_average"]} |'
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    """Entry point: the driver, or (``--worker``) one pipeline printing one JSON line."""
    args = parser().parse_args(argv)
    wide = [] if args.wide == 'none' else args.wide.split(',')
    if len(wide) not in (0, 2):
        print(f"skd_bench: error: --wide {args.wide!r}: expected TARGET.bin,SOURCE.bin or 'none'",
              file=sys.stderr)  # fmt: skip
        return 2
    for path in (args.target, args.source, *wide):
        if not Path(path).is_file():
            print(f'skd_bench: error: {path}: scan not found', file=sys.stderr)
            return 2
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    results = run_all(args)
    print(format_report(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + '\n')
    return 0


def _add(t: dict, stage: str, ms: tuple[float, float] | list[float]) -> None:
    wall, cpu = t.get(stage, (0.0, 0.0))
    t[stage] = (wall + ms[0], cpu + ms[1])


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _sync() -> None:
    if 'torch' in sys.modules and sys.modules['torch'].cuda.is_initialized():
        sys.modules['torch'].cuda.synchronize()


if __name__ == '__main__':
    raise SystemExit(main())
