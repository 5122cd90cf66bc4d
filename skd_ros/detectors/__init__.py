"""Keypoint detectors behind one interface (``Detector.select``) and one registry.

Add a detector by writing one module with a ``Detector`` subclass and listing it in
``DETECTORS``. ``saliency_l1`` .. ``saliency_l4`` are the saliency ablation at a fixed layer
(the layer sweep).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from skd_ros.detectors.attention import FeatNetDetector
from skd_ros.detectors.base import Detector, Selection
from skd_ros.detectors.elf import ElfDetector
from skd_ros.detectors.iss import IssDetector
from skd_ros.detectors.random import RandomDetector
from skd_ros.detectors.skd import (
    SALIENCY_LAYER_DETECTORS,
    SaliencyDetector,
    SkdDetector,
    SkdNmsDetector,
)
from skd_ros.detectors.skd_fast import SkdFastDetector

if TYPE_CHECKING:
    from skd_ros.pipeline import PipelineConfig

DETECTORS: dict[str, type[Detector]] = {
    FeatNetDetector.name: FeatNetDetector,
    RandomDetector.name: RandomDetector,
    SkdDetector.name: SkdDetector,
    SkdNmsDetector.name: SkdNmsDetector,
    SkdFastDetector.name: SkdFastDetector,
    SaliencyDetector.name: SaliencyDetector,
    ElfDetector.name: ElfDetector,
    IssDetector.name: IssDetector,
    **SALIENCY_LAYER_DETECTORS,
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
