"""Fused 3DFeat-Net inference: equal to the training model's forward in fp32, close in bf16."""

import copy
import math
from dataclasses import replace

import pytest
import torch
from test_featnet import _cloud, _trained_like

from skd_ros.nn import featnet_infer
from skd_ros.nn.featnet import DEFAULT_WEIGHTS, EVAL_BLOCK_CENTERS, FeatNet
from skd_ros.nn.featnet_infer import infer


def test_infer_matches_forward_in_fp32():
    model = _trained_like(FeatNet())
    pts = _cloud(700, seed=7)
    centers = pts[:, :600]  # three blocks of EVAL_BLOCK_CENTERS
    with torch.no_grad():
        ref = model(pts, centers)
    assert centers.shape[1] > 2 * EVAL_BLOCK_CENTERS
    out = infer(model, pts[0], centers[0])
    for key in ('attention', 'orientation', 'descriptor'):
        torch.testing.assert_close(out[key], ref[key][0], rtol=1e-5, atol=1e-6)
    detect_only = infer(model, pts[0], centers[0], describe=False)
    assert set(detect_only) == {'attention', 'orientation'}
    torch.testing.assert_close(detect_only['orientation'], ref['orientation'][0])


@pytest.mark.parametrize('samples', [32, 128])
def test_description_samples_leave_the_detection_branch_at_the_trained_count(samples):
    """The detection branch takes the network's trained 64 samples whatever the description takes.

    The first 64 points of a wider ball query are a 64-point query's.
    """
    model = _trained_like(FeatNet())
    pts = _cloud(4000, seed=9, scale=4.0)[0]  # ~260 points in a 2 m ball: the counts differ
    centers = pts[:200]
    trained = infer(model, pts, centers)
    other = infer(model, pts, centers, num_samples=samples)
    torch.testing.assert_close(other['orientation'], trained['orientation'])
    torch.testing.assert_close(other['attention'], trained['attention'])
    assert (other['descriptor'] - trained['descriptor']).abs().max() > 1e-2
    given = infer(model, pts, centers, num_samples=samples, orientation=trained['orientation'])
    torch.testing.assert_close(given['descriptor'], other['descriptor'])


def test_a_larger_ball_is_described_as_a_network_trained_at_that_radius_would():
    """``radius`` replaces the trained 2 m: the ball query's radius and the offsets' scale."""
    model = _trained_like(FeatNet())
    wide = copy.deepcopy(model)
    wide.config = replace(model.config, radius=4.0)
    pts = _cloud(4000, seed=9, scale=4.0)[0]
    centers = pts[:100]
    orientation = infer(model, pts, centers, describe=False)['orientation']
    at_4m = infer(model, pts, centers, orientation=orientation, radius=4.0)
    as_trained = infer(wide, pts, centers, orientation=orientation)
    torch.testing.assert_close(at_4m['descriptor'], as_trained['descriptor'])
    at_2m = infer(model, pts, centers, orientation=orientation)
    assert (at_4m['descriptor'] - at_2m['descriptor']).abs().max() > 1e-2


def test_infer_in_bf16_stays_close_to_fp32():
    model = FeatNet.load(DEFAULT_WEIGHTS)
    pts = _cloud(3000, seed=8, scale=15.0)
    centers = pts[0, :256]
    fp32 = infer(model, pts[0], centers)
    bf16 = infer(model, pts[0], centers, dtype=torch.bfloat16)
    for key in ('attention', 'orientation', 'descriptor'):
        assert bf16[key].dtype == torch.float32
    cosine = (fp32['descriptor'] * bf16['descriptor']).sum(-1)
    assert float(cosine.min()) > 0.98
    angle = torch.acos((fp32['orientation'] * bf16['orientation']).sum(-1).clamp(-1, 1))
    assert float(angle.median()) < math.radians(1.0)


@pytest.mark.skipif(
    featnet_infer.ONEDNN_LINEAR is None,
    reason='no oneDNN bf16 kernel: torch without oneDNN or a CPU without bf16',
)
def test_fused_bf16_linear_gives_the_values_of_linear_then_relu():
    """The oneDNN kernel of ``infer``'s bf16 layers is a speed-up only."""
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(8, 64, 128, generator=gen).bfloat16()
    wb = (
        torch.randn(256, 128, generator=gen).bfloat16(),
        torch.randn(256, generator=gen).bfloat16(),
    )
    plain = torch.nn.functional.linear(x, *wb)
    assert torch.equal(featnet_infer._linear(x, wb), plain)
    assert torch.equal(featnet_infer._linear(x, wb, relu=True), plain.relu())
    assert torch.equal(
        featnet_infer._linear(x, (wb[0], None)), torch.nn.functional.linear(x, wb[0])
    )


def test_infer_refuses_training_mode_and_saliency_without_description():
    model = FeatNet()
    pts = _cloud(100)[0]
    with pytest.raises(RuntimeError, match='eval-mode'):
        infer(model, pts, pts[:10])
    with pytest.raises(ValueError, match='description'):
        infer(model.eval(), pts, pts[:10], saliency_layers=(3,), describe=False)
