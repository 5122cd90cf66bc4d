"""KITTI odometry folders and bare float32 `.bin` scans (KITTI N x 4, 3DFeat-Net N x 6).

Layouts (`path` is one of):
- a KITTI sequence folder `<seq>/` with `velodyne/NNNNNN.bin` and optional `poses.txt`,
  `calib.txt`, `times.txt` beside `velodyne/` (the official `sequences/NN/` with poses in
  `../../poses/NN.txt` works too); `path` may also be the `velodyne/` folder itself;
- a folder of bare `.bin` scans (metadata files, if any, in the same folder);
- one `.bin` file.

Columns (`fmt`): 'xyzi' = x, y, z, intensity (KITTI; alias 'kitti'), 'xyzn' = x, y, z, nx, ny, nz
(3DFeat-Net test sets; alias '3dfeatnet'), 'xyz' = x, y, z. Without `fmt` the reader decides once
for the whole dataset and never guesses silently:
1. scans in a `velodyne/` folder are 'xyzi' (the KITTI layout);
2. otherwise the layouts whose row size (16 or 24 bytes) divides every file's size are kept; a
   candidate 'xyzn' is accepted only if columns 4-6 of the first file are unit normals (>= 99 % of
   rows within 1e-3 of norm 1); if 'xyzi' is the only layout left, it is used; anything else
   (no fit, or both fit and the normal test fails: e.g. 16384 * 6 floats also fit N x 4) is a
   DatasetError asking for `fmt`. 'xyz' is never chosen automatically.

Poses (`poses_file`, default `poses.txt` in the sequence folder): one row-major 3x4 matrix per
scan. Their frame (`pose_frame`):
- 'camera': KITTI ground truth, camera i -> camera 0; converted to the sensor frame with `Tr`
  (velodyne -> camera) from `calib.txt`: pose_velo = Tr^-1 @ pose_cam @ Tr;
- 'sensor': already sensor i -> sensor 0 (what skd_ros's simulator writes);
- 'auto' (default): 'camera' when `calib.txt` with a `Tr` line is present, else 'sensor'.
Stamps: `times.txt` (seconds, one per scan) when present, else index * `period_s` (KITTI: 10 Hz).

Damage: a `.bin` whose size is not a whole number of points (cut while written) gives its whole
points and a `DamagedDataWarning` saying how many were read (rule 2 above cannot pick a layout
for it: pass `fmt`).
"""

import warnings
from pathlib import Path

import numpy as np

from ._geometry import invert_pose
from .reader import DamagedDataWarning, Dataset, DatasetError, Scan

COLUMNS = {
    'xyzi': ('intensity',),
    'xyzn': ('normal_x', 'normal_y', 'normal_z'),
    'xyz': (),
}
ALIASES = {'kitti': 'xyzi', '3dfeatnet': 'xyzn'}
POSE_FRAMES = ('auto', 'camera', 'sensor')


