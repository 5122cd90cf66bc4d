"""Writing simulated data: sequences (KITTI odometry layout, rosbag2) and pair sets.

KITTI layout (one folder): `velodyne/NNNNNN.bin` (float32 N x 4: x, y, z, intensity),
`poses.txt` (one row-major 3x4 T_world_sensor per line, in the SENSOR frame, world = the first
scan's sensor frame; there is no calib.txt), `times.txt` (seconds), `README.md` saying so, and
`sim.yaml` with the settings that made it. rosbag2: sensor_msgs/PointCloud2 with x, y, z,
intensity, ring, time on `topic` and nav_msgs/Odometry ground truth on `odom_topic`.

Pair set (one folder, `write_pair_set`): `NNNNNN.bin` (float32 N x 4, intensity 0) with pair n's
target as scan 2n and its source as scan 2n + 1, `pairs.txt` (`skd_ros.datasets.write_pairs`:
`2n 2n+1 T_target_source`, the exact transform), `README.md` and `sim.yaml`: the layout of
`../shared/data/kitti00_wide`, which `skd_replay DIR --pairs DIR/pairs.txt` evaluates.

Byte-identical output for the same config: every number written depends only on the config.
"""

from collections.abc import Callable, Iterable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import yaml

from skd_ros.datasets import BagWriter, Pair, write_pairs
from skd_ros.sim.config import SamplerConfig, SequenceConfig
from skd_ros.sim.pairs import ScanPair
from skd_ros.sim.sequence import Frame

BAG_START_NS = 1_000_000_000 * 1_000_000_000  # bag stamps: 2001-09-09 plus the scan time
_KITTI_FILES = ('poses.txt', 'times.txt', 'README.md', 'sim.yaml', 'pairs.txt')

_README = """# Simulated LiDAR sequence (skd_ros.sim)

KITTI odometry layout, with one difference: poses.txt holds the SENSOR (LiDAR) poses, not the
camera's, so there is no calib.txt. Each line is the row-major 3x4 matrix T_world_sensor of one
scan; the world frame is the first scan's sensor frame (line 1 is the identity). velodyne/*.bin
are float32 N x 4 (x, y, z, intensity) in the sensor frame (x forward, y left, z up).
times.txt: seconds since the first scan. sim.yaml: the settings that generated this folder.
"""


class OutputExistsError(FileExistsError):
    """The output path exists and holds files, and overwriting was not asked for."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        super().__init__(f'{path}: {reason}')


def prepare_output(path: Path, fmt: str, overwrite: bool) -> None:
    """Check that `path` may be written as `fmt` ('kitti', 'pairs', 'mcap', 'sqlite3').

    A missing or empty folder is fine. A non-empty one needs `overwrite`; then the old KITTI
    outputs are removed file by file (a rosbag2 folder is replaced by `write_bag`, which deletes
    only folders that hold nothing but bag files). Nothing else is ever deleted.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputExistsError(path, 'exists and is not a directory')
    if not path.exists() or not any(path.iterdir()):
        if fmt not in ('kitti', 'pairs') and path.exists():
            path.rmdir()  # the rosbag2 writer creates the bag folder itself
        return
    if not overwrite:
        raise OutputExistsError(path, 'exists and is not empty (pass --overwrite to replace it)')
    if fmt in ('kitti', 'pairs'):
        for name in _KITTI_FILES:
            (path / name).unlink(missing_ok=True)
        for old in (*(path / 'velodyne').glob('*.bin'), *path.glob('[0-9]*.bin')):
            old.unlink()
    elif not (path / 'metadata.yaml').is_file():
        raise OutputExistsError(
            path, 'is not a rosbag2 folder (no metadata.yaml); not deleting it'
        )


