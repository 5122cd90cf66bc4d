"""skd_fast: the student's shape features, weights files, detector and distillation loop."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from skd_ros.detectors import make_detector
from skd_ros.nn.featnet import DEFAULT_WEIGHTS, FeatNet, WeightsError
from skd_ros.nn.ops import grid_nms, voxel_downsample
from skd_ros.nn.skd_fast_net import (
    DEFAULT_FAST_WEIGHTS,
    VERTICAL_SHARE,
    FastConfig,
    SkdFastNet,
    _symmetric_eigenvalues,
    shape_features,
)
from skd_ros.nn.skd_net import DEFAULT_SKD_WEIGHTS, file_sha256
from skd_ros.pipeline import ConfigError, Pipeline, PipelineConfig


def _scene(n: int = 4000, seed: int = 0) -> torch.Tensor:
    """Return a ground plane, a wall and a pole: shapes whose features must differ."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-15, 15, (n // 2, 2)), rng.normal(-1.7, 0.02, n // 2)]
    wall = np.c_[rng.uniform(-10, 10, n // 4), np.full(n // 4, 8.0), rng.uniform(-1.7, 2, n // 4)]
    angle = rng.uniform(0, 2 * np.pi, n // 4)
    pole = np.c_[4 + 0.1 * np.cos(angle), 2 + 0.1 * np.sin(angle), rng.uniform(-1.7, 3, n // 4)]
    return torch.from_numpy(np.vstack([ground, wall, pole])).float()


def test_closed_form_eigenvalues_match_eigvalsh():
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(200, 3, 3, generator=gen, dtype=torch.float64)
    cov = a @ a.transpose(1, 2)
    entries = [cov[:, i, j] for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
    torch.testing.assert_close(_symmetric_eigenvalues(*entries), torch.linalg.eigvalsh(cov))


def test_shape_features_tell_ground_wall_and_pole_apart():
    cloud = _scene()
    scales = FastConfig().scales
    features = shape_features(cloud, scales)
    assert features.shape == (len(cloud), FastConfig().feature_dim)
    assert torch.isfinite(features).all()
    rows = torch.tensor([5, 2500, 3500])
    torch.testing.assert_close(shape_features(cloud, scales, rows), features[rows])
    # the vertical share of the 1 m neighbourhood spread (feature 2 of the second scale)
    vertical = features[:, 2 + 10 + 2]
    ground, wall, pole = vertical[:2000].median(), vertical[2000:3000].median(), vertical[3000:]
    assert ground < 0.05 and wall > 0.2 and pole.median() > 0.5


def test_relative_counts_do_not_see_a_uniformly_denser_scan():
    cloud = _scene(8000)
    doubled = torch.cat([cloud, cloud])  # every count exactly twice
    counts = [2 + 10 * s for s in range(3)]
    relative = SkdFastNet(FastConfig(scales=(1.0, 2.0, 4.0), relative_count=True))
    absolute = SkdFastNet(FastConfig(scales=(1.0, 2.0, 4.0)))
    rel, rel2 = relative.features(cloud), relative.features(doubled)[: len(cloud)]
    ab, ab2 = absolute.features(cloud), absolute.features(doubled)[: len(cloud)]
    assert (ab2[:, counts] - ab[:, counts]).median() > 0.6  # log 2, less log1p's bend
    assert (rel2[:, counts] - rel[:, counts]).abs().median() < 0.02
    assert rel[:, counts].median(dim=0).values.abs().max() < 1e-6
    others = [c for c in range(ab.shape[1]) if c not in counts]
    torch.testing.assert_close(rel[:, others], ab[:, others])


def test_density_weights_do_not_see_a_uniformly_denser_scan():
    cloud = _scene(8000)
    doubled = torch.cat([cloud, cloud])  # every cell holds twice the points
    scales = (1.0, 2.0, 4.0)
    counts = [2 + 10 * s for s in range(3)]
    for backend in ('numba', 'torch'):
        once = shape_features(cloud, scales, backend=backend, density_cell=0.5)
        twice = shape_features(doubled, scales, backend=backend, density_cell=0.5)
        torch.testing.assert_close(twice[: len(cloud)], once, rtol=1e-4, atol=5e-4)
        plain = shape_features(cloud, scales, backend=backend)
        assert (plain[:, counts] - once[:, counts]).median() > 0.5  # cells, not points


@pytest.mark.parametrize('density_cell', [0.0, 0.6])
def test_feature_kernel_matches_the_torch_reference(density_cell):
    # the CPU kernel accumulates in float64, torch in float32: the same features except where a
    # neighbourhood is a point or two (no spread: ratios of float noise), tolerated below
    cloud = _scene(seed=2)
    scales = FastConfig().scales
    kernel = shape_features(cloud, scales, backend='numba', density_cell=density_cell)
    reference = shape_features(cloud, scales, backend='torch', density_cell=density_cell)
    spread = torch.stack([reference[:, 2 + 10 * i + 1] for i in range(len(scales))], 1)
    solid = (spread > 1e-3).all(dim=1)  # every scale's neighbourhood has a spread
    assert solid.float().mean() > 0.9
    torch.testing.assert_close(kernel[solid], reference[solid], rtol=1e-4, atol=5e-4)
    rows = torch.tensor([7, 2100, 3900])
    at_rows = shape_features(cloud, scales, rows, backend='numba', density_cell=density_cell)
    torch.testing.assert_close(at_rows, kernel[rows])


def test_feature_kernel_keeps_the_shipped_students_keypoints_on_a_kitti_scan():
    from conftest import shared_data

    points = np.fromfile(shared_data('kitti00') / '000000.bin', np.float32).reshape(-1, 4)
    pipeline = Pipeline(PipelineConfig())
    cloud = torch.from_numpy(pipeline.preprocess(points)[0])
    net = pipeline.detector.net
    chosen = []
    for backend in ('numba', 'torch'):
        with torch.no_grad():
            prob = torch.sigmoid(net(shape_features(cloud, net.config.scales, backend=backend)))
        chosen.append(set(grid_nms(cloud, prob, 0.5)[:512].tolist()))
    assert len(chosen[0] & chosen[1]) >= 0.99 * 512


def test_student_inference_path_gives_the_training_paths_logits():
    net = SkdFastNet(FastConfig(hidden=32))
    net.fit_standardisation(torch.randn(500, net.config.feature_dim))
    features = torch.randn(300, net.config.feature_dim)
    reference = net.mlp((features - net.feature_mean) / net.feature_std).squeeze(-1)
    with torch.no_grad():  # the fused oneDNN path where the CPU has it
        torch.testing.assert_close(net(features), reference, rtol=1e-5, atol=1e-6)


def test_shape_features_barely_change_under_a_yaw():
    cloud = _scene(seed=1)
    c, s = math.cos(0.7), math.sin(0.7)
    rotated = cloud @ torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    scales = FastConfig().scales
    before, after = shape_features(cloud, scales), shape_features(rotated, scales)
    torch.testing.assert_close(before[:, :2], after[:, :2])  # range and height: exact
    # the cells move with the yaw; their statistics stay close on average
    rel = (before - after).abs().mean(0) / before.std(0).clamp_min(1e-6)
    assert float(rel.mean()) < 0.5


def test_fast_weights_roundtrip_and_errors(tmp_path: Path):
    featnet = tmp_path / 'featnet.pt'
    FeatNet().save(featnet)
    net = SkdFastNet(FastConfig(scales=(1.0, 2.0), hidden=16))
    net.fit_standardisation(torch.randn(100, net.config.feature_dim))
    path = tmp_path / 'skd_fast.pt'
    net.save(path, 'teacher-sha', file_sha256(featnet), step=3)
    loaded = SkdFastNet.load(path, featnet)
    assert loaded.config == net.config and loaded.metadata['step'] == 3
    torch.testing.assert_close(loaded.feature_std, net.feature_std)
    with pytest.warns(UserWarning, match='distilled for the 3DFeat-Net'):
        SkdFastNet.load(path, DEFAULT_WEIGHTS)
    with pytest.raises(WeightsError, match='not found'):
        SkdFastNet.load(tmp_path / 'missing.pt')
    with pytest.raises(WeightsError, match='not a valid skd_fast'):
        SkdFastNet.load(DEFAULT_SKD_WEIGHTS)  # an SKD file
    config = PipelineConfig(detector='skd_fast', featnet_weights=str(featnet))
    detector = make_detector('skd_fast', replace(config, skd_fast_weights=str(path)).validate())
    assert detector.net.config == net.config
    with pytest.raises(ValueError, match='FastConfig'):
        FastConfig(scales=())


def test_shipped_student_selects_k_keypoints_with_descriptors():
    cloud = _scene(n=6000, seed=2).numpy()
    pipeline = Pipeline(PipelineConfig(detector='skd_fast', voxel_size=0.0))
    keypoints = pipeline.run(cloud, num_keypoints=64)
    assert len(keypoints) == 64
    assert np.all(np.diff(keypoints.score) <= 0) and np.all(keypoints.score > 0)
    np.testing.assert_allclose(np.linalg.norm(keypoints.descriptor, axis=1), 1.0, atol=1e-5)
    # the descriptors are the 3DFeat-Net's at those points, as every detector's
    expected = pipeline.describe_at(cloud, keypoints.xyz)
    np.testing.assert_allclose(keypoints.descriptor, expected, atol=2e-2)
    assert DEFAULT_FAST_WEIGHTS.is_file()
    assert SkdFastNet.load().metadata['skd_sha256'] == file_sha256(DEFAULT_SKD_WEIGHTS)


def test_nms_cell_spreads_the_keypoints_one_per_cell():
    cloud = _scene(n=6000, seed=2).numpy()
    spread = Pipeline(PipelineConfig(detector='skd_fast', voxel_size=0.0, nms_cell=1.0))
    piled = Pipeline(PipelineConfig(detector='skd_fast', voxel_size=0.0, nms_cell=0.0))
    cells = np.floor(spread.run(cloud, num_keypoints=64).xyz / 1.0)
    assert len(np.unique(cells, axis=0)) == 64  # one keypoint per 1 m cell
    piled_cells = np.floor(piled.run(cloud, num_keypoints=64).xyz / 1.0)
    assert len(np.unique(piled_cells, axis=0)) < 64  # without it they share cells


def test_min_vertical_share_puts_flat_neighbourhoods_last():
    """Off, the student takes open ground; on (the default), points near vertical structure."""
    cloud = _scene(n=6000, seed=3)
    share = SkdFastNet.load().features(cloud)[:, VERTICAL_SHARE].numpy()  # the detector's column
    common = {'detector': 'skd_fast', 'voxel_size': 0.0, 'nms_cell': 0.5}
    plain = Pipeline(PipelineConfig(min_vertical_share=0.0, **common)).run(cloud.numpy(), 64)
    upright = Pipeline(PipelineConfig(**common)).run(cloud.numpy(), 64)  # the default, 0.15
    assert (share[plain.index] < 0.15).sum() >= 5  # flat ground, far from the wall and the pole
    assert len(upright) == 64 and share[upright.index].min() >= 0.15
    with pytest.raises(ConfigError, match='min_vertical_share'):
        PipelineConfig(min_vertical_share=1.5).validate()


def test_skd_train_fast_distils_a_loadable_student_and_resumes(tmp_path: Path):
    """``skd_train fast`` end to end on a tiny cache: logs, checkpoint, weights, resume.

    With SKD's labels and two sparser copies of each cloud: 3x the candidates, each with its
    teacher target and label; density-weighted features, stored in the weights file.
    """
    from conftest import shared_data

    from skd_ros.tools.train import main as train_main
    from skd_ros.train.checkpoint import load_checkpoint

    root = shared_data('real_scans')
    out = tmp_path / 'run'
    args = ['fast', '--real-root', str(root), '--cache', str(tmp_path / 'cache'),
            '--num-pairs', '10', '--num-candidates', '256', '--batch', '256', '--val-every', '2',
            '--threads', '1', '--out', str(out), '--scales', '1', '2',
            '--label-weight', '0.5', '--sparse-copies', '2', '--density-cell', '0.4']  # fmt: skip
    train_main([*args, '--max-steps', '4'])
    rows = [json.loads(line) for line in (out / 'log.jsonl').read_text().splitlines()]
    assert rows[0]['train_pairs'] == 8 and rows[0]['val_pairs'] == 2
    assert rows[0]['train_candidates'] == 3 * 8 * 2 * 256
    assert 0.0 <= rows[0]['teacher_val_ms'] <= 1.0
    assert [r['step'] for r in rows[1:]] == [1, 2, 3, 4]
    assert all(0.0 <= r['val_ms'] <= 1.0 for r in rows[1:] if 'val_ms' in r)
    assert load_checkpoint(out / 'checkpoint.pt')['step'] == 4
    student = SkdFastNet.load(out / 'skd_fast.pt', DEFAULT_WEIGHTS)
    assert student.config.scales == (1.0, 2.0) and student.config.density_cell == 0.4
    assert student.metadata['skd_sha256'] == file_sha256(DEFAULT_SKD_WEIGHTS)
    config = PipelineConfig(skd_fast_weights=str(out / 'skd_fast.pt'), voxel_size=0.0)
    assert len(Pipeline(config).run(_scene(n=3000).numpy(), num_keypoints=32)) == 32
    train_main([*args, '--max-steps', '6', '--resume'])
    assert load_checkpoint(out / 'checkpoint.pt')['step'] == 6
    rows = [json.loads(line) for line in (out / 'log.jsonl').read_text().splitlines()]
    assert [r['step'] for r in rows if 'step' in r] == [1, 2, 3, 4, 5, 6]  # went on from 4
    straight = tmp_path / 'straight'  # resumed = never interrupted, to the bit
    train_main([str(straight) if a == str(out) else a for a in args] + ['--max-steps', '6'])
    resumed, whole = (load_checkpoint(d / 'checkpoint.pt')['net'] for d in (out, straight))
    assert all(torch.equal(resumed[k], whole[k]) for k in whole)


def test_sparser_copy_keeps_the_candidates_or_scores_them_at_their_cell_average():
    """Thinned: the candidates are kept, in place; voxelised: each maps to its own cell's mean."""
    from skd_ros.train.fast_loop import sparser_copy

    points = _scene(n=6000).numpy()
    candidates = np.random.default_rng(1).choice(len(points), 300, replace=False)
    rng = np.random.default_rng(0)
    thinned, rows = sparser_copy(points, candidates, rng, share=0.3)
    assert 0.25 * len(points) < len(thinned) < 0.4 * len(points)
    np.testing.assert_array_equal(thinned[rows], points[candidates])
    edge = 0.4
    coarse, rows = sparser_copy(points, candidates, rng, voxel=edge)
    means, _ = voxel_downsample(points, edge)
    np.testing.assert_array_equal(coarse, means)
    cells = np.floor(points.astype(np.float64) / edge)  # the voxel grid's float64 cells
    members = (cells[None] == cells[candidates][:, None]).all(axis=2)
    expected = (members[..., None] * points[None]).sum(1) / members.sum(1, keepdims=True)
    np.testing.assert_allclose(coarse[rows], expected, atol=1e-5)
