"""3DFeat-Net model: shapes, folded batch norm, yaw invariance, gradients, weights files."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from conftest import shared_data

from skd_ros.nn.featnet import (
    DEFAULT_WEIGHTS,
    FeatNet,
    FeatNetConfig,
    LinearBN,
    WeightsError,
    inference_dtype,
    to_orientation_frame,
)
from skd_ros.nn.ops import voxel_downsample


def _cloud(n: int, seed: int = 0, scale: float = 10.0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.uniform(-scale, scale, (1, n, 3))).float()


def _yaw(points: torch.Tensor, angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return points @ rot.T


def _trained_like(model: FeatNet) -> FeatNet:
    """Run a few training-mode batches so batch-norm statistics are not the identity."""
    model.train()
    with torch.no_grad():
        for seed in range(3):
            pts = _cloud(400, seed)
            model(pts, pts[:, :64])
    return model.eval()


def test_shapes_and_normalisation():
    model = _trained_like(FeatNet())
    pts = _cloud(400)
    out = model(pts, pts[:, :50])
    assert out['attention'].shape == (1, 50) and (out['attention'] > 0).all()
    assert out['orientation'].shape == (1, 50, 2)
    assert torch.allclose(out['orientation'].norm(dim=-1), torch.ones(1, 50), atol=1e-5)
    assert out['descriptor'].shape == (1, 50, 32)
    assert torch.allclose(out['descriptor'].norm(dim=-1), torch.ones(1, 50), atol=1e-5)
    acts = model.describe(pts, pts[:, :50], None, return_activations=True)['activations']
    assert [tuple(a.shape) for a in acts] == [
        (1, 50, 64, 32),
        (1, 50, 64, 64),
        (1, 50, 64, 128),
        (1, 50, 32),
    ]


def test_eval_mode_folds_batch_norm_exactly():
    layer = LinearBN(5, 7)
    layer.train()
    with torch.no_grad():
        layer(torch.randn(64, 5) * 3 + 1)
    layer.eval()
    x = torch.randn(10, 4, 5)
    ref = torch.relu(layer.bn(layer.linear(x).reshape(-1, 7)).reshape(10, 4, 7))
    assert torch.allclose(layer(x), ref, atol=1e-5)


def test_detect_is_chunk_independent():
    pts = _cloud(400)
    big = _trained_like(FeatNet(FeatNetConfig(chunk_centers=4096)))
    small = FeatNet(FeatNetConfig(chunk_centers=7))
    small.load_state_dict(big.state_dict())
    small.eval()
    a, b = big.detect(pts, pts[:, :50]), small.detect(pts, pts[:, :50])
    assert torch.allclose(a['attention'], b['attention'], atol=1e-6)


def test_descriptor_is_yaw_invariant_given_rotated_orientation():
    # sparse cloud: every ball holds < 64 points, so the sampled neighbourhood is the whole ball
    model = _trained_like(FeatNet())
    pts = _cloud(300, seed=4)
    centers = pts[:, :40]
    theta = torch.rand(1, 40, generator=torch.Generator().manual_seed(0)) * 6.28
    orient = torch.stack([theta.cos(), theta.sin()], dim=-1)
    angle = 1.1
    d0 = model.describe(pts, centers, orient)['descriptor']
    d1 = model.describe(
        _yaw(pts, angle),
        _yaw(centers, angle),
        torch.stack([(theta + angle).cos(), (theta + angle).sin()], -1),
    )
    assert torch.allclose(d0, d1['descriptor'], atol=1e-4)
    d_plain = model.describe(_yaw(pts, angle), _yaw(centers, angle), None)['descriptor']
    assert not torch.allclose(d0, d_plain, atol=1e-2)  # without orientation it is not invariant


def test_gradient_flows_to_input_positions():
    model = _trained_like(FeatNet())
    pts = _cloud(300).requires_grad_(True)
    centers = pts[:, :20].detach().clone().requires_grad_(True)
    acts = model.describe(pts, centers, None, return_activations=True)['activations']
    (acts[2] * acts[2]).sum().backward()
    assert torch.isfinite(pts.grad).all() and pts.grad.abs().sum() > 0
    assert centers.grad.abs().sum() > 0


def _amax_forward(model: FeatNet, pts: torch.Tensor, centers: torch.Tensor) -> list:
    """Return attention, orientation, descriptor pooled with ``amax`` (ties share gradients)."""
    x = model.neighbourhoods(pts, centers)
    d = x
    for layer in model.det_mlp1[:-1]:
        d = layer(d)
    d = model.det_mlp2(F.relu(model.det_mlp1[-1].affine(d).amax(dim=2)))
    orientation = F.normalize(model.orientation_head(d), dim=-1, eps=1e-8)
    y = to_orientation_frame(x, orientation.unsqueeze(2))
    for layer in model.desc_mlp1:
        y = layer(y)
    first, *rest = model.desc_mlp2
    y = F.relu(first.affine_concat(y, y.amax(dim=2, keepdim=True)))
    for layer in rest:
        y = layer(y)
    descriptor = F.normalize(model.desc_out(y.amax(dim=2)), dim=-1, eps=1e-8)
    return [F.softplus(model.attention_head(d).squeeze(-1)), orientation, descriptor]


def test_training_gradients_equal_the_amax_formula_with_padded_neighbourhoods():
    # 150 points in a 20 m cube: most 2 m balls hold fewer than 64, so the ball query pads
    # them with repeats (tied maxima); max-pooling with indices must train the same weights
    model = FeatNet().double()
    model.train()
    pts = _cloud(150).double()
    weights = [torch.randn(1, 40, *c, dtype=torch.float64) for c in ((), (2,), (32,))]
    grads = []
    centers = pts[:, :40]
    for forward in (
        lambda: list(model(pts, centers).values()),
        lambda: _amax_forward(model, pts, centers),
    ):
        model.zero_grad()
        outputs = forward()
        sum((o * w).sum() for o, w in zip(outputs, weights, strict=True)).backward()
        grads.append({n: q.grad.clone() for n, q in model.named_parameters()})
    for name, grad in grads[0].items():
        assert torch.allclose(grad, grads[1][name], rtol=1e-9, atol=1e-12), name


def test_save_load_roundtrip(tmp_path):
    model = _trained_like(FeatNet())
    path = tmp_path / 'w' / 'featnet.pt'
    model.save(path, step=3, seed=0)
    loaded = FeatNet.load(path)
    assert not loaded.training and loaded.metadata == {'step': 3, 'seed': 0}
    pts = _cloud(300)
    assert torch.allclose(
        model(pts, pts[:, :10])['descriptor'], loaded(pts, pts[:, :10])['descriptor']
    )


def test_missing_and_corrupt_weights_raise_weights_error(tmp_path):
    missing = tmp_path / 'nope.pt'
    with pytest.raises(WeightsError, match='nope.pt'):
        FeatNet.load(missing)
    corrupt = tmp_path / 'corrupt.pt'
    corrupt.write_bytes(b'not a torch file')
    with pytest.raises(WeightsError, match='corrupt.pt'):
        FeatNet.load(corrupt)
    assert issubclass(WeightsError, ValueError)


def test_weights_with_flipped_bytes_fail_their_crc(tmp_path):
    # torch.load itself would accept them and load other weights
    blob = bytearray(DEFAULT_WEIGHTS.read_bytes())
    middle = len(blob) // 2
    blob[middle : middle + 64] = bytes(b ^ 0xFF for b in blob[middle : middle + 64])
    flipped = tmp_path / 'flipped.pt'
    flipped.write_bytes(bytes(blob))
    with pytest.raises(WeightsError, match='CRC|zip'):
        FeatNet.load(flipped)


def test_shipped_weights_run_on_a_real_scan():
    scan = shared_data('real_scans') / 'kitti_object_testing_000005.bin'  # held out of training
    xyz = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)[:, :3]
    xyz = xyz[np.hypot(xyz[:, 0], xyz[:, 1]) < 20.0]
    vox, _ = voxel_downsample(xyz, 0.2)
    pts = torch.from_numpy(vox).unsqueeze(0)
    model = FeatNet.load(DEFAULT_WEIGHTS)
    centers = pts[:, :: max(1, pts.shape[1] // 200)]
    with torch.no_grad():
        out = model(pts, centers)
        rot = model(_yaw(pts, 1.0), _yaw(centers, 1.0))
        plain = model.describe(_yaw(pts, 1.0), _yaw(centers, 1.0), None)['descriptor']
    assert torch.isfinite(out['descriptor']).all()
    # the regressed orientation makes descriptors of the same place closer across a yaw
    same = (out['descriptor'] * rot['descriptor']).sum(-1).mean()
    unoriented = (model.describe(pts, centers, None)['descriptor'] * plain).sum(-1).mean()
    assert same > unoriented


def test_eval_detect_blocks_match_the_plain_formula():
    # eval detect runs the MLP in cache-sized blocks with ReLU after the max; same result as
    # the straightforward whole-tensor formula
    model = _trained_like(FeatNet())
    pts = _cloud(600, seed=5)
    centers = pts[:, :150]
    with torch.no_grad():
        out = model.detect(pts, centers)
        x = model.det_mlp2(model.det_mlp1(model.neighbourhoods(pts, centers)).amax(dim=2))
    ref = torch.nn.functional.softplus(model.attention_head(x).squeeze(-1))
    assert torch.allclose(out['attention'], ref, atol=1e-6)
    orient = torch.nn.functional.normalize(model.orientation_head(x), dim=-1)
    assert torch.allclose(out['orientation'], orient, atol=1e-6)


def test_forward_shares_one_ball_query_with_the_same_result():
    model = _trained_like(FeatNet())
    pts = _cloud(500, seed=6)
    centers = pts[:, 100:160]
    with torch.no_grad():
        out = model(pts, centers)
        det = model.detect(pts, centers)
        desc = model.describe(pts, centers, det['orientation'])['descriptor']
    assert torch.equal(out['attention'], det['attention'])
    assert torch.equal(out['descriptor'], desc)


def test_forward_describes_from_more_samples_and_detects_from_the_trained_count():
    model = _trained_like(FeatNet())
    pts = _cloud(3000, seed=7, scale=4.0)  # dense: balls of well over 128 points
    centers = pts[:, 100:140]
    with torch.no_grad():
        out = model(pts, centers, describe_samples=128)
        det = model.detect(pts, centers)
        wide = FeatNet(replace(model.config, num_samples=128))
        wide.load_state_dict(model.state_dict())
        desc = wide.eval().describe(pts, centers, det['orientation'])['descriptor']
        narrow = model(pts, centers)['descriptor']
    assert torch.equal(out['orientation'], det['orientation'])
    assert torch.allclose(out['descriptor'], desc, atol=1e-6)
    assert not torch.allclose(out['descriptor'], narrow, atol=1e-3)


def test_inference_dtype_names_and_validation():
    assert inference_dtype('fp32', 'cpu') == torch.float32
    assert inference_dtype('bf16', 'cpu') == torch.bfloat16
    assert inference_dtype('auto', 'cpu') in (torch.float32, torch.bfloat16)
    with pytest.raises(ValueError, match='precision must be one of'):
        inference_dtype('fp16', 'cpu')
