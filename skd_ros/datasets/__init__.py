"""Dataset readers and bag writers: every scan source behind one `Dataset` interface.

`open_dataset(path)` picks the reader from the path (the registry `DATASETS`, rule in
`detect_kind`); each reader is one small class in its own module:

| kind | path | module |
|---|---|---|
| 'kitti' | KITTI sequence, folder of `.bin`, one `.bin` (N x 4; 3DFeat-Net N x 6) | kitti |
| 'ply_pcd' | one `.ply`/`.pcd`, or a folder of them (Open3D) | point_files |
| 'rosbag' | rosbag2 folder, `.db3`, `.mcap`, ROS1 `.bag` | rosbag |

Writers: `BagWriter` (rosbag2 mcap/sqlite3, ROS1), `write_pairs`.
"""

import inspect
from pathlib import Path
from typing import Any

from .bag_writer import BagWriter
from .kitti import KittiDataset
from .pair_files import Pair, read_pairs, write_pairs
from .point_files import PointFileDataset
from .reader import DamagedDataWarning, Dataset, DatasetError, Scan
from .rosbag import RosbagDataset

DATASETS: dict[str, type[Dataset]] = {
    'kitti': KittiDataset,
    'ply_pcd': PointFileDataset,
    'rosbag': RosbagDataset,
}
FILE_KINDS = {'.bin': 'kitti', '.ply': 'ply_pcd', '.pcd': 'ply_pcd'} | {
    s: 'rosbag' for s in ('.bag', '.db3', '.mcap')
}

__all__ = [
    'DATASETS',
    'BagWriter',
    'DamagedDataWarning',
    'Dataset',
    'DatasetError',
    'KittiDataset',
    'Pair',
    'PointFileDataset',
    'RosbagDataset',
    'Scan',
    'detect_kind',
    'open_dataset',
    'read_pairs',
    'write_pairs',
]


def detect_kind(path: str | Path) -> str:
    """Return the registry key for `path`.

    A file by its suffix; a folder: 'rosbag' if it has metadata.yaml, 'kitti' if it has a
    `velodyne/` folder or `.bin` files, 'ply_pcd' if it has `.ply`/`.pcd` files.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, 'does not exist')
    if path.is_file():
        kind = FILE_KINDS.get(path.suffix.lower())
        if kind is None:
            raise DatasetError(
                path, f'unknown format {path.suffix!r}; expected one of {sorted(FILE_KINDS)}'
            )
        return kind
    if (path / 'metadata.yaml').is_file():
        return 'rosbag'
    suffixes = {p.suffix.lower() for p in path.iterdir() if p.is_file()}
    if (path / 'velodyne').is_dir() or '.bin' in suffixes:
        return 'kitti'
    if suffixes & {'.ply', '.pcd'}:
        return 'ply_pcd'
    if suffixes & {'.bag', '.db3', '.mcap'}:
        raise DatasetError(path, 'folder holds bag files but no metadata.yaml; pass one file')
    raise DatasetError(path, 'folder holds no scans (.bin, velodyne/, .ply, .pcd) and is no bag')


def open_dataset(
    path: str | Path, topic: str | None = None, kind: str | None = None, **options: Any
) -> Dataset:
    """Open `path` with the reader of `kind` (default: `detect_kind(path)`).

    `topic` selects the PointCloud2 topic of a bag; `options` go to the reader's constructor
    (see its class). Any problem is a DatasetError naming the path and the reason.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, 'does not exist')
    kind = detect_kind(path) if kind is None else kind
    if kind not in DATASETS:
        raise DatasetError(
            path, f'unknown dataset kind {kind!r}; expected one of {list(DATASETS)}'
        )
    reader = DATASETS[kind]
    if topic is not None:
        if kind != 'rosbag':
            raise DatasetError(path, f'topic={topic!r} applies to bags only, this is {kind!r}')
        options['topic'] = topic
    accepted = set(inspect.signature(reader).parameters) - {'path'}
    unknown = sorted(set(options) - accepted)
    if unknown:
        raise DatasetError(
            path, f'{kind} reader takes no option(s) {unknown}; it takes {sorted(accepted)}'
        )
    return reader(path, **options)