def write_kitti(
    frames: Iterable[Frame],
    path: Path,
    config: SequenceConfig,
    on_frame: Callable[[Frame], None] | None = None,
) -> None:
    """Write `frames` to the KITTI layout in folder `path` (call `prepare_output` first)."""
    path = Path(path)
    (path / 'velodyne').mkdir(parents=True, exist_ok=True)
    _describe_folder(path, _README, config)
    with open(path / 'poses.txt', 'w') as poses, open(path / 'times.txt', 'w') as times:
        for frame in frames:
            p = frame.scan.points
            cloud = np.stack([p['x'], p['y'], p['z'], p['intensity']], axis=1).astype('<f4')
            cloud.tofile(path / 'velodyne' / f'{frame.index:06d}.bin')
            poses.write(' '.join(f'{v:.9e}' for v in frame.pose[:3].ravel()) + '\n')
            times.write(f'{frame.time_s:.6e}\n')
            if on_frame is not None:
                on_frame(frame)


def write_bag(
    frames: Iterable[Frame],
    path: Path,
    storage: str,
    topic: str = '/points',
    odom_topic: str = '/ground_truth/odom',
    frame_id: str = 'lidar',
    world_frame: str = 'map',
    overwrite: bool = False,
    on_frame: Callable[[Frame], None] | None = None,
) -> None:
    """Write `frames` as a rosbag2 folder at `path` (`storage` 'mcap' or 'sqlite3').

    Each scan is a PointCloud2 (x, y, z, intensity, ring, time) on `topic` in `frame_id`, and
    its exact pose a nav_msgs/Odometry on `odom_topic` (`world_frame` -> `frame_id`), both
    stamped BAG_START_NS plus the scan time.
    """
    with BagWriter(path, storage=storage, overwrite=overwrite) as bag:
        for frame in frames:
            stamp = BAG_START_NS + round(frame.time_s * 1e9)
            bag.write_cloud(topic, stamp, frame_id, frame.scan.points)
            bag.write_pose(odom_topic, stamp, world_frame, frame_id, frame.pose, kind='odometry')
            if on_frame is not None:
                on_frame(frame)


_PAIRS_README = """# Simulated scan pairs with exact poses (skd_ros.sim.PairSampler)

NNNNNN.bin: float32 N x 4 (x, y, z, intensity = 0) in each scan's sensor frame. Pair n is scan 2n
(target) and scan 2n + 1 (source); pairs.txt gives `i j` and the row-major 3x4 T_i_j that maps
scan j into scan i, exact (the scans were ray-cast from these poses). sim.yaml: the sampler
settings that generated this folder. Evaluate with:
    skd_replay DIR --pairs DIR/pairs.txt --random-yaw
"""


def write_pair_set(
    pairs: Iterable[ScanPair],
    path: Path,
    config: SamplerConfig,
    on_pair: Callable[[ScanPair], None] | None = None,
) -> None:
    """Write `pairs` as a pair-set folder at `path` (module docstring; `prepare_output` first)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    _describe_folder(path, _PAIRS_README, config)
    written = []
    for n, pair in enumerate(pairs):
        for index, xyz in ((2 * n, pair.target), (2 * n + 1, pair.source)):
            cloud = np.zeros((len(xyz), 4), dtype='<f4')
            cloud[:, :3] = xyz
            cloud.tofile(path / f'{index:06d}.bin')
        written.append(Pair(2 * n, 2 * n + 1, pair.T_target_source))
        if on_pair is not None:
            on_pair(pair)
    comment = (
        f'skd_simulate pair set: {config.sensor} on a {config.rig} in {config.world}, '
        f'{config.positive_min_m:g}-{config.positive_max_m:g} m apart, seed {config.seed}'
    )
    write_pairs(path / 'pairs.txt', written, comment=comment)


def _describe_folder(path: Path, readme: str, config: SequenceConfig | SamplerConfig) -> None:
    """Write the folder's README.md and sim.yaml (the settings that made it)."""
    (path / 'README.md').write_text(readme)
    (path / 'sim.yaml').write_text(yaml.safe_dump(asdict(config), sort_keys=True))
