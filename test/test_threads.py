"""The kernels split over threads give the single-threaded kernels' results, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skd_ros.nn import kernels, ops, threads

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason='numba is not installed')


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _cloud(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, 15.0, (n, 3)).astype(np.float32)
    points[: n // 10, 0] = np.float32(3.0)  # a wall of points on one x plane: ties at the split
    return points


def test_run_parallel_keeps_the_order_of_the_calls(two_threads):
    calls = [lambda i=i: i * i for i in range(7)]
    assert threads.run_parallel(calls) == [i * i for i in range(7)]
    torch.set_num_threads(1)
    assert threads.run_parallel(calls) == [i * i for i in range(7)]


def test_split_rows_leave_no_cell_on_both_sides():
    points = _cloud(50_000, 1)
    rows = np.sort(np.random.default_rng(2).choice(len(points), 40_000, replace=False))
    low, high = kernels.split_rows_at_x_cell(points, rows, 0.2)
    assert len(low) and len(high) and len(low) + len(high) == len(rows)
    np.testing.assert_array_equal(np.sort(np.concatenate([low, high])), rows)
    cell = np.floor(points[:, 0].astype(np.float64) / 0.2)
    assert cell[low].max() < cell[high].min()
    assert abs(len(low) - len(high)) < 0.2 * len(rows)  # near the median: balanced halves


@pytest.mark.parametrize('voxel', [0.2, 0.5])
def test_voxel_grid_on_two_threads_is_the_single_thread_grid(two_threads, voxel):
    points = _cloud(60_000, 3)
    rows = np.arange(len(points))
    mean, nearest = ops.voxel_downsample(points, voxel)
    one_mean, one_nearest = kernels.voxel_grid(points, rows, voxel)
    assert len(mean) > 1000
    np.testing.assert_array_equal(mean, one_mean)
    np.testing.assert_array_equal(nearest, one_nearest)


def test_ball_query_on_two_threads_is_the_single_thread_query(two_threads):
    points = _cloud(30_000, 4)
    centers = points[::59][:512]
    idx = ops.ball_query(torch.from_numpy(points)[None], torch.from_numpy(centers)[None], 2.0, 64)
    np.testing.assert_array_equal(idx[0].numpy(), kernels.ball_query(points, centers, 2.0, 64))
