"""PLY and PCD point clouds through Open3D's tensor reader, which keeps extra attributes.

`path` is one `.ply`/`.pcd` file or a folder of them (sorted by name, one scan each). Every
attribute besides the positions becomes a field: N x 1 attributes keep their name ('intensity'),
with CloudCompare's 'scalar_' prefix dropped ('scalar_intensity' -> 'intensity'); N x k
attributes are split into '<name>_0' ... except 'normals' -> normal_x/y/z and colors -> r/g/b.
No poses; stamps are index * `period_s`.

Damage: Open3D fills the missing vertices of a cut PLY with zeros or garbage; the reader keeps
the whole ones and gives a `DamagedDataWarning` (binary and ascii PLY whose vertex element comes
first).
A cut PCD is not readable by Open3D: DatasetError.
"""

import warnings
from pathlib import Path

import numpy as np

from .reader import DamagedDataWarning, Dataset, DatasetError, Scan

SUFFIXES = ('.ply', '.pcd')
PLY_SIZES = {
    name.encode(): size
    for size, names in (
        (1, ('char', 'uchar', 'int8', 'uint8')),
        (2, ('short', 'ushort', 'int16', 'uint16')),
        (4, ('int', 'uint', 'int32', 'uint32', 'float', 'float32')),
        (8, ('double', 'float64')),
    )
    for name in names
}
SPLIT_NAMES = {'normals': ('normal_x', 'normal_y', 'normal_z'), 'colors': ('r', 'g', 'b')}


def read_point_file(path: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read one PLY/PCD file: return (N, 3) float32 points and the per-point fields."""
    import open3d as o3d  # heavy import, only when a file is read

    path = Path(path)
    cloud = o3d.t.io.read_point_cloud(str(path))
    if 'positions' not in cloud.point or len(cloud.point['positions']) == 0:
        raise DatasetError(path, 'no points (not a readable PLY/PCD file?)')
    points = cloud.point['positions'].numpy()
    whole = _whole_ply_vertices(path, len(points)) if path.suffix == '.ply' else len(points)
    if whole == 0:
        raise DatasetError(path, 'no whole point: the file ends inside the first vertex')
    if whole < len(points):
        warnings.warn(
            DamagedDataWarning(
                f'{path}: damaged scan: the file ends inside vertex {whole} of {len(points)}; '
                f'read the {whole} whole points'
            ),
            stacklevel=2,
        )
    points = points[:whole].astype(np.float32, copy=False)  # past `whole`: Open3D's filler
    fields = {}
    for key in cloud.point:
        if key == 'positions':
            continue
        values = cloud.point[key].numpy()[:whole].reshape(len(points), -1)
        name = key.removeprefix('scalar_')
        if values.shape[1] == 1:
            fields[name] = values[:, 0].copy()
            continue
        names = SPLIT_NAMES.get(key, tuple(f'{name}_{k}' for k in range(values.shape[1])))
        fields.update({n: values[:, k].copy() for k, n in enumerate(names)})
    return np.ascontiguousarray(points), fields


def _whole_ply_vertices(path: Path, declared: int) -> int:
    """Vertices of a PLY file that are wholly in it (Open3D pads a cut file with zeros).

    Counts the bytes (binary) or lines (ascii) after the header when the vertex element comes
    first and has only scalar properties; otherwise trusts the declared count.
    """
    with path.open('rb') as f:
        header = [f.readline() for _ in range(2)]
        while header[-1] and header[-1].strip() != b'end_header' and len(header) < 200:
            header.append(f.readline())
        body = f.read() if header[-1].strip() == b'end_header' else b''
    words = [line.split() for line in header]
    formats = [w[1] for w in words if w[:1] == [b'format']]
    elements = [w for w in words if w[:1] == [b'element']]
    if not formats or not elements or elements[0][1] != b'vertex':
        return declared
    first = words.index(elements[0])
    rest = [w for w in words[first + 1 :] if w[:1] != [b'comment']]
    end = next((i for i, w in enumerate(rest) if w[:1] != [b'property']), len(rest))
    properties = rest[:end]
    if any(len(w) != 3 or w[1] not in PLY_SIZES for w in properties):
        return declared  # list properties: no fixed row size
    if formats[0] == b'ascii':
        lines = body.split(b'\n')[:-1]  # a last line without its newline was cut
        rows = [line for line in lines if len(line.split()) == len(properties)]
        return min(declared, len(rows))
    row = sum(PLY_SIZES[w[1]] for w in properties)
    return min(declared, len(body) // row)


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
