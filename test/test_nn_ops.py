"""Point ops: ball query (padding, semantics, backends), kNN, FPS, radius NMS, voxel grid."""

import numpy as np
import pytest
import torch

from skd_ros.nn import kernels
from skd_ros.nn.ops import (
    ball_query,
    crop,
    farthest_point_sampling,
    grid_nms,
    group,
    knn,
    radius_nms,
    voxel_downsample,
)


def _cloud(n: int, seed: int = 0, scale: float = 5.0) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(-scale, scale, (n, 3))).float()


@pytest.mark.parametrize('backend', ['numba', 'torch'])
def test_ball_query_padding_rules(backend):
    pts = torch.tensor(
        [[10.0, 0, 0], [0.5, 0, 0], [0, 0.5, 0], [-0.5, 0, 0], [20.0, 0, 0]]
    ).unsqueeze(0)
    centers = torch.tensor([[0.0, 0, 0], [13.0, 0, 0]]).unsqueeze(0)
    idx = ball_query(pts, centers, radius=1.0, num_samples=5, backend=backend)[0]
    assert idx.shape == (2, 5) and idx.dtype == torch.int64
    assert set(idx[0, :3].tolist()) == {1, 2, 3}  # the three points inside the ball
    assert (idx[0, 3:] == idx[0, 0]).all()  # padded with the first found
    assert (idx[1] == 0).all()  # none within 1 m: the nearest point (10 m away)


def test_ball_query_is_a_random_subset_of_the_full_ball_not_the_nearest():
    pts = _cloud(20000, scale=2.0).unsqueeze(0)
    centers = torch.zeros(1, 1, 3)
    idx = ball_query(pts, centers, radius=2.0, num_samples=64)[0, 0]
    dist = pts[0, idx].norm(dim=1)
    assert len(set(idx.tolist())) == 64 and (dist <= 2.0).all()
    assert dist.max() > 1.6  # the nearest 64 of ~8400 in-ball points would all be < 0.5 m


def test_ball_query_backends_agree_and_ignore_input_order():
    pts = _cloud(3000)
    centers = pts[:200].unsqueeze(0) + 0.05
    a = ball_query(pts.unsqueeze(0), centers, 1.5, 16, backend='numba')
    b = ball_query(pts.unsqueeze(0), centers, 1.5, 16, backend='torch')
    assert torch.equal(a, b)
    perm = torch.randperm(3000, generator=torch.Generator().manual_seed(1))
    c = ball_query(pts[perm].unsqueeze(0), centers, 1.5, 16)
    assert torch.equal(perm[c], a)  # same points chosen whatever the input order


def test_knn_matches_brute_force_and_is_differentiable():
    pts = _cloud(500).unsqueeze(0).requires_grad_(True)
    q = _cloud(40, seed=1).unsqueeze(0)
    dist, idx = knn(pts, q, 8)
    ref = torch.cdist(q, pts.detach()).topk(8, largest=False)
    assert torch.equal(idx, ref.indices)
    assert torch.allclose(dist, ref.values, atol=1e-5)
    dist.sum().backward()
    assert pts.grad.abs().sum() > 0
    _, idx_t = knn(pts.detach(), q, 8, backend='torch')
    assert torch.equal(idx_t, idx)


@pytest.mark.parametrize('backend', ['numba', 'torch'])
def test_farthest_point_sampling_matches_reference_loop(backend):
    pts = _cloud(300)
    idx = farthest_point_sampling(pts.unsqueeze(0), 20, backend=backend)[0].tolist()
    p = pts.numpy().astype(np.float64)
    ref = [int(np.argmax(((p - p.mean(0)) ** 2).sum(1)))]
    best = np.full(300, np.inf)
    for _ in range(19):
        best = np.minimum(best, ((p - p[ref[-1]]) ** 2).sum(1))
        ref.append(int(np.argmax(best)))
    assert idx == ref
    assert len(set(idx)) == 20


def test_farthest_point_sampling_backends_agree_on_ties_and_batches():
    # integer coordinates: many equal distances, where both take the lower row
    pts = torch.round(torch.stack([_cloud(2000, seed=1), _cloud(2000, seed=2)]) * 2)
    kernel = farthest_point_sampling(pts, 256, backend='numba')
    assert torch.equal(kernel, farthest_point_sampling(pts, 256, backend='torch'))
    assert all(len(set(row.tolist())) == 256 for row in kernel)


def test_radius_nms_keeps_local_maxima_sorted_by_score():
    xyz = torch.tensor([[0.0, 0, 0], [0.3, 0, 0], [0.6, 0, 0], [2.0, 0, 0], [2.2, 0, 0]])
    score = torch.tensor([1.0, 2.0, 1.5, 0.5, 0.5])
    keep = radius_nms(xyz, score, radius=0.5, max_neighbors=50)
    assert keep.tolist() == [1, 3]  # 3 and 4 tie: the lower index wins


