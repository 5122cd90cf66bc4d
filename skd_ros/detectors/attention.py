"""3DFeat-Net's own detector: attention -> 3D NMS -> relative threshold -> top K.

As the reference: attention at every candidate point; non-maximum suppression over the 50
nearest neighbours within ``nms_radius`` (0.5 m); drop points below 1 % of the maximum attention;
keep the top K by attention. Candidates are a seeded uniform subset of ``num_candidates`` cloud
points (all of them when the cloud is smaller): attention at every point of a 30k-point scan is
what a CPU cannot afford per frame.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from skd_ros.detectors.base import Detector, Selection, empty_selection, random_subset
from skd_ros.nn.featnet_infer import infer
from skd_ros.nn.ops import radius_nms

if TYPE_CHECKING:
    from skd_ros.nn.featnet import FeatNet

MIN_RELATIVE_ATTENTION = 0.01


class FeatNetDetector(Detector):
    """Keypoints by 3DFeat-Net attention (score = attention, > 0)."""

    name = 'featnet'

    def select(self, cloud: torch.Tensor, model: FeatNet, k: int) -> Selection:
        """Top ``k`` attention maxima among the candidates."""
        n = cloud.shape[0]
        if n == 0 or k <= 0:
            return empty_selection(cloud.device)
        # Stage 1: attention at every candidate.
        candidates = random_subset(n, self.config.num_candidates, self.config.seed, cloud.device)
        detection = infer(model, cloud, cloud[candidates], (), self.dtype, describe=False)
        attention, orientation = detection['attention'], detection['orientation']
        # Stage 2: NMS over the 50 nearest neighbours within the radius (sorted by score).
        if self.config.nms_radius > 0:
            keep = radius_nms(cloud[candidates], attention, self.config.nms_radius)
        else:
            keep = torch.argsort(attention, descending=True, stable=True)
        # Stage 3: relative and absolute thresholds, then top K.
        score = attention[keep]
        floor = max(MIN_RELATIVE_ATTENTION * float(attention.max()), self.config.score_threshold)
        keep = keep[score >= floor][:k]
        return Selection(candidates[keep], attention[keep].float(), orientation[keep])
