"""``skd_fast``: SKD's likelihood predicted by a forward-only student (``nn.skd_fast_net``).

It scores every point of the preprocessed cloud (``max_points`` bounds the work; there is no
random candidate subset, ``num_candidates`` does not apply), from their local shape alone, and
keeps the top K with a likelihood >= ``score_threshold`` among the best point of each
``nms_cell`` grid cell (``skd_ros.nn.ops.grid_nms``); the 3DFeat-Net then runs at those K
only (orientation and descriptor, in the pipeline's describe stage). Scoring every point is
what makes it repeatable: a random subset misses a salient structure in one scan of a pair. The
grid keeps the K from piling up where the student scores high (near the sensor, on dense
structure), which a scan taken far away shares least. The
student runs in fp32 whatever the pipeline's ``precision`` (which applies to the 3DFeat-Net): in
bf16 its logits keep 8 bits, ~2000 distinct scores per scan, and the top K would be chosen by
tie order; fp32 costs ~3 ms a scan more and gives the same keypoints on every CPU. With
``min_vertical_share`` > 0, points whose neighbourhood at the student's first scale (1 m in
the shipped weights) spreads less than that share vertically (a floor, a ceiling, the ground:
nothing there fixes the yaw) rank after every other point; the share is a column of the
student's features, so it costs nothing.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import torch

from skd_ros.detectors.base import Detector, Selection, empty_selection
from skd_ros.nn.featnet import DEFAULT_WEIGHTS
from skd_ros.nn.ops import grid_nms
from skd_ros.nn.skd_fast_net import DEFAULT_FAST_WEIGHTS, VERTICAL_SHARE, SkdFastNet

if TYPE_CHECKING:
    from skd_ros.nn.featnet import FeatNet
    from skd_ros.pipeline import PipelineConfig


class SkdFastDetector(Detector):
    """Student likelihood at every point, grid NMS, threshold, top K; 3DFeat-Net at those K."""

    name = 'skd_fast'

    def __init__(self, config: PipelineConfig) -> None:
        super().__init__(config)
        featnet = config.featnet_weights or DEFAULT_WEIGHTS
        weights = config.skd_fast_weights or DEFAULT_FAST_WEIGHTS
        with warnings.catch_warnings():
            warnings.simplefilter('always')
            self.net = SkdFastNet.load(weights, featnet, device=config.device)

    def select(self, cloud: torch.Tensor, model: FeatNet, k: int) -> Selection:
        """Top ``k`` grid-cell maxima of the student's likelihood (>= ``score_threshold``)."""
        n = cloud.shape[0]
        if n == 0 or k <= 0:
            return empty_selection(cloud.device)
        with torch.no_grad():
            features = self.net.features(cloud)
            logit = self.net(features)
            if self.config.min_vertical_share > 0:
                flat = features[:, VERTICAL_SHARE] < self.config.min_vertical_share
                below_all = logit.max() - logit.min() + 1.0  # flat points after every other
                logit = torch.where(flat, logit - below_all, logit)
            prob = torch.sigmoid(logit)
        if self.config.nms_cell > 0:
            keep = grid_nms(cloud, prob, self.config.nms_cell)
        else:
            keep = torch.argsort(prob, descending=True, stable=True)
        keep = keep[prob[keep] >= self.config.score_threshold][:k]
        return Selection(keep, prob[keep])
