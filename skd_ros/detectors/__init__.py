"""Keypoint detectors behind one interface (``Detector.select``) and one registry.

Add a detector by writing one module with a ``Detector`` subclass and listing it in
``DETECTORS`` (``skd``, ``elf`` and ``iss`` are planned).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from skd_ros.detectors.base import Detector, Selection
from skd_ros.detectors.featnet import FeatNetDetector
from skd_ros.detectors.random import RandomDetector

if TYPE_CHECKING:
    from skd_ros.pipeline import PipelineConfig

DETECTORS: dict[str, type[Detector]] = {
    FeatNetDetector.name: FeatNetDetector,
    RandomDetector.name: RandomDetector,
}


class UnknownDetectorError(ValueError):
    """A detector name that is not in the registry."""


def available_detectors() -> list[str]:
    """Names accepted by ``make_detector``."""
    return sorted(DETECTORS)


def make_detector(name: str, config: PipelineConfig) -> Detector:
    """Build the detector registered as ``name`` with the pipeline config."""
    if name not in DETECTORS:
        raise UnknownDetectorError(
            f'unknown detector {name!r}; available: {", ".join(available_detectors())}'
        )
    return DETECTORS[name](config)


__all__ = [
    'DETECTORS',
    'Detector',
    'Selection',
    'UnknownDetectorError',
    'available_detectors',
    'make_detector',
]
