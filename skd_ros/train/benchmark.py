"""Inference timing of 3DFeat-Net on one real scan: folded channels-last Linear vs 1x1 Conv2d.

    python -m skd_ros.train.benchmark --scan ../shared/data/real_scans/<name>.bin

Prints median milliseconds over ``--repeats`` for ball query, detection (at 4096 and 8192
candidates) and description (512 keypoints), and the same MLP cost with 1x1 ``Conv2d`` layers
(channels-first, the reference's layout) to justify the channels-last choice. Finally the whole
``Pipeline.run`` (default config): median wall ms per stage and median process CPU ms per scan
(CPU time is the steadier measure on a shared machine).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from skd_ros.nn.featnet import DEFAULT_WEIGHTS, FeatNet
from skd_ros.nn.ops import ball_query, voxel_downsample
from skd_ros.pipeline import Pipeline


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times)


def _conv_mlp(channels: list[int]) -> torch.nn.Sequential:
    layers = []
    for a, b in zip(channels[:-1], channels[1:], strict=True):
        layers += [torch.nn.Conv2d(a, b, 1), torch.nn.ReLU()]
    return torch.nn.Sequential(*layers).eval()


def main(argv: list[str] | None = None) -> None:
    """Time the model's stages on ``--scan`` with ``--threads`` torch threads."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--scan', required=True, help='float32 N x 4 .bin scan')
    ap.add_argument('--weights', default=str(DEFAULT_WEIGHTS))
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--repeats', type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    xyz = np.fromfile(args.scan, dtype=np.float32).reshape(-1, 4)[:, :3]
    vox, _ = voxel_downsample(xyz, 0.2)
    pts = torch.from_numpy(vox).unsqueeze(0)
    model = FeatNet.load(args.weights)
    gen = torch.Generator().manual_seed(0)
    print(f'{len(vox)} points after the 0.2 m voxel grid, {args.threads} threads')
    with torch.no_grad():
        for m in (4096, 8192):
            centers = pts[:, torch.randperm(pts.shape[1], generator=gen)[:m]]
            bq = _median_ms(lambda c=centers: ball_query(pts, c, 2.0, 64), args.repeats)
            det = _median_ms(lambda c=centers: model.detect(pts, c), args.repeats)
            x = model.neighbourhoods(pts, centers)
            lin = _median_ms(lambda x=x: model.det_mlp1(x).amax(2), args.repeats)
            conv = _conv_mlp([3, 64, 128, 256])
            xc = x.permute(0, 3, 1, 2).contiguous()
            cnv = _median_ms(lambda xc=xc, conv=conv: conv(xc).amax(3), args.repeats)
            print(
                f'M={m}: ball query {bq:.0f} ms, detect {det:.0f} ms; first detection MLP '
                f'Linear {lin:.0f} ms vs Conv2d {cnv:.0f} ms'
            )
        centers = pts[:, torch.randperm(pts.shape[1], generator=gen)[:512]]
        orient = model.detect(pts, centers)['orientation']
        desc = _median_ms(lambda: model.describe(pts, centers, orient), args.repeats)
        print(f'describe 512 keypoints: {desc:.0f} ms')
    _time_pipeline(np.fromfile(args.scan, dtype=np.float32).reshape(-1, 4), args.repeats)


def _time_pipeline(scan: np.ndarray, repeats: int) -> None:
    """Median per-stage wall ms and whole-run process CPU ms of ``Pipeline.run``."""
    pipeline = Pipeline()
    pipeline.run(scan)  # warm-up
    stages, cpu = [], []
    for _ in range(repeats):
        start = time.process_time()
        stages.append(pipeline.run(scan).timings_ms)
        cpu.append(1000 * (time.process_time() - start))
    wall = {k: round(statistics.median(t[k] for t in stages)) for k in stages[0]}
    print(f'Pipeline.run: wall ms per stage {wall}, CPU {statistics.median(cpu):.0f} ms per scan')


if __name__ == '__main__':
    main()
