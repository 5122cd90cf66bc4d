"""Ground-truth scan pairs: text files of `i j` followed by a row-major 3x4 `T_i_j`.

`T_i_j` maps points of scan j into the frame of scan i (`p_i = T_i_j @ p_j`). Lines starting with
'#' are comments. This is the format of `../shared/data/kitti00/pairs_refined.txt`.
"""

from pathlib import Path
from typing import NamedTuple

import numpy as np

from .reader import DatasetError


class Pair(NamedTuple):
    """Scan indices i, j and the 4x4 float64 transform mapping points of scan j into scan i."""

    i: int
    j: int
    T_i_j: np.ndarray  # noqa: N815 (the project's name for this transform)


def read_pairs(path: str | Path) -> list[Pair]:
    """Read a pairs file; a malformed line is a DatasetError naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, 'pairs file not found')
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        parts = line.split()
        if len(parts) != 14:
            raise DatasetError(path, f'line {number}: {len(parts)} values, expected 2 + 12')
        try:
            i, j = int(parts[0]), int(parts[1])
            values = np.array(parts[2:], dtype=np.float64)
        except ValueError as err:
            raise DatasetError(path, f'line {number}: {err}') from None
        transform = np.eye(4)
        transform[:3, :] = values.reshape(3, 4)
        pairs.append(Pair(i, j, transform))
    return pairs


def write_pairs(path: str | Path, pairs: list[Pair], comment: str | None = None) -> None:
    """Write pairs in the format `read_pairs` reads (full float64 precision), with a comment."""
    lines = [f'# {text}' for text in (comment or '').splitlines()]
    lines.append('# i j then row-major 3x4 T_i_j (maps points of scan j into the frame of scan i)')
    for pair in pairs:
        transform = np.asarray(pair.T_i_j, dtype=np.float64)
        if transform.shape != (4, 4):
            raise ValueError(f'pair ({pair.i}, {pair.j}): T_i_j has shape {transform.shape}')
        values = ' '.join(f'{v:.17g}' for v in transform[:3, :].ravel())
        lines.append(f'{pair.i} {pair.j} {values}')
    Path(path).write_text('\n'.join(lines) + '\n')
