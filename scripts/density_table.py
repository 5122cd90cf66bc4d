"""Does the input's density move the keypoints? One markdown table per detector, on stdout.

    .venv/bin/python scripts/density_table.py [--data ../shared/data/real_scans] [--k 512]
        [--scan SCAN.bin ...] [--skd-fast-weights FILE]

Each scan of ``real_scans/manifest.tsv`` (one per sensor kind) is given to the pipeline raw,
voxelised at 0.3 and 0.5 m (grid averages: ``skd_ros.nn.ops.voxel_downsample``), and randomly
thinned to 30 % of its points. Per variant: the keypoints' range quartiles beside the raw
scan's, and the repeatability of the raw scan's keypoints in the variant's (``metrics.
repeatability``, 0.5 m, same frame). The reference is the raw scan against itself moved by
0.1 m (another voxel grid): a detector "keeps its repeatability" when a variant reaches
>= 80 % of that reference. ``--scan`` replaces the manifest's scans by KITTI-layout ``.bin``
files (x, y, z, intensity float32), e.g. validation scans for choosing a student.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import torch

from skd_ros.metrics import repeatability
from skd_ros.nn.ops import voxel_downsample
from skd_ros.pipeline import Pipeline, PipelineConfig

DETECTORS = ('skd_fast', 'skd', 'featnet', 'random')
SHIFT = np.array([0.1, 0.07, 0.0], dtype=np.float32)


def variants(points: np.ndarray, seed: int = 0) -> dict[str, np.ndarray]:
    """Return the scan voxelised at 0.3 and 0.5 m and thinned at random to 30 %."""
    rng = np.random.default_rng(seed)
    thinned = points[np.sort(rng.choice(len(points), int(0.3 * len(points)), replace=False))]
    return {
        'voxel 0.3 m': voxel_downsample(points, 0.3)[0],
        'voxel 0.5 m': voxel_downsample(points, 0.5)[0],
        'thinned to 30 %': thinned,
    }


def one_per_sensor(root: Path) -> dict[str, np.ndarray]:
    """Read the first scan of each sensor in the manifest: name (sensor) -> xyz (N, 3)."""
    with (root / 'manifest.tsv').open() as f:
        rows = list(csv.DictReader(f, delimiter='\t'))
    scans, seen = {}, set()
    for row in rows:
        if row['sensor'] in seen:
            continue
        seen.add(row['sensor'])
        scans[f'{row["name"]} ({row["sensor"]})'] = read_bin(root / f'{row["name"]}.bin')
    return scans


def read_bin(path: Path) -> np.ndarray:
    """Return the xyz (N, 3) of a KITTI-layout scan file."""
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].copy()


def table(
    detector: str, scans: dict[str, np.ndarray], k: int, skd_fast_weights: str | None = None
) -> list[str]:
    """Markdown rows of one detector: reference, then each variant, means over the scans."""
    config = PipelineConfig(detector=detector, num_keypoints=k, skd_fast_weights=skd_fast_weights)
    pipeline = Pipeline(config.validate())
    rows: dict[str, list[np.ndarray]] = {}
    for points in scans.values():
        raw = pipeline.run(points).xyz
        inputs = {'raw, moved 0.1 m (reference)': pipeline.run(points + SHIFT).xyz - SHIFT}
        inputs |= {name: pipeline.run(cloud).xyz for name, cloud in variants(points).items()}
        for name, found in inputs.items():
            rep = repeatability(raw, found, np.eye(4))
            rows.setdefault(name, []).append(
                np.r_[_range_quartiles(raw), _range_quartiles(found), rep]
            )
    reference = np.mean([r[-1] for r in rows['raw, moved 0.1 m (reference)']])
    lines = [
        f'**{detector}** (K = {k}, {len(scans)} scans; range quartiles: means over the scans)',
        '',
        '| input | keypoint range quartiles 25 / 50 / 75 %, raw -> input (m) | '
        'repeatability vs raw | of the reference |',
        '|---|---|---|---|',
    ]
    for name, values in rows.items():
        *quartiles, rep = np.mean(values, axis=0)
        ranges = f'{_metres(quartiles[:3])} -> {_metres(quartiles[3:])}'
        lines.append(f'| {name} | {ranges} | {rep:.3f} | {rep / max(reference, 1e-9):.0%} |')
    return lines + ['']


def _range_quartiles(xyz: np.ndarray) -> np.ndarray:
    return np.quantile(np.linalg.norm(xyz, axis=1), [0.25, 0.5, 0.75])


def _metres(quartiles: np.ndarray) -> str:
    return ' / '.join(f'{q:.1f}' for q in quartiles)


def main(argv: list[str] | None = None) -> int:
    """Print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--data', type=Path, default=Path('../shared/data/real_scans'))
    ap.add_argument('--k', type=int, default=512)
    ap.add_argument('--detectors', default=','.join(DETECTORS))
    ap.add_argument('--scan', type=Path, action='append', help='a .bin scan (instead of --data)')
    ap.add_argument('--skd-fast-weights', help='skd_fast student weights (default: shipped)')
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    scans = {str(p): read_bin(p) for p in args.scan} if args.scan else one_per_sensor(args.data)
    for detector in args.detectors.split(','):
        print('\n'.join(table(detector, scans, args.k, args.skd_fast_weights)), flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
