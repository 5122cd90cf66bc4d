"""ELF-3D (Benbihi et al. 2019, on point clouds): gradient saliency, NMS, Kapur, top K.

The score of a candidate is ``||S_i||``, the norm of the gradient of ``0.5 ||F_l||^2`` w.r.t. its
position (``skd_ros.nn.saliency``, same layer and mode as SKD's saliency). Then 3D NMS over the 50
nearest candidates within ``nms_radius``, a threshold by Kapur's maximum entropy on a 256-bin
histogram of the kept scores (ELF's automatic threshold), and the top K above it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from skd_ros.detectors.base import Detector, Selection, empty_selection, random_subset
from skd_ros.nn.ops import radius_nms
from skd_ros.nn.saliency import cached_saliency, check_layers

if TYPE_CHECKING:
    from skd_ros.nn.featnet import FeatNet
    from skd_ros.pipeline import PipelineConfig

HISTOGRAM_BINS = 256


def kapur_threshold(histogram: torch.Tensor) -> int:
    """Kapur-Sahoo-Wong maximum-entropy threshold of a histogram (B,) -> bin index t.

    Classes are bins ``[0, t]`` and ``(t, B)``; ``t`` maximises the sum of both classes' entropies
    (each computed on its own renormalised distribution). Vectorised with cumulative sums.
    """
    p = histogram.double() / histogram.sum().clamp_min(1)
    plogp = torch.where(p > 0, p * torch.log(p.clamp_min(1e-300)), torch.zeros_like(p))
    w0, e0 = p.cumsum(0), plogp.cumsum(0)
    w1, e1 = 1.0 - w0, plogp.sum() - e0
    valid = (w0 > 1e-12) & (w1 > 1e-12)
    h0 = torch.log(w0.clamp_min(1e-300)) - e0 / w0.clamp_min(1e-300)
    h1 = torch.log(w1.clamp_min(1e-300)) - e1 / w1.clamp_min(1e-300)
    total = torch.where(valid, h0 + h1, torch.full_like(h0, -torch.inf))
    return int(total.argmax())


def kapur_score_threshold(score: torch.Tensor, bins: int = HISTOGRAM_BINS) -> float:
    """Score value above which points are kept: the upper edge of Kapur's threshold bin."""
    lo, hi = float(score.min()), float(score.max())
    if hi <= lo:
        return lo
    histogram = torch.histc(score.double(), bins=bins, min=lo, max=hi)
    return lo + (kapur_threshold(histogram) + 1) * (hi - lo) / bins


class ElfDetector(Detector):
    """ELF-3D keypoints (score = gradient-saliency norm)."""

    name = 'elf'

    def __init__(self, config: PipelineConfig, layer: int = 4, mode: str = 'center') -> None:
        super().__init__(config)
        check_layers((layer,), mode)
        self.layer, self.mode = layer, mode

    def select(self, cloud: torch.Tensor, model: FeatNet, k: int) -> Selection:
        """Top ``k`` NMS maxima of ``||S_i||`` above the Kapur threshold."""
        n = cloud.shape[0]
        if n == 0 or k <= 0:
            return empty_selection(cloud.device)
        candidates = random_subset(n, self.config.num_candidates, self.config.seed, cloud.device)
        result = cached_saliency(model, cloud, candidates, self.mode, dtype=self.dtype)
        score = result.initial[self.layer].norm(dim=1)
        if self.config.nms_radius > 0:
            keep = radius_nms(cloud[candidates], score, self.config.nms_radius)
        else:
            keep = torch.argsort(score, descending=True, stable=True)
        floor = kapur_score_threshold(score[keep])
        keep = keep[score[keep] >= floor][:k]
        return Selection(candidates[keep], score[keep].float(), descriptor=result.descriptor[keep])
