"""Time ``Pipeline.run`` on one scan: the median of N runs after a warm-up, as one JSON line.

    .venv/bin/python scripts/bench_pipeline_run.py [--detector skd_fast] [--threads 2]
        [--precision auto|fp32|bf16|-] [--runs 20] [--scan ../shared/data/kitti00/000000.bin]
        [--describe-samples N] [--describe-radii M [M ...]] [--paced-seconds 300 --rate 10]

A bench, not a test. With the default detector (skd_fast) ``substages_median_ms`` times each
step of a scan alone on the same scan (crop + voxel grid, shape features, the student's MLP,
grid NMS, ball query, 3DFeat-Net orientation + descriptor, then the ball query and descriptor of
each further ball of ``describe_radii``), N runs each. ``--paced-seconds``
then runs the scan at ``--rate`` Hz for that long and reports the median per 30 s window
(whether a long stream slows the pipeline itself). ``--precision -``
leaves the field out of the config (for code from before
the field existed, run with ``PYTHONPATH=<that checkout>``); the JSON names the code it ran.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

import skd_ros
from skd_ros.nn.featnet_infer import infer
from skd_ros.nn.ops import ball_query, grid_nms
from skd_ros.nn.skd_fast_net import shape_features
from skd_ros.pipeline import Pipeline, PipelineConfig

SCAN = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'kitti00' / '000000.bin'


def main(argv: list[str] | None = None) -> int:
    """Parse, time and print."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument('--detector', default='skd_fast')
    p.add_argument('--threads', type=int, default=None, help='torch threads (default: torch)')
    p.add_argument('--precision', default='auto')
    p.add_argument('--runs', type=int, default=20)
    p.add_argument('--scan', type=Path, default=SCAN)
    p.add_argument('--num-candidates', type=int, default=None)
    p.add_argument('--describe-samples', type=int, default=None, help="default: the pipeline's")
    p.add_argument(
        '--describe-radii', type=float, nargs='+', default=None, help="default: the pipeline's"
    )
    p.add_argument('--paced-seconds', type=float, default=0.0)
    p.add_argument('--rate', type=float, default=10.0, help='Hz, with --paced-seconds')
    p.add_argument('--featnet-weights', default=None, help='default: shipped')
    p.add_argument('--skd-weights', default=None, help='default: shipped')
    p.add_argument('--skd-fast-weights', default=None, help='default: shipped')
    args = p.parse_args(argv)
    if not args.scan.is_file():
        print(f'bench_pipeline_run: {args.scan}: no such scan', file=sys.stderr)
        return 2
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    points = np.fromfile(args.scan, np.float32).reshape(-1, 4)[:, :3]
    fields = {'detector': args.detector}
    if args.precision != '-':
        fields['precision'] = args.precision
    if args.describe_radii is not None:
        fields['describe_radii'] = tuple(args.describe_radii)
    for name in (
        'num_candidates',
        'describe_samples',
        'featnet_weights',
        'skd_weights',
        'skd_fast_weights',
    ):
        if getattr(args, name) is not None:
            fields[name] = getattr(args, name)
    pipeline = Pipeline(PipelineConfig(**fields))
    pipeline.run(points)  # warm-up
    load = os.getloadavg()[0]
    wall, cpu, stages = [], [], []
    for _ in range(args.runs):
        start, start_cpu = time.perf_counter(), time.process_time()
        keypoints = pipeline.run(points)
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
        stages.append(keypoints.timings_ms)
    result = {
        'code': str(Path(skd_ros.__file__).resolve().parents[1]),
        **fields,
        'threads': torch.get_num_threads(),
        'median_ms': round(float(np.median(wall)), 1),
        'min_ms': round(min(wall), 1),
        'p90_ms': round(float(np.percentile(wall, 90)), 1),
        'cpu_median_ms': round(float(np.median(cpu)), 1),
        'stages_median_ms': {
            k: round(float(np.median([s[k] for s in stages])), 1) for k in stages[0]
        },
        'load_average': [round(load, 2), round(os.getloadavg()[0], 2)],
    }
    if args.detector == 'skd_fast':
        result['substages_median_ms'] = substages(pipeline, points, args.runs)
    if args.paced_seconds > 0:
        result['paced_median_ms_per_30s'] = paced(pipeline, points, args.paced_seconds, args.rate)
    print(json.dumps(result))
    return 0


def paced(pipeline: Pipeline, points: np.ndarray, seconds: float, rate: float) -> list[float]:
    """Median ms of ``Pipeline.run`` per 30 s window, one run every 1 / ``rate`` s."""
    start, times, n = time.monotonic(), [], 0
    while time.monotonic() - start < seconds:
        begin = time.perf_counter()
        pipeline.run(points)
        times.append((time.monotonic() - start, (time.perf_counter() - begin) * 1e3))
        n += 1
        time.sleep(max(0.0, start + n / rate - time.monotonic()))
    window = np.array([t // 30 for t, _ in times])
    ms = np.array([m for _, m in times])
    return [round(float(np.median(ms[window == w])), 1) for w in np.unique(window)]


def substages(pipeline: Pipeline, points: np.ndarray, runs: int) -> dict[str, float]:
    """Median ms of each step of an skd_fast scan, each run alone ``runs`` times."""
    detector, model, k = pipeline.detector, pipeline.describer, pipeline.config.num_keypoints
    cloud = torch.from_numpy(pipeline.preprocess(points)[0])
    features = shape_features(cloud, detector.net.config.scales)
    with torch.no_grad():
        prob = torch.sigmoid(detector.net(features))
    centers = cloud[grid_nms(cloud, prob, pipeline.config.nms_cell)[:k]]
    samples = pipeline.config.describe_samples
    queried = max(model.config.num_samples, samples)  # as infer: detection's count at least
    with torch.inference_mode():
        steps = {
            'crop + voxel grid': lambda: pipeline.preprocess(points),
            'shape features': lambda: shape_features(cloud, detector.net.config.scales),
            'student MLP': lambda: detector.net(features),
            'grid NMS': lambda: grid_nms(cloud, prob, pipeline.config.nms_cell),
            'ball query': lambda: ball_query(
                cloud[None], centers[None], model.config.radius, queried
            ),
            '3DFeat-Net': lambda: infer(
                model, cloud, centers, dtype=detector.dtype, num_samples=samples
            ),
        }
        orientation = infer(model, cloud, centers, dtype=detector.dtype, describe=False)
        for radius in pipeline.config.describe_radii:
            if radius == model.config.radius:
                continue
            steps[f'ball query, {radius:g} m'] = partial(
                ball_query, cloud[None], centers[None], radius, samples
            )
            steps[f'3DFeat-Net descriptor, {radius:g} m'] = partial(
                infer, model, cloud, centers, dtype=detector.dtype, num_samples=samples,
                orientation=orientation['orientation'], radius=radius,
            )  # fmt: skip
        out = {}
        for name, step in steps.items():
            step()
            times = []
            for _ in range(runs):
                start = time.perf_counter()
                step()
                times.append((time.perf_counter() - start) * 1e3)
            out[name] = round(float(np.median(times)), 1)
    return out


if __name__ == '__main__':
    sys.exit(main())
