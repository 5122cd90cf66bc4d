"""Uniformly random keypoints (seeded): the baseline every detector must beat."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from skd_ros.detectors.base import Detector, Selection, empty_selection, random_subset

if TYPE_CHECKING:
    from skd_ros.nn.featnet import FeatNet


class RandomDetector(Detector):
    """``k`` distinct cloud points drawn uniformly with the config's seed; every score is 1."""

    name = 'random'

    def select(self, cloud: torch.Tensor, model: FeatNet, k: int) -> Selection:
        """Draw ``min(k, N)`` points; the model is not used."""
        if cloud.shape[0] == 0 or k <= 0:
            return empty_selection(cloud.device)
        index = random_subset(cloud.shape[0], k, self.config.seed, cloud.device)
        return Selection(index, torch.ones(index.shape[0], device=cloud.device))
