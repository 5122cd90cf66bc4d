"""Scan statistics, simulated next to real scans, and the side-by-side top-down picture.

The same estimators run on both, so the comparison is fair:
- rings (scan-line breaks): scans stored ring by ring (KITTI, and this simulator) sweep the
  azimuth once per ring; a new ring starts where the azimuth, taken in [0, 360), falls back by
  more than 180 deg. Breaks closer than `min_ring_points` are noise at the seam and are merged.
  Scans stored column by column (most drivers' order, the real_sequences) give 1.
- rings (elevation peaks): runs of 0.1 deg elevation bins that hold at least 0.1 % of the
  points each; works on sensor-frame scans whose beams are > 0.2 deg apart (the
  real_sequences), not on KITTI: there the elevation within one ring spreads by 0.3-0.7 deg
  std, more than the 0.33-0.5 deg between beams, so neighbouring rings merge. Rings without
  returns (beams into the sky) are not counted.
- vertical field: the 0.1 and 99.9 percentiles of the elevation of the points.
- sensor height: 2 m x 2 m cells 2-15 m away (horizontally); minus the median of their lowest
  points. It is the ground mask's reference, estimated the same way on both sides.
- ground: a point is ground if it lies within 0.25 m of its cell's lowest point and that
  lowest point is no higher than 0.5 m + 3 % of its distance above the estimated ground under
  the sensor. For simulated scans the true label fraction is reported too.
- motion (where the real data has poses): per scan-to-scan step, the translation and rotation,
  and the spread (std) of roll and pitch of every pose relative to the first.

From the project root (the simulator table of docs/benchmarks.md):
  python -m skd_ros.sim.stats --real ../shared/data/kitti00 --figure docs/images/sim_vs_kitti.png
and, e.g., a simulated handheld XT-32 indoors against the real handheld sequence:
  python -m skd_ros.sim.stats --real ../shared/data/real_sequences/hilti_xt32_handheld \
      --sensor xt32 --world indoor --rig handheld --crop-min 3
"""

import argparse
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from skd_ros.sim.config import SequenceConfig
from skd_ros.sim.mesh import GROUND_LABELS
from skd_ros.sim.sequence import Sequence

RANGE_EDGES_M = (0.0, 2.0, 5.0, 10.0, 20.0, 40.0, 80.0, 120.0)


def ring_count(xyz: np.ndarray, min_ring_points: int = 200) -> int:
    """Estimate the number of rings of a ring-by-ring ordered scan from scan-line breaks."""
    azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) % 360.0
    breaks = np.flatnonzero(np.diff(azimuth) < -180.0)
    if len(breaks) == 0:
        return 1
    gaps = np.diff(np.concatenate([[-min_ring_points], breaks]))
    return int((gaps >= min_ring_points).sum()) + 1


def elevation_rings(xyz: np.ndarray, bin_deg: float = 0.1, min_share: float = 0.001) -> int:
    """Estimate the number of rings with returns from peaks of the elevation histogram."""
    elevation = np.degrees(np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1)))
    counts = np.bincount(np.floor((elevation + 90.0) / bin_deg).astype(np.int64))
    full = np.concatenate([[False], counts >= min_share * len(xyz), [False]])
    return int(np.count_nonzero(full[1:] & ~full[:-1]))  # runs of full bins