def test_grid_nms_keeps_the_best_point_of_each_cell_sorted_by_score():
    xyz = torch.tensor([[0.1, 0, 0], [0.9, 0.5, 0], [1.2, 0, 0], [1.8, 0, 0], [-0.5, 0, 0]])
    score = torch.tensor([1.0, 2.0, 0.5, 0.5, 3.0])
    keep = grid_nms(xyz, score, cell=1.0)
    assert keep.tolist() == [4, 1, 2]  # cells [-1, 0), [0, 1), [1, 2): 2 and 3 tie, 2 wins
    assert grid_nms(xyz, score, cell=10.0).tolist() == [4, 1]  # cells [-10, 0), [0, 10)
    assert grid_nms(xyz[:0], score[:0], cell=1.0).numel() == 0


def test_voxel_downsample_averages_and_returns_representatives():
    pts = np.array(
        [[0.01, 0.01, 0.01], [0.09, 0.09, 0.09], [0.04, 0.05, 0.05], [1.05, 0.0, 0.0]],
        dtype=np.float32,
    )
    v, rep = voxel_downsample(pts, 0.1)
    assert isinstance(v, np.ndarray) and v.shape == (2, 3)
    np.testing.assert_allclose(v[0], pts[:3].mean(0), atol=1e-6)
    np.testing.assert_allclose(v[1], pts[3], atol=1e-6)
    assert rep.tolist() == [2, 3]  # point 2 is nearest to the first voxel's mean


def test_crop_and_voxel_grid_kernels_match_their_numpy_and_torch_paths(monkeypatch):
    rng = np.random.default_rng(4)
    pts = rng.uniform(-60, 60, (20000, 3)).astype(np.float32)
    pts[::97] = np.nan
    compiled = crop(pts, 2.0, 50.0), voxel_downsample(pts, 0.5, crop(pts, 2.0, 50.0))
    monkeypatch.setattr(kernels, 'AVAILABLE', False)  # as where numba is not installed
    rows = crop(pts, 2.0, 50.0)
    assert np.array_equal(rows, compiled[0]) and 0 < len(rows) < len(pts)
    cloud, nearest = voxel_downsample(pts, 0.5, rows)
    np.testing.assert_allclose(cloud, compiled[1][0], atol=1e-6)
    assert np.array_equal(nearest, compiled[1][1])


def test_group_gathers_and_passes_gradients():
    pts = _cloud(50).unsqueeze(0).requires_grad_(True)
    idx = torch.tensor([[[0, 1], [49, 49]]])
    g = group(pts, idx)
    assert g.shape == (1, 2, 2, 3) and torch.equal(g[0, 1, 0], pts[0, 49])
    g.sum().backward()
    assert pts.grad[0, 49].tolist() == [2.0, 2.0, 2.0]


def test_grid_nms_keeps_each_cells_best_and_backends_agree_on_ties():
    xyz = torch.tensor([[0.1, 0.1, 0.1], [0.4, 0.2, 0.1], [1.2, 0.1, 0.1], [0.3, 0.3, 0.3]])
    score = torch.tensor([0.5, 0.9, 0.7, 0.9])
    for backend in ('numba', 'torch'):
        # cell (0,0,0) holds 0, 1, 3: 1 and 3 tie at 0.9, the lower index wins
        assert grid_nms(xyz, score, 1.0, backend=backend).tolist() == [1, 2]
    rng = np.random.default_rng(0)
    pts = torch.from_numpy(rng.uniform(-5, 5, (5000, 3))).float()
    ties = torch.from_numpy(rng.integers(0, 5, 5000)).float()  # many equal scores
    assert torch.equal(
        grid_nms(pts, ties, 1.0, backend='numba'), grid_nms(pts, ties, 1.0, backend='torch')
    )


def test_invalid_arguments_raise():
    pts = _cloud(10).unsqueeze(0)
    with pytest.raises(ValueError, match='radius'):
        ball_query(pts, pts, 0.0, 4)
    with pytest.raises(ValueError, match='exceeds'):
        farthest_point_sampling(pts, 11)
    with pytest.raises(ValueError, match='backend'):
        knn(pts, pts, 2, backend='faiss')


def test_ball_query_backends_agree_on_mixed_density():
    # a dense blob (balls with more points than samples), a sparse halo (fewer: padding) and
    # a centre far from every point (the nearest)
    rng = np.random.default_rng(3)
    dense = rng.normal(0.0, 0.5, (3000, 3))
    sparse = rng.uniform(-8.0, 8.0, (1000, 3))
    pts = torch.from_numpy(np.concatenate([dense, sparse])).float().unsqueeze(0)
    centers = torch.cat([pts[:, ::8], torch.tensor([[[50.0, 0.0, 0.0]]])], dim=1)
    a = ball_query(pts, centers, 1.0, 32, backend='numba')
    b = ball_query(pts, centers, 1.0, 32, backend='torch')
    assert torch.equal(a, b)
