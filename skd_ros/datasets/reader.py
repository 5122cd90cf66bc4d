"""What every dataset reader returns (`Scan`), the interface it implements, and its error type."""

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class DatasetError(ValueError):
    """A dataset could not be opened or read; the message names the path and the reason.

    A ValueError, so callers that validate user input with `except ValueError` catch it too.
    """

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f'{path}: {reason}')


class DamagedDataWarning(UserWarning):
    """A damaged input (a cut or corrupt bag) was read in part: the message says what was read.

    Turn it into an error with `warnings.simplefilter('error', DamagedDataWarning)`
    (`skd_replay --strict`).
    """


@dataclass(frozen=True)
class Scan:
    """One LiDAR scan.

    points: (N, 3) float32 in the sensor frame `frame_id`.
    fields: extra per-point arrays, each of length N (intensity, ring, time, normal_x, ...).
    pose: 4x4 float64 mapping the sensor frame of this scan into the dataset's world frame
        (KITTI: the first scan's sensor frame), or None when unknown.
    """

    stamp_ns: int
    frame_id: str
    points: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    pose: np.ndarray | None = None


class Dataset:
    """Interface of every reader: a sequence of `Scan`s with optional ground-truth poses.

    Subclasses implement `__len__`, `__getitem__` and `poses`; `__iter__` streams in order and
    may be overridden by readers that can stream faster than random access (bags).
    Readers that hold files open release them in `close()`; datasets are context managers.
    """

    name: str = 'dataset'

    def __len__(self) -> int:
        raise NotImplementedError

    def __getitem__(self, index: int) -> Scan:
        raise NotImplementedError

    @property
    def poses(self) -> np.ndarray | None:
        """(N, 4, 4) float64 ground-truth poses (see `Scan.pose`), or None if there are none.

        A scan without a matching pose has a matrix of NaN here and `Scan.pose` None.
        """
        raise NotImplementedError

    def __iter__(self) -> Iterator[Scan]:
        for index in range(len(self)):
            yield self[index]

    def close(self) -> None:
        """Release open files (nothing to do for readers that open files per scan)."""

    def __enter__(self) -> 'Dataset':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_index(self, index: int) -> int:
        """Return `index` as a non-negative int (negative counts from the end) or IndexError."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f'{self.name}: scan index {index} out of range (0..{n - 1})')
        return index % n