def _cell_lowest(xyz: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Index of each point's 2D cell, and the lowest z of every cell."""
    cells = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    lowest = np.full(inverse.max() + 1, np.inf)
    np.minimum.at(lowest, inverse, xyz[:, 2])
    return inverse, lowest


def sensor_height(xyz: np.ndarray, cell_m: float = 2.0) -> float:
    """Estimate the sensor's height above the ground (module docstring); nan without cells."""
    inverse, lowest = _cell_lowest(xyz, cell_m)
    distance = np.linalg.norm(xyz[:, :2], axis=1)
    near = np.unique(inverse[(distance > 2.0) & (distance < 15.0)])
    return float(-np.median(lowest[near])) if len(near) else float('nan')


def ground_mask(xyz: np.ndarray, mount_height: float = 1.73, cell_m: float = 2.0) -> np.ndarray:
    """Mark ground points with the lowest-point-per-cell rule of the module docstring."""
    inverse, lowest = _cell_lowest(xyz, cell_m)
    distance = np.linalg.norm(xyz[:, :2], axis=1)
    floor_ok = lowest[inverse] <= -mount_height + 0.5 + 0.03 * distance
    return floor_ok & (xyz[:, 2] - lowest[inverse] < 0.25)


@dataclass(frozen=True)
class ScanStats:
    """Statistics of one scan (see the module docstring for the estimators)."""

    points: int
    rings: int
    elevation_rings: int
    elevation_low_deg: float
    elevation_high_deg: float
    sensor_height_m: float
    ground_fraction: float
    above_fraction: float
    range_fractions: tuple[float, ...]
    median_range_m: float
    mean_intensity: float


def scan_stats(xyz: np.ndarray, intensity: np.ndarray) -> ScanStats:
    """Compute `ScanStats` of one scan: (N, 3) points, (N,) intensity."""
    distance = np.linalg.norm(xyz, axis=1)
    hist, _ = np.histogram(distance, bins=RANGE_EDGES_M)
    elevation = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.maximum(distance, 1e-9), -1, 1)))
    low, high = np.percentile(elevation, [0.1, 99.9])
    height = sensor_height(xyz)
    return ScanStats(
        points=len(xyz),
        rings=ring_count(xyz),
        elevation_rings=elevation_rings(xyz),
        elevation_low_deg=float(low),
        elevation_high_deg=float(high),
        sensor_height_m=height,
        ground_fraction=float(ground_mask(xyz, height).mean()),
        above_fraction=float(np.mean(xyz[:, 2] > 0.5)),
        range_fractions=tuple(float(v) for v in hist / max(1, len(xyz))),
        median_range_m=float(np.median(distance)),
        mean_intensity=float(np.mean(intensity)),
    )


def _p90(values: np.ndarray) -> float:
    return float(np.percentile(values, 90))


def motion_stats(runs: list[np.ndarray]) -> dict[str, str]:
    """Step translation / rotation (median, 90th percentile) and roll / pitch std of poses.

    runs: one (N, 4, 4) array of poses T_0_i per run, pooled. Roll and pitch are those of each
    pose relative to its run's first (ZYX Euler angles), so gravity need not be known.
    """
    step = np.concatenate([np.linalg.inv(p[:-1]) @ p[1:] for p in runs])
    poses = np.concatenate(runs)
    move = np.linalg.norm(step[:, :3, 3], axis=1)
    turn = np.degrees(np.arccos(np.clip((np.trace(step[:, :3, :3], axis1=1, axis2=2) - 1) / 2,
                                        -1.0, 1.0)))  # fmt: skip
    roll = np.degrees(np.arctan2(poses[:, 2, 1], poses[:, 2, 2]))
    pitch = np.degrees(-np.arcsin(np.clip(poses[:, 2, 0], -1.0, 1.0)))
    return {
        'step translation (m, median / p90)': f'{np.median(move):.3f} / {_p90(move):.3f}',
        'step rotation (deg, median / p90)': f'{np.median(turn):.2f} / {_p90(turn):.2f}',
        'roll / pitch std over the run (deg)': f'{roll.std():.1f} / {pitch.std():.1f}',
    }


def kitti_scans(folder: Path, pattern: str = '*.bin') -> list[np.ndarray]:
    """Read every `pattern` file of a KITTI-style folder as (N, 4) float32 (x, y, z, value)."""
    files = sorted(Path(folder).glob(pattern)) or sorted(Path(folder).glob(f'velodyne/{pattern}'))
    if not files:
        raise FileNotFoundError(f'{folder}: no {pattern} scans found')
    return [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]


def real_poses(folder: Path) -> np.ndarray | None:
    """Poses (N, 4, 4) of a real sequence folder (the ICP-refined ones first), or None."""
    for name in ('poses_icp_refined.txt', 'poses.txt'):
        path = Path(folder) / name
        if path.is_file():
            rows = np.loadtxt(path).reshape(-1, 3, 4)
            bottom = np.broadcast_to([0.0, 0.0, 0.0, 1.0], (len(rows), 1, 4))
            return np.concatenate([rows, bottom], axis=1)
    return None


