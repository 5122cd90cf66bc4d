"""Scan statistics, simulated next to real KITTI, and the side-by-side top-down picture.

The same estimators run on both, so the comparison is fair:
- rings: scan-line breaks. Scans stored ring by ring (KITTI, and this simulator) sweep the
  azimuth once per ring; a new ring starts where the azimuth, taken in [0, 360), falls back by
  more than 180 deg. Breaks closer than `min_ring_points` are noise at the seam and are merged.
  (Clustering elevation angles does not work on KITTI: within one ring the elevation spreads by
  0.3-0.7 deg std, more than the 0.33-0.5 deg between beams, so neighbouring rings merge.)
- ground: 2 m x 2 m cells; a point is ground if it lies within 0.25 m of its cell's lowest
  point and that lowest point is no higher than 0.5 m + 3 % of its distance above the road
  under the sensor (z = -mount height). For simulated scans the true label fraction is
  reported too, to show how well the estimator does.

From the project root:
  python -m skd_ros.sim.stats --kitti ../shared/data/kitti00 --figure docs/images/sim_vs_kitti.png
"""

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skd_ros.sim.config import SequenceConfig
from skd_ros.sim.mesh import GROUND_LABELS
from skd_ros.sim.sequence import Sequence

RANGE_EDGES_M = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, 120.0)


def ring_count(xyz: np.ndarray, min_ring_points: int = 200) -> int:
    """Estimate the number of rings of a ring-by-ring ordered scan from scan-line breaks."""
    azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) % 360.0
    breaks = np.flatnonzero(np.diff(azimuth) < -180.0)
    if len(breaks) == 0:
        return 1
    gaps = np.diff(np.concatenate([[-min_ring_points], breaks]))
    return int((gaps >= min_ring_points).sum()) + 1


def ground_mask(xyz: np.ndarray, mount_height: float = 1.73, cell_m: float = 2.0) -> np.ndarray:
    """Mark ground points with the lowest-point-per-cell rule of the module docstring."""
    cells = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    lowest = np.full(inverse.max() + 1, np.inf)
    np.minimum.at(lowest, inverse, xyz[:, 2])
    distance = np.linalg.norm(xyz[:, :2], axis=1)
    floor_ok = lowest[inverse] <= -mount_height + 0.5 + 0.03 * distance
    return floor_ok & (xyz[:, 2] - lowest[inverse] < 0.25)


@dataclass(frozen=True)
class ScanStats:
    """Statistics of one scan (see the module docstring for the estimators)."""

    points: int
    rings: int
    ground_fraction: float
    range_fractions: tuple[float, ...]
    median_range_m: float
    mean_intensity: float


def scan_stats(xyz: np.ndarray, intensity: np.ndarray) -> ScanStats:
    """Compute `ScanStats` of one scan: (N, 3) points, (N,) intensity."""
    distance = np.linalg.norm(xyz, axis=1)
    hist, _ = np.histogram(distance, bins=RANGE_EDGES_M)
    return ScanStats(
        points=len(xyz),
        rings=ring_count(xyz),
        ground_fraction=float(ground_mask(xyz).mean()),
        range_fractions=tuple(float(v) for v in hist / max(1, len(xyz))),
        median_range_m=float(np.median(distance)),
        mean_intensity=float(np.mean(intensity)),
    )


def kitti_scans(folder: Path) -> list[np.ndarray]:
    """Read every `*.bin` of a KITTI folder as (N, 4) float32 (x, y, z, reflectance)."""
    files = sorted(Path(folder).glob('*.bin')) or sorted(Path(folder).glob('velodyne/*.bin'))
    if not files:
        raise FileNotFoundError(f'{folder}: no .bin scans found')
    return [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]


