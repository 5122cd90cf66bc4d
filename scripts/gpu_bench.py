"""The prepared GPU check: SKD and featnet ``Pipeline.run`` per scan and scans/s on CUDA.

    # here: write the scans it needs (simulated, ours to carry; shared/ does not travel)
    .venv/bin/python scripts/gpu_bench.py --write-scans build/gpu_scans
    # on the device machine (its python3 has CUDA PyTorch but no Open3D, rosbags or mcap)
    python3 scripts/gpu_bench.py --scans build/gpu_scans --device cuda --json "$OUT/gpu.json"

Per detector and precision: the median ``Pipeline.run`` time over ``--repeats`` runs of each scan
after a warm-up (stage timings synchronise CUDA), and the throughput of back-to-back runs. Open3D
is only needed on the CPU paths (neighbour search, ISS, FPFH): where it is missing, a stand-in
module lets the CUDA paths import; nothing here calls it. Without numba the CPU kernels step
aside (``skd_ros.nn.kernels.AVAILABLE``) and the torch/numpy paths run: the same results.
``--device cpu`` runs the same on the CPU (how this script is checked without a GPU).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
if importlib.util.find_spec('open3d') is None:  # the GPU image has none; CUDA paths skip it
    sys.modules['open3d'] = types.ModuleType('open3d')

import torch  # noqa: E402

from skd_ros.pipeline import Pipeline, PipelineConfig  # noqa: E402


def parser() -> argparse.ArgumentParser:
    """Build the command line (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument('--scans', type=Path, default=ROOT / 'build' / 'gpu_scans')
    p.add_argument('--write-scans', type=Path, default=None, help='simulate 6 scans there, exit')
    p.add_argument('--device', default='cuda')
    p.add_argument('--detectors', default='skd_fast,skd,featnet')
    p.add_argument('--precisions', default='fp32,bf16')
    p.add_argument('--repeats', type=int, default=20)
    p.add_argument('--json', type=Path, default=None)
    return p


def write_scans(out: Path) -> None:
    """Six consecutive simulated HDL-64 scans (a KITTI folder), seed 7, by ``skd_simulate``."""
    from skd_ros.tools.simulate import main as simulate

    simulate(['--out', str(out), '--scans', '6', '--seed', '7', '--overwrite'])


def bench(pipeline: Pipeline, scans: list[np.ndarray], repeats: int) -> dict:
    """Median per-scan wall time, its stages, and back-to-back throughput."""
    for scan in scans[:2]:
        pipeline.run(scan)  # warm-up: CUDA context, kernels, allocator
    times, stages = [], []
    for _ in range(repeats):
        for scan in scans:
            start = time.perf_counter()
            keypoints = pipeline.run(scan)
            if torch.cuda.is_initialized():
                torch.cuda.synchronize()
            times.append((time.perf_counter() - start) * 1e3)
            stages.append(keypoints.timings_ms)
    start = time.perf_counter()
    for scan in scans * 3:
        pipeline.run(scan)
    rate = 3 * len(scans) / (time.perf_counter() - start)
    return {
        'run_ms_median': round(float(np.median(times)), 2),
        'run_ms_p90': round(float(np.percentile(times, 90)), 2),
        'stages_ms_median': {
            k: round(float(np.median([s[k] for s in stages])), 2) for k in stages[0]
        },
        'scans_per_s': round(rate, 1),
    }


def main(argv: list[str] | None = None) -> int:
    """Run every detector x precision; print (and optionally write) the JSON."""
    args = parser().parse_args(argv)
    if args.write_scans:
        write_scans(args.write_scans)
        return 0
    files = sorted(args.scans.rglob('*.bin'))
    if not files:
        print(f'gpu_bench: no .bin scans in {args.scans} (--write-scans first)', file=sys.stderr)
        return 2
    scans = [np.fromfile(f, np.float32).reshape(-1, 4)[:, :3] for f in files]
    device_name = torch.cuda.get_device_name() if args.device.startswith('cuda') else 'cpu'
    results: dict = {'device': device_name, 'torch': torch.__version__, 'scans': len(scans)}
    for detector in args.detectors.split(','):
        for precision in args.precisions.split(','):
            config = PipelineConfig(detector=detector, device=args.device, precision=precision)
            results[f'{detector}:{precision}'] = bench(Pipeline(config), scans, args.repeats)
            print(detector, precision, results[f'{detector}:{precision}'], flush=True)
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
