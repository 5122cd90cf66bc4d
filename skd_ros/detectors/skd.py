"""SKD keypoints (``skd``, ``skd_nms``) and the untrained saliency ablation (``saliency``).

All three sample ``num_candidates`` cloud points (seeded, as the 3DFeat-Net detector) and compute
the saliency there in one batched pass (``skd_ros.nn.saliency``: the 3DFeat-Net forward and its
analytic backward pass, in the pipeline's ``precision``). That pass also yields the descriptors,
which go to the pipeline with the selection.

- ``saliency``: the paper's equations alone: top K by the standardised score s_i (no Phi, no NMS,
  no threshold; s_i is a z-score, so a floor of 0 would drop half the cloud).
- ``skd``: the trained SKD network's likelihood sigmoid(Phi(...)); keypoints are the top K with a
  likelihood >= ``score_threshold`` (the paper's "all above a threshold" when K is large); no NMS.
- ``skd_nms``: the same, after 3D NMS over the 50 nearest candidates within ``nms_radius``.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import torch

from skd_ros.detectors.base import Detector, Selection, empty_selection, random_subset
from skd_ros.nn.featnet import DEFAULT_WEIGHTS
from skd_ros.nn.ops import radius_nms
from skd_ros.nn.saliency import LAYERS, cached_saliency, check_layers
from skd_ros.nn.skd_net import DEFAULT_SKD_WEIGHTS, SkdNet

if TYPE_CHECKING:
    from skd_ros.nn.featnet import FeatNet
    from skd_ros.pipeline import PipelineConfig


class SaliencyDetector(Detector):
    """Top K by the untrained saliency score s_i at ``layer`` (paper ablation)."""

    name = 'saliency'

    def __init__(self, config: PipelineConfig, layer: int = 4, mode: str = 'center') -> None:
        super().__init__(config)
        check_layers((layer,), mode)
        self.layer, self.mode = layer, mode

    def select(self, cloud: torch.Tensor, model: FeatNet, k: int) -> Selection:
        """Top ``k`` candidates by s_i."""
        if cloud.shape[0] == 0 or k <= 0:
            return empty_selection(cloud.device)
        candidates = random_subset(
            cloud.shape[0], self.config.num_candidates, self.config.seed, cloud.device
        )
        result = cached_saliency(model, cloud, candidates, self.mode, dtype=self.dtype)
        score = result.score[self.layer]
        order = torch.argsort(score, descending=True, stable=True)[:k]
        descriptor = result.descriptor[order]
        return Selection(candidates[order], score[order].float(), descriptor=descriptor)


class SkdDetector(Detector):
    """Trained SKD: likelihood per candidate, threshold, optional NMS, top K."""

    name = 'skd'
    use_nms = False

    def __init__(self, config: PipelineConfig) -> None:
        super().__init__(config)
        featnet = config.featnet_weights or DEFAULT_WEIGHTS
        weights = config.skd_weights or DEFAULT_SKD_WEIGHTS
        with warnings.catch_warnings():
            warnings.simplefilter('always')
            self.net = SkdNet.load(weights, featnet, strict_featnet=False, device=config.device)

    def logits(
        self, cloud: torch.Tensor, model: FeatNet, candidates: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Keypoint logits (M,) and descriptors (M,D) of the ``candidates`` of ``cloud``.

        The likelihood is the logits' sigmoid (also the teacher of ``skd_fast``).
        """
        c = self.net.config
        with torch.inference_mode(False):
            result = cached_saliency(model, cloud, candidates, c.mode, (c.layer,), self.dtype)
        with torch.no_grad():
            logits = self.net(
                cloud[candidates][None], result.score[c.layer][None], result.descriptor[None]
            )
        return logits[0], result.descriptor

    def select(self, cloud: torch.Tensor, model: FeatNet, k: int) -> Selection:
        """Top ``k`` candidates by likelihood (>= ``score_threshold``)."""
        n = cloud.shape[0]
        if n == 0 or k <= 0:
            return empty_selection(cloud.device)
        candidates = random_subset(n, self.config.num_candidates, self.config.seed, cloud.device)
        logits, descriptor = self.logits(cloud, model, candidates)
        prob = torch.sigmoid(logits)
        if self.use_nms and self.config.nms_radius > 0:
            keep = radius_nms(cloud[candidates], prob, self.config.nms_radius)
        else:
            keep = torch.argsort(prob, descending=True, stable=True)
        keep = keep[prob[keep] >= self.config.score_threshold][:k]
        return Selection(candidates[keep], prob[keep].float(), descriptor=descriptor[keep])


class SkdNmsDetector(SkdDetector):
    """SKD with 3D NMS (``nms_radius``) before the top K."""

    name = 'skd_nms'
    use_nms = True


def _saliency_at_layer(layer: int) -> type[SaliencyDetector]:
    """Make the ``saliency`` detector fixed at ``layer`` (registry name ``saliency_l<layer>``)."""

    class LayerSaliency(SaliencyDetector):
        name = f'saliency_l{layer}'

        def __init__(self, config: PipelineConfig) -> None:
            super().__init__(config, layer=layer)

    LayerSaliency.__name__ = LayerSaliency.__qualname__ = f'SaliencyL{layer}Detector'
    return LayerSaliency


SALIENCY_LAYER_DETECTORS = {f'saliency_l{layer}': _saliency_at_layer(layer) for layer in LAYERS}
