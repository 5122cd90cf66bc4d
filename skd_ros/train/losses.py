"""Losses for 3DFeat-Net: the paper's weighted triplet; optional InfoNCE and orientation terms."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812


def weighted_triplet_loss(
    anchor: torch.Tensor,
    positive: torch.Tensor,
    negative: torch.Tensor,
    attention: torch.Tensor | None,
    margin: float,
) -> dict[str, torch.Tensor]:
    """3DFeat-Net's loss on descriptors (B,M,D) of anchor, positive and negative keypoints.

    d+_i / d-_i: smallest squared descriptor distance of anchor keypoint i to the positive /
    negative cloud's keypoints; w = attention / sum(attention) (uniform when None);
    loss = mean_b max(0, sum_i w_i d+_i - sum_i w_i d-_i + margin).
    """
    d_pos = torch.cdist(anchor, positive).square().amin(dim=2)
    d_neg = torch.cdist(anchor, negative).square().amin(dim=2)
    if attention is None:
        w = torch.full_like(d_pos, 1.0 / d_pos.shape[1])
    else:
        w = attention / attention.sum(dim=1, keepdim=True)
    pos, neg = (w * d_pos).sum(dim=1), (w * d_neg).sum(dim=1)
    return {'triplet': F.relu(pos - neg + margin).mean(), 'd_pos': pos.mean(), 'd_neg': neg.mean()}


def correspondence_nce(anchor: torch.Tensor, warped: torch.Tensor, temperature: float):
    """Symmetric InfoNCE over known correspondences.

    ``anchor`` (B,M,D) and ``warped`` (B,M,D): descriptors of the same keypoints in the anchor
    and (warped by the known pose) in the positive cloud; row i matches row i.
    """
    logits = anchor @ warped.transpose(1, 2) / temperature
    labels = torch.arange(logits.shape[1], device=logits.device).expand(logits.shape[0], -1)
    return 0.5 * (
        F.cross_entropy(logits.flatten(0, 1), labels.flatten())
        + F.cross_entropy(logits.transpose(1, 2).flatten(0, 1), labels.flatten())
    )


def orientation_equivariance(
    anchor: torch.Tensor, positive: torch.Tensor, rotation: torch.Tensor
) -> torch.Tensor:
    """Mean ``1 - cos`` between positive orientations and anchor ones turned by the pose's yaw.

    ``anchor``/``positive`` (B,M,2): unit (cos, sin) orientations regressed at the same physical
    keypoints; ``rotation`` (B,3,3) maps anchor coordinates to positive ones. An orientation that
    turns with the cloud (theta_p = theta_a + yaw) makes the rotated neighbourhoods, and so the
    descriptors, yaw invariant: this supervises that directly from the known pose.
    """
    yaw = torch.atan2(rotation[:, 1, 0], rotation[:, 0, 0])
    cos, sin = yaw.cos()[:, None], yaw.sin()[:, None]
    turned_x = cos * anchor[..., 0] - sin * anchor[..., 1]
    turned_y = sin * anchor[..., 0] + cos * anchor[..., 1]
    return (1.0 - (turned_x * positive[..., 0] + turned_y * positive[..., 1])).mean()
