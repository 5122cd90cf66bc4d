"""Place recognition: one global descriptor per keyframe, and the keyframes most like a scan.

The global descriptor is built from what the pipeline already gives, and turns with nothing:
- the second-order pooling of the scan's local descriptors (mean of d d^T over its keypoints,
  upper triangle, signed square root): as yaw invariant as the local descriptors are;
- a histogram of the keypoints' (horizontal range, height) in the sensor frame: yaw invariant
  by construction, and it says where in the scan the salient structure lies.
Each part is L2-normalised and weighted, the whole L2-normalised: the score of a keyframe is
the cosine of the two vectors. Candidates only: ``skd_ros.mapping.loops`` and ``localise``
verify each by registration before it counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlaceConfig:
    """The global descriptor's parts and their weights (see the module docstring)."""

    descriptor_weight: float = 1.0
    geometry_weight: float = 0.5
    range_bins: int = 12
    max_range_m: float = 60.0
    height_bins: int = 8
    height_span_m: tuple[float, float] = (-3.0, 5.0)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if min(self.descriptor_weight, self.geometry_weight) < 0 or not (
            self.descriptor_weight + self.geometry_weight > 0
        ):
            raise ValueError('PlaceConfig: weights must be >= 0 and not both 0')
        if self.range_bins < 1 or self.height_bins < 1 or self.max_range_m <= 0:
            raise ValueError('PlaceConfig: range_bins, height_bins >= 1, max_range_m > 0')
        if not self.height_span_m[0] < self.height_span_m[1]:
            raise ValueError(f'PlaceConfig.height_span_m={self.height_span_m}: low < high')


def _unit(vector: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector / norm if norm > 0 else vector


def global_descriptor(xyz: np.ndarray, descriptor: np.ndarray, config: PlaceConfig) -> np.ndarray:
    """Return the unit float32 global descriptor of keypoints ``xyz`` (K, 3), ``descriptor``."""
    parts = []
    if config.descriptor_weight > 0:
        d = np.asarray(descriptor, dtype=np.float64)
        second = (d.T @ d / max(len(d), 1))[np.triu_indices(d.shape[1])]
        parts.append(config.descriptor_weight * _unit(np.sign(second) * np.sqrt(np.abs(second))))
    if config.geometry_weight > 0:
        xyz = np.asarray(xyz, dtype=np.float64)
        hist, _, _ = np.histogram2d(
            np.hypot(xyz[:, 0], xyz[:, 1]),
            xyz[:, 2],
            bins=(config.range_bins, config.height_bins),
            range=((0.0, config.max_range_m), config.height_span_m),
        )
        parts.append(config.geometry_weight * _unit(np.sqrt(hist.ravel())))
    return _unit(np.concatenate(parts)).astype(np.float32)


class PlaceIndex:
    """Global descriptors of keyframes by index; ``query`` ranks them by cosine."""

    def __init__(self, config: PlaceConfig | None = None) -> None:
        self.config = config or PlaceConfig()
        self.config.validate()
        self._vectors = np.zeros((0, 1), dtype=np.float32)
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def describe(self, xyz: np.ndarray, descriptor: np.ndarray) -> np.ndarray:
        """Return the global descriptor of a scan under this index's config."""
        return global_descriptor(xyz, descriptor, self.config)

    def add(self, vector: np.ndarray) -> int:
        """Store the next keyframe's global descriptor; return its index."""
        if self._count == len(self._vectors):  # grow by doubling: O(1) amortised
            grown = np.zeros((max(16, 2 * self._count), len(vector)), dtype=np.float32)
            grown[: self._count] = self._vectors
            self._vectors = grown
        self._vectors[self._count] = vector
        self._count += 1
        return self._count - 1

    def query(
        self, vector: np.ndarray, k: int, allowed: np.ndarray | None = None
    ) -> list[tuple[int, float]]:
        """Return the ``k`` best (index, cosine), best first; ``allowed``: a mask of indices."""
        if self._count == 0:
            return []
        scores = self._vectors[: self._count] @ vector
        if allowed is not None:
            scores = np.where(allowed[: self._count], scores, -np.inf)
        best = np.argsort(-scores, kind='stable')[:k]
        return [(int(i), float(scores[i])) for i in best if np.isfinite(scores[i])]

    @property
    def nbytes(self) -> int:
        """Bytes of the stored descriptors."""
        return self._vectors[: self._count].nbytes