def _summary(stats: list[ScanStats]) -> dict[str, str]:
    def col(name):
        return np.array([getattr(s, name) for s in stats], dtype=np.float64)

    pts = col('points')
    fractions = np.array([s.range_fractions for s in stats]).mean(0)

    def values(name):
        return ', '.join(str(v) for v in sorted(set(col(name).astype(int))))

    out = {
        'scans': f'{len(stats)}',
        'points per scan (mean, min-max)': f'{pts.mean():.0f} ({pts.min():.0f}-{pts.max():.0f})',
        'rings (scan-line breaks)': values('rings'),
        'rings with returns (elevation peaks)': values('elevation_rings'),
        'vertical field of the points (deg)': (
            f'{col("elevation_low_deg").mean():+.1f} to {col("elevation_high_deg").mean():+.1f}'
        ),
        'sensor height above ground (estimate, m)': f'{np.nanmedian(col("sensor_height_m")):.2f}',
        'ground fraction (estimator)': f'{col("ground_fraction").mean():.3f}',
        'fraction more than 0.5 m above the sensor': f'{col("above_fraction").mean():.3f}',
        'median range (m)': f'{col("median_range_m").mean():.1f}',
        'mean intensity': f'{col("mean_intensity").mean():.3f}',
    }
    for k in range(len(RANGE_EDGES_M) - 1):
        out[f'range {RANGE_EDGES_M[k]:.0f}-{RANGE_EDGES_M[k + 1]:.0f} m'] = f'{fractions[k]:.3f}'
    return out


def simulated_stats(
    config: SequenceConfig, crop_min_m: float = 0.0, n_seeds: int = 1
) -> tuple[dict[str, str], list[np.ndarray], list[Sequence]]:
    """Summary rows of simulated sequences, their scans (N x 4) and the sequences.

    The sequences are `config` with seeds config.seed ... config.seed + n_seeds - 1 (each its
    own world and route). Besides the estimators, the rows hold what only a simulation knows:
    the true ground labels, ring field and sensor height. crop_min_m: nearer points are
    dropped first.
    """
    sequences = [Sequence(replace(config, seed=config.seed + k)) for k in range(n_seeds)]
    scans, stats, label_ground = [], [], []
    for frame in (frame for sequence in sequences for frame in sequence):
        p = frame.scan.points
        keep = np.linalg.norm(frame.scan.xyz, axis=1) >= crop_min_m
        scans.append(np.column_stack([frame.scan.xyz, p['intensity']])[keep])
        stats.append(scan_stats(scans[-1][:, :3], scans[-1][:, 3]))
        label_ground.append(np.isin(frame.scan.labels[keep], GROUND_LABELS).mean())
    sequence = sequences[0]
    rows = _summary(stats)
    rows['ground fraction (true labels)'] = f'{np.mean(label_ground):.3f}'
    rows['rings (true ring field)'] = str(len(np.unique(p['ring'])))
    height = sequence.rig.sensor_height_m(sequence.sensor.mount_height_m)
    rows['sensor height above ground (true, m)'] = f'{height:.2f}'
    return rows, scans, sequences


def compare(
    real_folder: Path | None,
    config: SequenceConfig,
    pattern: str = '*.bin',
    crop_min_m: float = 0.0,
    real_z_offset_m: float = 0.0,
    n_seeds: int = 1,
) -> tuple[str, np.ndarray, np.ndarray | None]:
    """Return the markdown table, one simulated and one real scan (N x 4) for the picture.

    real_folder: None gives the simulated column alone. pattern: which files of `real_folder`
    are the real scans. crop_min_m: points nearer than this are dropped on both sides (where
    the real source was cut). real_z_offset_m: added to real z (to move a frame that is not
    centred on the sensor to it). n_seeds: simulated sequences (see `simulated_stats`). Motion
    rows are added where the real folder has poses.
    """
    sim_rows, sim_scans, sequences = simulated_stats(config, crop_min_m, n_seeds)
    seeds = f'seed {config.seed}' + (f'-{config.seed + n_seeds - 1}' if n_seeds > 1 else '')
    name = f'simulated ({config.sensor}, {config.world}, {config.rig}, {seeds})'
    if real_folder is None:
        lines = [f'| statistic | {name} |', '|---|---|']
        lines += [f'| {k} | {v} |' for k, v in sim_rows.items()]
        return '\n'.join(lines), sim_scans[0], None
    real = []
    for scan in kitti_scans(real_folder, pattern):
        scan = scan + np.array([0.0, 0.0, real_z_offset_m, 0.0], np.float32)
        real.append(scan[np.linalg.norm(scan[:, :3], axis=1) >= crop_min_m])
    real_rows = _summary([scan_stats(s[:, :3], s[:, 3]) for s in real])
    rows = [(k, v, real_rows.get(k, 'n/a')) for k, v in sim_rows.items()]
    poses = real_poses(real_folder)
    if poses is not None and len(poses) == len(real) and len(real) > 1:
        real_motion = motion_stats([poses])
        sim_motion = motion_stats([sequence.poses for sequence in sequences])
        rows += [(k, v, real_motion[k]) for k, v in sim_motion.items()]
    lines = [f'| statistic | {name} | real ({real_folder.name}, {pattern}) |', '|---|---|---|']
    lines += [f'| {k} | {a} | {b} |' for k, a, b in rows]
    return '\n'.join(lines), sim_scans[0], real[0]