def _summary(stats: list[ScanStats]) -> dict[str, str]:
    def col(name):
        return np.array([getattr(s, name) for s in stats], dtype=np.float64)

    pts = col('points')
    fractions = np.array([s.range_fractions for s in stats]).mean(0)
    out = {
        'scans': f'{len(stats)}',
        'points per scan (mean, min-max)': f'{pts.mean():.0f} ({pts.min():.0f}-{pts.max():.0f})',
        'rings (scan-line breaks)': ', '.join(
            str(v) for v in sorted(set(col('rings').astype(int)))
        ),
        'ground fraction (estimator)': f'{col("ground_fraction").mean():.3f}',
        'median range (m)': f'{col("median_range_m").mean():.1f}',
        'mean intensity': f'{col("mean_intensity").mean():.3f}',
    }
    for k in range(len(RANGE_EDGES_M) - 1):
        out[f'range {RANGE_EDGES_M[k]:.0f}-{RANGE_EDGES_M[k + 1]:.0f} m'] = f'{fractions[k]:.3f}'
    return out


def compare(kitti_folder: Path, config: SequenceConfig) -> tuple[str, np.ndarray, np.ndarray]:
    """Return the markdown table, one simulated and one KITTI scan (N x 4) for the picture."""
    real = kitti_scans(kitti_folder)
    real_stats = [scan_stats(s[:, :3], s[:, 3]) for s in real]
    sim_scans, sim_stats, label_ground = [], [], []
    for frame in Sequence(config):
        p = frame.scan.points
        xyz = frame.scan.xyz
        sim_scans.append(np.column_stack([xyz, p['intensity']]))
        sim_stats.append(scan_stats(xyz, p['intensity']))
        label_ground.append(np.isin(frame.scan.labels, GROUND_LABELS).mean())
    rows = [(k, v, _summary(real_stats)[k]) for k, v in _summary(sim_stats).items()]
    rows.append(('ground fraction (true labels)', f'{np.mean(label_ground):.3f}', 'n/a'))
    rows.append(('rings (true ring field)', str(len(np.unique(p['ring']))), 'n/a'))
    name = f'simulated ({config.sensor}, {config.world}, seed {config.seed})'
    lines = [f'| statistic | {name} | KITTI 00 ({kitti_folder.name}) |', '|---|---|---|']
    lines += [f'| {k} | {a} | {b} |' for k, a, b in rows]
    return '\n'.join(lines), sim_scans[0], real[0]


def plot(sim: np.ndarray, real: np.ndarray, path: Path, extent_m: float = 50.0) -> None:
    """Save top-down views (coloured by height) of a simulated and a real scan side by side."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 5), dpi=80)
    for ax, scan, title in (
        (axes[0], sim, 'simulated HDL-64 (urban)'),
        (axes[1], real, 'KITTI 00'),
    ):
        keep = np.all(np.abs(scan[:, :2]) < extent_m, axis=1)
        ax.scatter(scan[keep, 0], scan[keep, 1], c=np.clip(scan[keep, 2], -2.5, 3.0), s=0.05,
                   cmap='viridis', linewidths=0, rasterized=True)  # fmt: skip
        ax.set(title=title, xlim=(-extent_m, extent_m), ylim=(-extent_m, extent_m), aspect='equal')
        ax.set_xlabel('x forward (m)')
    axes[0].set_ylabel('y left (m)')
    for scan, label in ((sim, 'simulated'), (real, 'KITTI')):
        axes[2].hist(np.linalg.norm(scan[:, :3], axis=1), bins=np.arange(0, 121, 2.0),
                     histtype='step', density=True, label=label)  # fmt: skip
    axes[2].set(title='range histogram', xlabel='range (m)', ylabel='density', yscale='log')
    axes[2].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Print the comparison table (markdown) and optionally save the picture."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--kitti', type=Path, required=True, help='folder of KITTI .bin scans')
    parser.add_argument('--scans', type=int, default=20, help='simulated scans (default 20)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--world', default='urban')
    parser.add_argument('--figure', type=Path, help='write the side-by-side PNG here')
    args = parser.parse_args(argv)
    config = SequenceConfig(seed=args.seed, n_scans=args.scans, world=args.world)
    table, sim, real = compare(args.kitti, config)
    print(table)
    if args.figure is not None:
        plot(sim, real, args.figure)


if __name__ == '__main__':
    main()