def read_bin(path: str | Path, fmt: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read one float32 `.bin` scan of layout `fmt`: return (N, 3) points and the extra fields."""
    fmt = ALIASES.get(fmt, fmt)
    if fmt not in COLUMNS:
        raise DatasetError(path, f'unknown fmt {fmt!r}; expected one of {_fmt_names()}')
    names = COLUMNS[fmt]
    data = np.fromfile(path, dtype=np.float32)
    cols = 3 + len(names)
    size, row = Path(path).stat().st_size, 4 * cols
    if size % row:  # a file cut while it was written: keep the whole points
        warnings.warn(
            DamagedDataWarning(
                f'{path}: damaged scan: {size} bytes are not whole {row}-byte points ({fmt}); '
                f'read the {size // row} whole points, dropped the last {size % row} bytes'
            ),
            stacklevel=2,
        )
        data = data[: size // row * cols]
    data = data.reshape(-1, cols)
    fields = {name: data[:, 3 + k].copy() for k, name in enumerate(names)}
    return np.ascontiguousarray(data[:, :3]), fields


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI poses file (one row-major 3x4 matrix per line, '#' comments) as (N, 4, 4)."""
    rows = _read_rows(path, 12)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def read_kitti_calib(path: str | Path) -> np.ndarray | None:
    """Return `Tr` (velodyne -> camera 0, 4x4) from a KITTI calib.txt, or None if it has none."""
    for line in Path(path).read_text().splitlines():
        key, _, values = line.partition(':')
        if key.strip() in ('Tr', 'Tr_velo_to_cam'):
            numbers = np.array(values.split(), dtype=np.float64)
            if numbers.size != 12:
                raise DatasetError(path, f'{key.strip()} has {numbers.size} numbers, expected 12')
            tr = np.eye(4)
            tr[:3, :] = numbers.reshape(3, 4)
            return tr
    return None


def camera_to_sensor_poses(poses_cam: np.ndarray, tr_velo_to_cam: np.ndarray) -> np.ndarray:
    """Convert KITTI camera poses (cam i -> cam 0) to sensor poses: Tr^-1 @ pose_cam @ Tr."""
    return invert_pose(tr_velo_to_cam) @ poses_cam @ tr_velo_to_cam


class KittiDataset(Dataset):
    """KITTI odometry sequences and folders (or one file) of float32 `.bin` scans."""

    def __init__(
        self,
        path: str | Path,
        fmt: str | None = None,
        poses_file: str | Path | None = None,
        pose_frame: str = 'auto',
        frame_id: str = 'lidar',
        period_s: float = 0.1,
    ) -> None:
        path = Path(path)
        self.files, root = _scan_files(path)
        self.name = f'kitti:{path.name}'
        self.frame_id = frame_id
        self.fmt = self._choose_fmt(path, fmt)
        times = root / 'times.txt'
        if times.is_file():
            seconds = _read_rows(times, 1)[:, 0]
            self._check_count(times, len(seconds))
            self.stamps_ns = np.round(seconds * 1e9).astype(np.int64)
        else:
            self.stamps_ns = np.arange(len(self.files), dtype=np.int64) * round(period_s * 1e9)
        self._poses = self._load_poses(root, poses_file, pose_frame)

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> Scan:
        index = self._check_index(index)
        points, fields = read_bin(self.files[index], self.fmt)
        pose = None if self._poses is None else self._poses[index].copy()
        return Scan(int(self.stamps_ns[index]), self.frame_id, points, fields, pose)

    @property
    def poses(self) -> np.ndarray | None:
        """(N, 4, 4) sensor i -> sensor 0 poses, or None without a poses file."""
        return None if self._poses is None else self._poses.copy()

    def _choose_fmt(self, path: Path, fmt: str | None) -> str:
        """Apply the column rule of the module docstring."""
        if fmt is not None:
            fmt = ALIASES.get(fmt, fmt)
            if fmt not in COLUMNS:
                raise DatasetError(path, f'unknown fmt {fmt!r}; expected one of {_fmt_names()}')
            return fmt
        if self.files[0].parent.name == 'velodyne':
            return 'xyzi'
        sizes = np.array([f.stat().st_size for f in self.files])
        fits = [name for name, row in (('xyzi', 16), ('xyzn', 24)) if np.all(sizes % row == 0)]
        if 'xyzn' in fits and _has_unit_normals(self.files[0]):
            return 'xyzn'
        if fits == ['xyzi']:
            return 'xyzi'
        why = (
            'file sizes fit both x,y,z,intensity (16 B/point) and x,y,z,nx,ny,nz (24 B/point) '
            'and columns 4-6 are not unit normals'
            if fits
            else 'file sizes fit no known layout'
        )
        raise DatasetError(path, f"{why}; pass fmt='xyzi' (KITTI), 'xyzn' (3DFeat-Net) or 'xyz'")

    def _load_poses(
        self, root: Path, poses_file: str | Path | None, pose_frame: str
    ) -> np.ndarray | None:
        """Read the poses file, if any, and express it in the sensor frame."""
        if pose_frame not in POSE_FRAMES:
            raise DatasetError(root, f'unknown pose_frame {pose_frame!r}; expected {POSE_FRAMES}')
        if poses_file is None:
            official = root.parent.parent / 'poses' / f'{root.name}.txt'
            candidates = [root / 'poses.txt', official]
            poses_file = next((c for c in candidates if c.is_file()), None)
            if poses_file is None:
                return None
        poses_file = Path(poses_file)
        if not poses_file.is_file():
            raise DatasetError(poses_file, 'poses file not found')
        poses = read_kitti_poses(poses_file)
        self._check_count(poses_file, len(poses))
        calib = root / 'calib.txt'
        tr = read_kitti_calib(calib) if calib.is_file() and pose_frame != 'sensor' else None
        if pose_frame == 'camera' and tr is None:
            raise DatasetError(calib, "pose_frame='camera' needs a calib.txt with a Tr line")
        return poses if tr is None else camera_to_sensor_poses(poses, tr)

    def _check_count(self, path: Path, count: int) -> None:
        if count != len(self.files):
            raise DatasetError(path, f'{count} rows for {len(self.files)} scans')


def _scan_files(path: Path) -> tuple[list[Path], Path]:
    """Return the sorted `.bin` scans under `path` and the folder holding the metadata files."""
    if path.is_file():
        return [path], path.parent
    if (path / 'velodyne').is_dir():
        scan_dir, root = path / 'velodyne', path
    elif path.name == 'velodyne':
        scan_dir, root = path, path.parent
    else:
        scan_dir, root = path, path
    files = sorted(scan_dir.glob('*.bin'))
    if not files:
        raise DatasetError(path, f'no .bin scans in {scan_dir}')
    return files, root


def _has_unit_normals(path: Path) -> bool:
    """Tell whether the file read as N x 6 has unit vectors in columns 4-6 (3DFeat-Net normals)."""
    data = np.fromfile(path, dtype=np.float32)
    if data.size == 0 or data.size % 6:
        return False
    norms = np.linalg.norm(data.reshape(-1, 6)[:, 3:].astype(np.float64), axis=1)
    return bool(np.mean(np.abs(norms - 1.0) < 1e-3) >= 0.99)


def _read_rows(path: str | Path, width: int) -> np.ndarray:
    """Read a whitespace-separated text table of `width` columns, skipping '#' comment lines."""
    try:
        rows = np.loadtxt(path, dtype=np.float64, comments='#', ndmin=2)
    except ValueError as err:
        raise DatasetError(path, f'not a numeric table: {err}') from None
    if rows.size and rows.shape[1] != width:
        raise DatasetError(path, f'{rows.shape[1]} numbers per line, expected {width}')
    return rows.reshape(-1, width)


def _fmt_names() -> list[str]:
    return sorted([*COLUMNS, *ALIASES])
