"""Held-out validation of 3DFeat-Net weights, the metric ``skd_train featnet`` logs.

    python -m skd_ros.train.validate random-init skd_ros/weights/featnet.pt

Eight fixed triplets (seed 12345, random yaw) of the held-out real scans; prints
``match_accuracy`` with and without the regressed orientation for each weights file (or
``random-init`` for an untrained model).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch

from skd_ros.nn.featnet import FeatNet
from skd_ros.train.data import PairConfig, TripletSampler, load_real_scans
from skd_ros.train.featnet_loop import HOLDOUT_SCANS, match_accuracy


def main(argv: list[str] | None = None) -> None:
    """Print the held-out matching score of each weights file given."""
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
        print(f'{name}: oriented {oriented:.4f}, no orientation {plain:.4f}')


if __name__ == '__main__':
    main()
