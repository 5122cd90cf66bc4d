"""PLY and PCD point clouds through Open3D's tensor reader, which keeps extra attributes.

`path` is one `.ply`/`.pcd` file or a folder of them (sorted by name, one scan each). Every
attribute besides the positions becomes a field: N x 1 attributes keep their name ('intensity'),
with CloudCompare's 'scalar_' prefix dropped ('scalar_intensity' -> 'intensity'); N x k
attributes are split into '<name>_0' ... except 'normals' -> normal_x/y/z and colors -> r/g/b.
No poses; stamps are index * `period_s`.
"""

from pathlib import Path

import numpy as np

from .base import Dataset, DatasetError, Scan

SUFFIXES = ('.ply', '.pcd')
SPLIT_NAMES = {'normals': ('normal_x', 'normal_y', 'normal_z'), 'colors': ('r', 'g', 'b')}


def read_point_file(path: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read one PLY/PCD file: return (N, 3) float32 points and the per-point fields."""
    import open3d as o3d  # heavy import, only when a file is read

    path = Path(path)
    cloud = o3d.t.io.read_point_cloud(str(path))
    if 'positions' not in cloud.point or len(cloud.point['positions']) == 0:
        raise DatasetError(path, 'no points (not a readable PLY/PCD file?)')
    points = cloud.point['positions'].numpy().astype(np.float32, copy=False)
    fields = {}
    for key in cloud.point:
        if key == 'positions':
            continue
        values = cloud.point[key].numpy().reshape(len(points), -1)
        name = key.removeprefix('scalar_')
        if values.shape[1] == 1:
            fields[name] = values[:, 0].copy()
            continue
        names = SPLIT_NAMES.get(key, tuple(f'{name}_{k}' for k in range(values.shape[1])))
        fields.update({n: values[:, k].copy() for k, n in enumerate(names)})
    return np.ascontiguousarray(points), fields


class PointFileDataset(Dataset):
    """One PLY/PCD file, or a folder of them, as a dataset without poses."""

    def __init__(self, path: str | Path, frame_id: str = 'lidar', period_s: float = 0.1) -> None:
        path = Path(path)
        if path.is_file():
            self.files = [path]
        else:
            self.files = sorted(f for f in path.iterdir() if f.suffix.lower() in SUFFIXES)
        if not self.files:
            raise DatasetError(path, 'no .ply or .pcd files')
        self.name = f'points:{path.name}'
        self.frame_id = frame_id
        self.period_ns = round(period_s * 1e9)

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> Scan:
        index = self._check_index(index)
        points, fields = read_point_file(self.files[index])
        return Scan(index * self.period_ns, self.frame_id, points, fields, None)

    @property
    def poses(self) -> None:
        """No ground truth in PLY/PCD files."""
        return None
