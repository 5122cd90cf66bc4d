"""The one detector interface: choose keypoint indices (and scores) in a preprocessed cloud."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, NamedTuple

import torch

from skd_ros.nn.featnet import inference_dtype

if TYPE_CHECKING:
    from skd_ros.nn.featnet import FeatNet
    from skd_ros.pipeline import PipelineConfig


class Selection(NamedTuple):
    """Chosen keypoints, best first: ``index`` (K,) int64 into the cloud, ``score`` (K,).

    Detectors that ran the 3DFeat-Net at the chosen points may hand on what the pipeline would
    otherwise recompute there, with the same values: ``orientation`` (K,2), the regressed one,
    or ``descriptor`` (K,D), the finished descriptor.
    """

    index: torch.Tensor
    score: torch.Tensor
    orientation: torch.Tensor | None = None
    descriptor: torch.Tensor | None = None


class Detector(ABC):
    """A keypoint detector; built once from the pipeline config, then called per cloud.

    ``select`` gets the preprocessed cloud (N,3) on the model's device and the shared 3DFeat-Net
    (detectors may use it or not) and returns at most ``k`` keypoints, sorted by score.
    Descriptors are the pipeline's business (see ``Selection`` for what a detector may pass on).
    """

    name: str = ''

    def __init__(self, config: PipelineConfig) -> None:
        self.config = config
        self.dtype = inference_dtype(config.precision, config.device)  # featnet_infer.infer's

    @abstractmethod
    def select(self, cloud: torch.Tensor, model: FeatNet, k: int) -> Selection:
        """Choose at most ``k`` keypoints of ``cloud``."""


def empty_selection(device: torch.device | str) -> Selection:
    """Return a selection with no keypoints."""
    return Selection(
        torch.zeros(0, dtype=torch.int64, device=device),
        torch.zeros(0, dtype=torch.float32, device=device),
    )


def random_subset(n: int, m: int, seed: int, device: torch.device | str) -> torch.Tensor:
    """``min(n, m)`` distinct indices in ``[0, n)``, uniform and reproducible for a seed."""
    generator = torch.Generator().manual_seed(seed)
    return torch.randperm(n, generator=generator)[:m].to(device)
