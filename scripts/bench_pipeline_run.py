"""Time ``Pipeline.run`` on one scan: the median of N runs after a warm-up, as one JSON line.

    .venv/bin/python scripts/bench_pipeline_run.py [--detector skd] [--precision auto|fp32|bf16|-]
        [--runs 20] [--scan ../shared/data/kitti00/000000.bin]

A bench, not a test. ``--precision -`` leaves the field out of the config (for code from before
the field existed, run with ``PYTHONPATH=<that checkout>``); the JSON names the code it ran.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

import skd_ros
from skd_ros.pipeline import Pipeline, PipelineConfig

SCAN = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'kitti00' / '000000.bin'


def main(argv: list[str] | None = None) -> int:
    """Parse, time and print."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument('--detector', default='skd')
    p.add_argument('--precision', default='auto')
    p.add_argument('--runs', type=int, default=20)
    p.add_argument('--scan', type=Path, default=SCAN)
    p.add_argument('--num-candidates', type=int, default=None)
    p.add_argument('--featnet-weights', default=None, help='default: shipped')
    p.add_argument('--skd-weights', default=None, help='default: shipped')
    p.add_argument('--skd-fast-weights', default=None, help='default: shipped')
    args = p.parse_args(argv)
    if not args.scan.is_file():
        print(f'bench_pipeline_run: {args.scan}: no such scan', file=sys.stderr)
        return 2
    points = np.fromfile(args.scan, np.float32).reshape(-1, 4)[:, :3]
    fields = {'detector': args.detector}
    if args.precision != '-':
        fields['precision'] = args.precision
    for name in ('num_candidates', 'featnet_weights', 'skd_weights', 'skd_fast_weights'):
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
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
