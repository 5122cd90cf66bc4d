"""SKD: saliency, PCA, X-Conv/context network, weights files, labels, detector end to end."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import shared_data

from skd_ros.datasets.kitti import read_bin
from skd_ros.detectors import make_detector
from skd_ros.detectors.base import random_subset
from skd_ros.detectors.skd import SaliencyDetector
from skd_ros.nn.featnet import DEFAULT_WEIGHTS, FeatNet, WeightsError
from skd_ros.nn.saliency import (
    LAYERS,
    autograd_saliency,
    cached_saliency,
    compute_saliency,
    median_weighted_score,
    memoised,
)
from skd_ros.nn.skd_net import DEFAULT_SKD_WEIGHTS, PCA, SkdConfig, SkdNet, file_sha256
from skd_ros.nn.xconv import ContextConfig, ContextNet, XConv
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.train.skd_loop import balanced_bce, cloud_labels, correspondence_labels


def _cloud(n: int = 600, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-8, 8, (n, 2)), rng.normal(0, 0.02, n)]
    wall = np.c_[rng.uniform(-8, 8, n // 2), np.full(n // 2, 3.0), rng.uniform(0, 3, n // 2)]
    return torch.from_numpy(np.concatenate([ground, wall]).astype(np.float32))


@pytest.fixture(scope='module')
def model() -> FeatNet:
    torch.manual_seed(0)
    return FeatNet().eval()


@pytest.mark.parametrize('mode', ['center', 'points'])
def test_saliency_shapes_finite_standardised(model, mode):
    cloud = _cloud()
    candidates = torch.arange(0, len(cloud), 3)
    with torch.inference_mode():  # as the pipeline calls detectors
        result = compute_saliency(model, cloud, candidates, (1, 4), mode)
    m = len(candidates)
    for layer in (1, 4):
        assert result.initial[layer].shape == (m, 3)
        score = result.score[layer]
        assert score.shape == (m,) and torch.isfinite(score).all()
        assert abs(float(score.mean())) < 1e-4 and abs(float(score.std()) - 1) < 1e-4
        assert float(result.initial[layer].abs().sum()) > 0
    assert result.descriptor.shape == (m, model.config.descriptor_dim)


def test_saliency_center_gradient_matches_finite_difference(model):
    """S_i = d(0.5 ||F_4(c_i)||^2)/dc_i: fails if the gradient is detached or wrong."""
    net = FeatNet().double().eval()
    net.load_state_dict(model.state_dict())
    generator = torch.Generator().manual_seed(0)
    for bn in (m for m in net.modules() if isinstance(m, torch.nn.BatchNorm1d)):
        # untrained BN folds to a zero bias: the centre's own offset 0 would sit on a ReLU kink
        bn.bias.data = 0.1 * torch.randn(bn.bias.shape, generator=generator, dtype=torch.float64)
    cloud = _cloud().double()
    candidates = torch.tensor([5, 100, 650])
    result = compute_saliency(net, cloud, candidates, (4,), 'center')
    orient = net.detect(cloud[None], cloud[candidates][None])['orientation']

    def energy(centers: torch.Tensor) -> torch.Tensor:
        out = net.describe(cloud[None], centers[None], orient, return_activations=True)
        return 0.5 * out['activations'][3][0].square().sum(dim=-1)

    eps = 1e-5
    for axis in range(3):
        step = torch.zeros(3, dtype=torch.float64)
        step[axis] = eps
        centers = cloud[candidates]
        numeric = (energy(centers + step) - energy(centers - step)) / (2 * eps)
        torch.testing.assert_close(result.initial[4][:, axis], numeric, rtol=1e-4, atol=1e-6)


def test_analytic_center_saliency_equals_autograd_on_every_layer():
    # the pipeline's analytic backward pass (featnet_infer) against generic autograd, with the
    # shipped weights on a real-looking cloud: same gradients, descriptors and orientations
    model = FeatNet.load(DEFAULT_WEIGHTS)
    cloud = _cloud(2000, seed=3) * torch.tensor([2.0, 2.0, 1.0])
    candidates = torch.arange(0, len(cloud), 7)  # 286: two blocks of EVAL_BLOCK_CENTERS
    fast = compute_saliency(model, cloud, candidates, LAYERS, 'center')
    reference = autograd_saliency(model, cloud, candidates, LAYERS, 'center', chunk=100)
    torch.testing.assert_close(fast.descriptor, reference.descriptor, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast.orientation, reference.orientation, rtol=1e-5, atol=1e-6)
    for layer in LAYERS:
        scale = float(reference.initial[layer].abs().max())
        torch.testing.assert_close(
            fast.initial[layer], reference.initial[layer], rtol=1e-4, atol=1e-5 * scale
        )
    bf16 = compute_saliency(model, cloud, candidates, (3,), 'center', torch.bfloat16)
    rank = torch.corrcoef(torch.stack([bf16.score[3], fast.score[3]]))[0, 1]
    assert float(rank) > 0.95


def test_median_weighted_score_formula():
    xyz = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 3, 0]])
    initial = torch.tensor([[1.0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0]])
    median = xyz.median(dim=0).values  # (0, 0, 0): lower median
    centred = xyz - median
    raw = -(initial * centred).sum(1) * centred.norm(dim=1)  # 0, -1, 4, -9
    expected = (raw - raw.mean()) / raw.std()
    torch.testing.assert_close(median_weighted_score(initial, xyz), expected)


def test_pca_explained_variance():
    torch.manual_seed(0)
    x = torch.randn(20000, 4) * torch.tensor([3.0, 2.0, 1.0, 0.1])
    x = x @ torch.linalg.qr(torch.randn(4, 4))[0] + 5.0
    pca = PCA.fit(x, 0.9)
    ratios = np.array([9.0, 4.0, 1.0, 0.01]) / 14.01
    assert pca.components.shape == (2, 4)
    np.testing.assert_allclose(pca.explained_ratio.numpy(), ratios[:2], atol=0.01)
    y = pca(x)
    torch.testing.assert_close(y.mean(0), torch.zeros(2), atol=0.02, rtol=0)
    torch.testing.assert_close(y.std(0), torch.ones(2), atol=0.02, rtol=0)


def test_xconv_shapes():
    layer = XConv(c_in=4, c_out=8, k=6, c_delta=5)
    xyz, feats = torch.randn(2, 50, 3), torch.randn(2, 50, 4)
    idx = torch.randint(0, 50, (2, 50, 6))
    assert layer(xyz, feats, idx).shape == (2, 50, 8)
    assert XConv(0, 8, 6, 5)(xyz, None, idx).shape == (2, 50, 8)


def test_context_net_is_equivariant_to_point_order():
    torch.manual_seed(0)
    net = ContextNet(ContextConfig(neighbors=8)).eval()
    xyz = torch.rand(1, 300, 3) * 10
    perm = torch.randperm(300)
    out = net(xyz)
    assert out.shape == (1, 300, 2)
    torch.testing.assert_close(net(xyz[:, perm]), out[:, perm], rtol=1e-4, atol=1e-5)
    # but not invariant to the order of a point's neighbours: X only learns to canonicalise
    idx = net.neighbors(xyz)
    shuffled = torch.cat([idx[..., :1], idx[..., 1:].flip(-1)], dim=-1)
    assert not torch.allclose(net(xyz, shuffled), out)


def test_skd_weights_roundtrip_and_errors(tmp_path: Path):
    featnet = tmp_path / 'featnet.pt'
    FeatNet().save(featnet)
    net = SkdNet(SkdConfig(pca_dim=5, layer=3))
    path = tmp_path / 'skd.pt'
    net.save(path, file_sha256(featnet), step=1)
    loaded = SkdNet.load(path, featnet)
    assert loaded.config == net.config and loaded.metadata['step'] == 1
    config = PipelineConfig(detector='skd', featnet_weights=str(featnet), skd_weights=str(path))
    detector = make_detector('skd', config.validate())  # the pipeline's skd_weights
    assert detector.net.config == net.config and detector.net.metadata['step'] == 1
    other = tmp_path / 'other.pt'
    torch.manual_seed(1)
    FeatNet().save(other)
    with pytest.raises(WeightsError, match='retrain SKD'):
        SkdNet.load(path, other)
    with pytest.warns(UserWarning, match='retrain SKD'):
        SkdNet.load(path, other, strict_featnet=False)
    with pytest.raises(WeightsError, match='not found'):
        SkdNet.load(tmp_path / 'missing.pt')
    (tmp_path / 'bad.pt').write_bytes(b'not a torch file')
    with pytest.raises(WeightsError, match=str(tmp_path / 'bad.pt')):
        SkdNet.load(tmp_path / 'bad.pt')


def test_labels_and_balanced_loss():
    torch.manual_seed(0)
    xyz = torch.rand(200, 3) * 20
    desc = torch.nn.functional.normalize(torch.randn(200, 32), dim=1)
    transform = torch.eye(4)
    transform[:3, 3] = torch.tensor([1.0, 2.0, 0.0])
    source = {'xyz': xyz - transform[:3, 3], 'descriptor': desc}
    swapped = {'xyz': xyz, 'descriptor': desc[torch.roll(torch.arange(200), 1)]}
    pair = {'target': swapped, 'source': source, 'T_target_source': transform}
    label_t, label_s = correspondence_labels(pair, 1.0, mutual=True)
    assert not label_t.any() and not label_s.any()  # descriptors point to the wrong place
    pair['target'] = {'xyz': xyz, 'descriptor': desc}
    label_t, label_s = correspondence_labels(pair, 1.0, mutual=True)
    assert label_t.all() and label_s.all()
    labels = torch.tensor([True, False, False, False])
    loss = balanced_bce(torch.zeros(4), labels)
    torch.testing.assert_close(loss, torch.tensor(np.log(2.0), dtype=torch.float32))


def test_angular_labels_hold_near_matches_to_a_tighter_tolerance():
    """With ``angular_deg`` a match 0.5 m off counts far from the sensor, not near it."""
    xyz = torch.tensor([[3.0, 0.0, 0.0], [0.0, 30.0, 0.0], [-10.0, 0.0, 0.0]])
    desc = torch.eye(3)
    shifted = xyz + torch.tensor([0.0, 0.0, 0.5])  # each source point lies 0.5 m from its place
    target, source = {'xyz': xyz, 'descriptor': desc}, {'xyz': shifted, 'descriptor': desc}
    pair = {'target': target, 'source': source, 'T_target_source': torch.eye(4)}
    # tolerances: 0 deg 1 m each; 3 deg 0.16, 1 (capped), 0.52 m; 1 deg 0.05, 0.52, 0.17 m
    for angular, expected in ((0.0, [True, True, True]), (3.0, [False, True, True]),
                              (1.0, [False, True, False])):  # fmt: skip
        label_t, label_s = correspondence_labels(pair, 1.0, mutual=True, angular_deg=angular)
        assert label_t.tolist() == expected and label_s.tolist() == expected, angular


def test_a_scan_in_several_pairs_learns_its_match_rate():
    scan, other, third = ({'xyz': torch.zeros(4, 3)} for _ in range(3))
    pairs = [{'target': scan, 'source': other}, {'target': third, 'source': scan}]
    labels = [
        (torch.tensor([True, False, False, True]), torch.tensor([True, True, False, False])),
        (torch.tensor([False, False, True, True]), torch.tensor([True, True, False, False])),
    ]
    (scan_1, other_1), (third_2, scan_2) = cloud_labels(pairs, labels)
    torch.testing.assert_close(scan_1, torch.tensor([1.0, 0.5, 0.0, 0.5]))
    torch.testing.assert_close(scan_2, scan_1)
    torch.testing.assert_close(other_1, torch.tensor([1.0, 1.0, 0.0, 0.0]))
    torch.testing.assert_close(third_2, torch.tensor([0.0, 0.0, 1.0, 1.0]))
    # with as many positives in each pair, the soft loss is the mean of the pairs' losses
    logits = torch.tensor([2.0, -1.0, 0.5, -3.0])
    hard = [balanced_bce(logits, labels[0][0]), balanced_bce(logits, labels[1][1])]
    torch.testing.assert_close(balanced_bce(logits, scan_1), (hard[0] + hard[1]) / 2)


def test_saliency_detector_selects_top_k(model):
    cloud = _cloud()
    config = PipelineConfig(detector='featnet', num_candidates=300, precision='fp32')
    detector = SaliencyDetector(config)
    with torch.inference_mode():
        selection = detector.select(cloud, model, 50)
    assert len(selection.index) == 50 and selection.index.unique().numel() == 50
    candidates = random_subset(len(cloud), 300, config.seed, 'cpu')
    score = autograd_saliency(model, cloud, candidates, (4,), 'center').score[4]  # the reference
    best = torch.argsort(score, descending=True)[:50]
    assert set(selection.index.tolist()) == set(candidates[best].tolist())
    torch.testing.assert_close(selection.score, score[best], rtol=1e-4, atol=1e-6)


def test_skd_detector_on_kitti_scan_with_shipped_weights():
    data = shared_data('kitti00')
    if not DEFAULT_SKD_WEIGHTS.is_file():
        pytest.fail(f'{DEFAULT_SKD_WEIGHTS}: shipped SKD weights missing')
    net = SkdNet.load(DEFAULT_SKD_WEIGHTS)
    matching = net.metadata['featnet_sha256'] == file_sha256(DEFAULT_WEIGHTS)
    points = read_bin(data / '000000.bin', 'kitti')[0]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        pipeline = Pipeline(PipelineConfig(detector='skd', num_candidates=1024))
    # SKD is trained for one 3DFeat-Net: a different shipped featnet must be reported
    assert matching or any('retrain SKD' in str(w.message) for w in caught)
    found = pipeline.run(points, num_keypoints=128)
    assert len(found) == 128
    assert np.all((found.score >= 0) & (found.score <= 1))
    assert np.all(np.diff(found.score) <= 0)
    assert found.index.max() < len(points) and np.unique(found.index).size == 128
    assert np.isfinite(found.descriptor).all()


def test_saliency_is_memoised_only_inside_memoised():
    """A live node never sees a cloud twice: only evaluations memoise the saliency."""
    torch.manual_seed(0)
    model = FeatNet().eval()
    cloud = torch.rand(400, 3) * 10
    candidates = torch.arange(0, 400, 4)
    first = cached_saliency(model, cloud, candidates)
    assert cached_saliency(model, cloud, candidates) is not first
    with memoised():
        inside = cached_saliency(model, cloud, candidates)
        assert cached_saliency(model, cloud, candidates, layers=(3,)) is inside
        with memoised():  # nested blocks share the memo
            assert cached_saliency(model, cloud, candidates) is inside
    assert cached_saliency(model, cloud, candidates) is not inside
    torch.testing.assert_close(inside.score[4], first.score[4])
