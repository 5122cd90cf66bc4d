"""Held-out validation of 3DFeat-Net weights: the metric ``skd_train featnet`` logs, and more.

    python -m skd_ros.train.validate random-init skd_ros/weights/featnet.pt

On the held-out real scans (never trained on), for each weights file (or ``random-init``):
- ``match_accuracy`` of eight fixed triplets (seed 12345, random yaw), with and without the
  regressed orientation (what training logs as ``val_match_1m``);
- orientation error: how far the orientation regressed at a keypoint of the positive is from
  the anchor's turned by the pose's yaw (mean ``1 - cos`` and degrees; 0 is equivariant);
- self-consistency of the ``featnet`` pipeline (K = 512, 8192 candidates): each scan against
  itself moved by a 0.1 m shift (a different voxel grid) or by a 1.1 rad yaw; keypoint
  repeatability at 0.5 m and matching score at 1 m. An ideal yaw-invariant pipeline scores the
  same on both.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

import numpy as np
import torch

from skd_ros.evaluation import yaw_matrix
from skd_ros.nn.featnet import FeatNet
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.train.data import PairConfig, TripletSampler, load_real_scans
from skd_ros.train.featnet_loop import HOLDOUT_SCANS, match_accuracy
from skd_ros.train.losses import orientation_equivariance

MOVES = {'shift 0.1 m': (0.0, (0.1, 0.07, 0.0)), 'yaw 1.1 rad': (1.1, (0.0, 0.0, 0.0))}


@torch.no_grad()
def orientation_error(net: FeatNet, batch: dict[str, torch.Tensor]) -> float:
    """Mean ``1 - cos`` of the orientation at warped anchor keypoints vs the turned anchor's."""
    warped = batch['anchor_centers'] @ batch['R'].transpose(1, 2) + batch['t'].unsqueeze(1)
    anchor = net.detect(batch['anchor_support'], batch['anchor_centers'])['orientation']
    positive = net.detect(batch['positive_support'], warped)['orientation']
    return float(orientation_equivariance(anchor, positive, batch['R']))


def self_consistency(pipeline: Pipeline, points: np.ndarray, yaw: float, shift) -> tuple:
    """(repeatability @0.5 m, matching score @1 m) of ``points`` against a moved copy."""
    rotation = yaw_matrix(yaw)[:3, :3].astype(np.float32)
    shift = np.asarray(shift, np.float32)
    first = pipeline.run(points)
    second = pipeline.run(points @ rotation.T + shift)
    back = (second.xyz - shift) @ rotation  # the moved copy's keypoints in the first's frame
    gap = np.linalg.norm(first.xyz[:, None] - back[None], axis=2)
    nearest = np.linalg.norm(first.descriptor[:, None] - second.descriptor[None], axis=2)
    matched = back[nearest.argmin(axis=1)]
    return (
        float((gap.min(axis=1) < 0.5).mean()),
        float((np.linalg.norm(first.xyz - matched, axis=1) < 1.0).mean()),
    )


def main(argv: list[str] | None = None) -> None:
    """Print the held-out measurements of each weights file given."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('weights', nargs='+', help='featnet.pt files or random-init')
    ap.add_argument('--data-root', default='../shared/data/real_scans')
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    torch.manual_seed(0)
    scans = {k: v for k, v in load_real_scans(args.data_root).items() if k in HOLDOUT_SCANS}
    val = TripletSampler(scans, replace(PairConfig(), random_yaw=True), seed=12345).batch(8)
    for name in args.weights:
        net = (FeatNet() if name == 'random-init' else FeatNet.load(name)).eval()
        oriented = match_accuracy(net, val, 'cpu', True)
        plain = match_accuracy(net, val, 'cpu', False)
        error = orientation_error(net, val)
        degrees = math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - error))))
        print(f'{name}: oriented {oriented:.4f}, no orientation {plain:.4f}, '
              f'orientation error 1-cos {error:.3f} (~{degrees:.0f} deg)')  # fmt: skip
        if name == 'random-init':
            continue
        config = PipelineConfig('featnet', 512, num_candidates=8192, featnet_weights=name)
        pipeline = Pipeline(config)
        for move, (yaw, shift) in MOVES.items():
            rows = [self_consistency(pipeline, points, yaw, shift) for points in scans.values()]
            rep, ms = np.mean(rows, axis=0)
            print(f'  self-consistency, {move}: repeatability {rep:.3f}, matching score {ms:.3f}')


if __name__ == '__main__':
    main()