def plot(
    sim: np.ndarray,
    real: np.ndarray,
    path: Path,
    extent_m: float = 50.0,
    titles: tuple[str, str] = ('simulated HDL-64 (urban)', 'KITTI 00'),
) -> None:
    """Save top-down views (coloured by height) of a simulated and a real scan side by side."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 5), dpi=80)
    for ax, scan, title in (
        (axes[0], sim, titles[0]),
        (axes[1], real, titles[1]),
    ):
        keep = np.all(np.abs(scan[:, :2]) < extent_m, axis=1)
        size = max(0.05, 5000.0 / max(1, int(keep.sum())))  # sparse scans get larger dots
        ax.scatter(scan[keep, 0], scan[keep, 1], c=np.clip(scan[keep, 2], -2.5, 3.0), s=size,
                   cmap='viridis', linewidths=0, rasterized=True)  # fmt: skip
        ax.set(title=title, xlim=(-extent_m, extent_m), ylim=(-extent_m, extent_m), aspect='equal')
        ax.set_xlabel('x forward (m)')
    axes[0].set_ylabel('y left (m)')
    for scan, label in ((sim, 'simulated'), (real, 'real')):
        axes[2].hist(np.linalg.norm(scan[:, :3], axis=1), bins=np.arange(0, 121, 2.0),
                     histtype='step', density=True, label=label)  # fmt: skip
    far = max(np.linalg.norm(scan[:, :3], axis=1).max() for scan in (sim, real))
    axes[2].set(title='range histogram', xlabel='range (m)', ylabel='density', yscale='log',
                xlim=(0.0, min(120.0, 1.1 * far)))  # fmt: skip
    axes[2].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Print the comparison table (markdown) and optionally save the picture."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--real', '--kitti', dest='real', type=Path,
                        help='folder of real .bin scans (KITTI layout or flat); none: simulated '
                        'statistics alone')  # fmt: skip
    parser.add_argument('--glob', default='*.bin', help='which files of --real (default *.bin)')
    parser.add_argument('--scans', type=int, default=20, help='simulated scans (default 20)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--seeds', type=int, default=1, help='simulated sequences (seed, ...)')
    parser.add_argument('--sensor', default='hdl64')
    parser.add_argument('--world', default='urban')
    parser.add_argument('--rig', default='car')
    parser.add_argument('--crop-min', type=float, default=0.0, help='drop points nearer (m)')
    parser.add_argument('--real-z-offset', type=float, default=0.0, help='added to real z (m)')
    parser.add_argument('--extent', type=float, default=50.0, help='picture half-width (m)')
    parser.add_argument('--figure', type=Path, help='write the side-by-side PNG here')
    args = parser.parse_args(argv)
    config = SequenceConfig(
        seed=args.seed, n_scans=args.scans, sensor=args.sensor, world=args.world, rig=args.rig
    )
    table, sim, real = compare(
        args.real, config, args.glob, args.crop_min, args.real_z_offset, args.seeds
    )
    print(table)
    if args.figure is not None and real is not None:
        titles = (f'simulated {args.sensor} ({args.world}, {args.rig})', args.real.name)
        plot(sim, real, args.figure, args.extent, titles)


if __name__ == '__main__':
    main()
