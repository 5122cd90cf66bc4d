"""ELF-3D (Kapur threshold, selection), ISS (Open3D, index mapping) and FPFH baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from skd_ros.detectors.elf import ElfDetector, kapur_score_threshold, kapur_threshold
from skd_ros.detectors.iss import IssDetector, iss_indices, smallest_eigenvalue
from skd_ros.evaluation import fpfh_features, yaw_matrix
from skd_ros.nn.featnet import FeatNet
from skd_ros.pipeline import PipelineConfig


def _entropy_total(p: np.ndarray, t: int) -> float:
    """Return the reference Kapur objective, written out per class."""
    total = 0.0
    for part in (p[: t + 1], p[t + 1 :]):
        w = part.sum()
        q = part[part > 0] / w
        total += -float((q * np.log(q)).sum())
    return total


def test_kapur_two_blocks_splits_in_the_gap():
    histogram = torch.zeros(256)
    histogram[:100] = 5.0
    histogram[150:] = 3.0
    t = kapur_threshold(histogram)
    assert 99 <= t < 150


def test_kapur_matches_brute_force():
    rng = np.random.default_rng(0)
    histogram = rng.gamma(0.7, size=256) * (rng.random(256) < 0.8)
    p = histogram / histogram.sum()
    cumulative = np.cumsum(p)
    valid = [t for t in range(255) if 1e-12 < cumulative[t] < 1 - 1e-12]
    best = max(valid, key=lambda t: _entropy_total(p, t))
    assert kapur_threshold(torch.from_numpy(histogram)) == best


def test_kapur_score_threshold_keeps_the_high_mode():
    score = torch.cat([torch.rand(900), 10 + torch.rand(100)])
    floor = kapur_score_threshold(score)
    assert 0.9 < floor <= 10.0  # in the gap or just inside the low mode's sparse top bin
    assert 100 <= int((score >= floor).sum()) <= 120


def _boxes(n: int = 1500, seed: int = 0) -> np.ndarray:
    """Points on the surfaces of three boxes standing on a plane (corners for ISS)."""
    rng = np.random.default_rng(seed)
    parts = [np.c_[rng.uniform(-10, 10, (n, 2)), np.zeros(n)]]
    for cx, cy in ((-5.0, -4.0), (0.0, 5.0), (6.0, -2.0)):
        face = rng.integers(0, 5, n)
        u, v = rng.uniform(-1, 1, n), rng.uniform(0, 2, n)
        xyz = np.select(
            [face[:, None] == k for k in range(5)],
            [
                np.c_[np.full(n, 1.0), u, v],
                np.c_[np.full(n, -1.0), u, v],
                np.c_[u, np.full(n, 1.0), v],
                np.c_[u, np.full(n, -1.0), v],
                np.c_[u, rng.uniform(-1, 1, n), np.full(n, 2.0)],
            ],
        )
        parts.append(xyz + [cx, cy, 0.0])
    return np.concatenate(parts).astype(np.float32)


def test_iss_indices_are_valid_input_rows():
    cloud = _boxes()
    index = iss_indices(cloud)
    assert index.size > 0
    assert index.min() >= 0 and index.max() < len(cloud)
    assert np.unique(index).size == index.size


def test_iss_detector_top_k_by_lambda3():
    cloud = torch.from_numpy(_boxes())
    selection = IssDetector(PipelineConfig(detector='iss')).select(cloud, None, 10)
    candidates = torch.from_numpy(iss_indices(cloud.numpy()))
    assert len(candidates) > 10  # so that the choice of 10 means something
    lam = smallest_eigenvalue(cloud, cloud[candidates])
    order = torch.argsort(lam, descending=True, stable=True)[:10]
    assert selection.index.tolist() == candidates[order].tolist()  # the largest lambda_3 first
    torch.testing.assert_close(selection.score, lam[order])


def test_smallest_eigenvalue_by_hand():
    rng = np.random.default_rng(0)
    flat = np.c_[rng.uniform(-0.5, 0.5, (200, 2)), np.zeros(200)].astype(np.float32)
    blob = rng.normal(scale=0.3, size=(200, 3)).astype(np.float32)
    centre = torch.zeros(1, 3)
    assert smallest_eigenvalue(torch.from_numpy(flat), centre).item() < 1e-6  # a plane
    sampled = smallest_eigenvalue(torch.from_numpy(blob), centre).item()
    assert 0.03 < sampled < 0.09  # ~0.3^2 (a 1 m ball cuts the tails a little)


def test_elf_detector_valid_selection():
    torch.manual_seed(0)
    model = FeatNet().eval()
    cloud = torch.from_numpy(_boxes(400))
    config = PipelineConfig(detector='elf', num_candidates=300)
    with torch.inference_mode():
        selection = ElfDetector(config).select(cloud, model, 64)
    assert 0 < len(selection.index) <= 64
    assert selection.index.unique().numel() == len(selection.index)
    assert torch.all(selection.score[:-1] >= selection.score[1:])
    assert torch.isfinite(selection.score).all()


def test_elf_rejects_bad_layer():
    with pytest.raises(ValueError, match='layers'):
        ElfDetector(PipelineConfig(detector='elf'), layer=5)


def test_kapur_constant_scores():
    assert math.isfinite(kapur_score_threshold(torch.ones(10)))


def test_fpfh_does_not_change_when_the_scan_turns_about_the_sensor():
    """Normals oriented to the sensor: Open3D's own sign flips under a yaw (38 % on KITTI)."""
    from skd_ros.sim.config import SequenceConfig
    from skd_ros.sim.sequence import Sequence

    frame = next(iter(Sequence(SequenceConfig(seed=0, n_scans=1, azimuth_steps=512))))
    points = frame.scan.xyz[np.linalg.norm(frame.scan.xyz, axis=1) < 25.0][::2]
    turned = points @ yaw_matrix(2.3)[:3, :3].T.astype(np.float32)
    before = fpfh_features(points, 1.0, 100, 0.5)
    after = fpfh_features(turned, 1.0, 100, 0.5)
    change = np.linalg.norm(before - after, axis=1)
    # Measured: 2.8 % change by more than 0.1 (normals almost across the line of sight), 26.8 %
    # with Open3D's unoriented normals.
    assert np.median(change) < 1e-4 and (change > 0.1).mean() < 0.05
