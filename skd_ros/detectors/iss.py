"""ISS keypoints (Zhong 2009) by Open3D, mapped back to cloud indices, top K by lambda_3.

Open3D's ``compute_iss_keypoints`` returns keypoint positions (points of the input cloud) but no
score. The score here is ISS's own saliency, the smallest eigenvalue ``lambda_3`` of the scatter
matrix of the neighbours within ``SALIENT_RADIUS`` (up to ``SCORE_SAMPLES`` of them, ball query),
so that the top K are the most three-dimensional corners. ``score_threshold`` is a floor on it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import open3d as o3d
import torch

from skd_ros.detectors.base import Detector, Selection, empty_selection
from skd_ros.nn.ops import ball_query, group, knn

if TYPE_CHECKING:
    from skd_ros.nn.featnet import FeatNet

SALIENT_RADIUS = 1.0  # m (5 voxels of the 0.2 m grid)
NON_MAX_RADIUS = 1.0  # m
GAMMA_21 = 0.975
GAMMA_32 = 0.975
MIN_NEIGHBORS = 5
SCORE_SAMPLES = 64


def iss_indices(cloud: np.ndarray) -> np.ndarray:
    """Open3D ISS keypoints of ``cloud`` (N,3) as sorted unique row indices (K,) int64."""
    points = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
    found = o3d.geometry.keypoint.compute_iss_keypoints(
        points, SALIENT_RADIUS, NON_MAX_RADIUS, GAMMA_21, GAMMA_32, MIN_NEIGHBORS
    )
    xyz = np.asarray(found.points, dtype=np.float32)
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.int64)
    _, idx = knn(torch.from_numpy(cloud)[None], torch.from_numpy(xyz)[None], 1)
    return np.unique(idx[0, :, 0].numpy())


def smallest_eigenvalue(cloud: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """``lambda_3`` (M,) of the neighbour scatter matrix within ``SALIENT_RADIUS``."""
    idx = ball_query(cloud[None], centers[None], SALIENT_RADIUS, SCORE_SAMPLES)
    nbr = group(cloud[None], idx)[0]
    offset = nbr - nbr.mean(dim=1, keepdim=True)
    scatter = offset.transpose(1, 2) @ offset / nbr.shape[1]
    return torch.linalg.eigvalsh(scatter.double())[:, 0].float()


class IssDetector(Detector):
    """Open3D ISS keypoints, best ``k`` by ``lambda_3``."""

    name = 'iss'

    def select(self, cloud: torch.Tensor, model: FeatNet, k: int) -> Selection:
        """ISS keypoints of the whole cloud; the model is not used."""
        if cloud.shape[0] == 0 or k <= 0:
            return empty_selection(cloud.device)
        host = cloud.detach().float().cpu()
        index = torch.from_numpy(iss_indices(host.numpy()))
        if index.numel() == 0:
            return empty_selection(cloud.device)
        score = smallest_eigenvalue(host, host[index])
        order = torch.argsort(score, descending=True, stable=True)
        order = order[score[order] >= self.config.score_threshold][:k]
        return Selection(index[order].to(cloud.device), score[order].to(cloud.device))
