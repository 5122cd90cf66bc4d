"""Point-cloud ops for 3DFeat-Net and SKD: ball query, kNN, FPS, radius NMS, voxel grid.

Pure torch (CPU and CUDA), vectorised and chunked. On the CPU the ball query and the voxel grid
run as compiled kernels (``skd_ros.nn.kernels``, the same results) and kNN uses Open3D's KD-tree
(``open3d.core.nns``): both ~5-15x faster there than dense torch ops.

Ball-query semantics (a deliberate choice): the reference takes the *first* ``num_samples`` points
found inside the ball, so its result depends on the input order. We take the first found in a
fixed pseudo-random order of the points that depends only on their coordinates (a hash of the
1 mm-quantised xyz), i.e. a uniform random subset of the ball that is the same whatever order the
cloud comes in. A random subset (not the nearest ``num_samples``) keeps the neighbourhood's
spatial extent at the full radius whatever the point density, so a descriptor trained on sparse
crops still sees 2 m neighbourhoods on a dense 0.2 m voxel grid. Padding follows the reference:
fewer than ``num_samples`` found -> repeat the first found; none found -> the nearest point.
"""

from __future__ import annotations

import functools

import numpy as np
import open3d as o3d
import torch

from skd_ros.nn import kernels, threads

_CDIST_CHUNK_ELEMENTS = 1 << 24  # distance-matrix entries per chunk on the dense path
_PARALLEL_VOXEL_ROWS = 20_000  # smaller clouds: one thread is quicker than two
NMS_MAX_NEIGHBORS = 50  # 3DFeat-Net's NMS: neighbours compared within the radius


def group(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather ``points`` (B,N,C) at ``idx`` (B,M,S) -> (B,M,S,C); differentiable in ``points``.

    Row copies (``index_select``) per cloud: 2-6x faster on CPU than ``gather`` with an
    expanded index.
    """
    b, m, s = idx.shape
    if b == 1:  # no stacking copy
        return points[0].index_select(0, idx.reshape(-1)).reshape(1, m, s, points.shape[-1])
    rows = [p.index_select(0, i.reshape(-1)) for p, i in zip(points, idx, strict=True)]
    return torch.stack(rows).reshape(b, m, s, points.shape[-1])


def _order_rank(points: torch.Tensor) -> torch.Tensor:
    """Rank (N,) of every point in a pseudo-random order defined by its coordinates alone."""
    q = torch.round(points.detach().double() * 1000.0).long()
    h = q[:, 0] * 73856093 ^ q[:, 1] * 19349663 ^ q[:, 2] * 83492791
    h = (h ^ (h >> 17)) * 0x2545F491
    h = (h ^ (h >> 13)) & 0x7FFFFFFF
    key = h * (1 << 31) + torch.arange(points.shape[0], device=points.device)
    rank = torch.empty_like(key)
    rank[torch.argsort(key)] = torch.arange(points.shape[0], device=points.device)
    return rank


KNN_BACKENDS = ('auto', 'open3d', 'torch')  # auto: Open3D's KD-tree on the CPU
KERNEL_BACKENDS = ('auto', 'numba', 'torch')  # auto: the compiled kernel on the CPU


def _use_cpu_backend(backend: str, backends: tuple[str, ...], *tensors: torch.Tensor) -> bool:
    """Tell whether to use the CPU backend ``backends[1]``: named, or 'auto' with CPU tensors."""
    if backend not in backends:
        raise ValueError(f'backend must be one of {backends}, got {backend!r}')
    on_cpu = all(t.device.type == 'cpu' for t in tensors)
    if backend == backends[1] and not on_cpu:
        raise ValueError(f'backend {backend} needs CPU tensors')
    return backend == backends[1] or (backend == 'auto' and on_cpu)


def use_kernel(backend: str, *tensors: torch.Tensor) -> bool:
    """Whether ``backend`` (one of ``KERNEL_BACKENDS``) means ``skd_ros.nn.kernels`` here.

    'auto' takes the kernels for CPU tensors where numba is installed (``kernels.AVAILABLE``).
    """
    if backend == 'auto' and not kernels.AVAILABLE:
        return False
    return _use_cpu_backend(backend, KERNEL_BACKENDS, *tensors)


def _float32_array(x: torch.Tensor) -> np.ndarray:
    """Return a CPU tensor's values as a contiguous float32 numpy array (for Open3D, kernels)."""
    return x.detach().contiguous().float().numpy()


def _o3d(x: torch.Tensor) -> o3d.core.Tensor:
    return o3d.core.Tensor(_float32_array(x))


def _knn_single(points, queries, k: int, backend: str = 'auto') -> torch.Tensor:
    """Return the indices (M,k) of the k nearest points, sorted by distance."""
    if _use_cpu_backend(backend, KNN_BACKENDS, points, queries):
        nns = o3d.core.nns.NearestNeighborSearch(_o3d(points))
        nns.knn_index()
        idx, _ = nns.knn_search(_o3d(queries), k)
        return torch.from_numpy(idx.numpy().astype(np.int64))
    chunk = max(1, _CDIST_CHUNK_ELEMENTS // max(1, points.shape[0]))
    out = [
        torch.cdist(queries[s : s + chunk], points).topk(k, largest=False).indices
        for s in range(0, queries.shape[0], chunk)
    ]
    return torch.cat(out)


def knn(
    points: torch.Tensor, queries: torch.Tensor, k: int, backend: str = 'auto'
) -> tuple[torch.Tensor, torch.Tensor]:
    """K nearest ``points`` (B,N,3) of each query (B,M,3) -> (dist (B,M,k), idx (B,M,k)).

    ``dist`` is Euclidean, ascending, and differentiable in both inputs.
    """
    if k > points.shape[1]:
        raise ValueError(f'knn: k={k} exceeds the number of points {points.shape[1]}')
    with torch.no_grad():
        idx = torch.stack(
            [_knn_single(p, q, k, backend) for p, q in zip(points, queries, strict=True)]
        )
    idx = idx.to(points.device)
    dist = (group(points, idx) - queries.unsqueeze(2)).norm(dim=-1)
    return dist, idx


def _ball_single(points, centers, radius: float, s: int, backend: str) -> torch.Tensor:
    """First ``s`` in-ball points per centre in rank order, padded; returns idx (M,s)."""
    if use_kernel(backend, points, centers):
        return torch.from_numpy(_ball_query_kernel(points, centers, radius, s))
    n, m = points.shape[0], centers.shape[0]
    rank = _order_rank(points)
    chunk = max(1, _CDIST_CHUNK_ELEMENTS // max(1, n))
    parts = []
    for start in range(0, m, chunk):
        d = torch.cdist(centers[start : start + chunk], points)
        key = torch.where(d <= radius, rank.to(d.dtype), torch.inf)
        val, pos = key.topk(min(s, n), largest=False)
        parts.append(torch.where(torch.isfinite(val), pos, -1))
    idx = torch.cat(parts)
    if idx.shape[1] < s:
        idx = torch.cat([idx, idx.new_full((m, s - idx.shape[1]), -1)], dim=1)
    empty = (idx >= 0).sum(dim=1) == 0
    if empty.any():
        idx[empty, 0] = _knn_single(points, centers[empty], 1, 'torch')[:, 0]
    return torch.where(idx >= 0, idx, idx[:, :1])


def _ball_query_kernel(points, centers, radius: float, s: int) -> np.ndarray:
    """``kernels.ball_query``, the centres split over the worker threads (the same result)."""
    cloud, centres = _float32_array(points), _float32_array(centers)
    parts = np.array_split(centres, min(threads.workers(), max(1, len(centres) // 64)))
    calls = [functools.partial(kernels.ball_query, cloud, part, radius, s) for part in parts]
    return np.concatenate(threads.run_parallel(calls))


def ball_query(
    points: torch.Tensor,
    centers: torch.Tensor,
    radius: float,
    num_samples: int,
    backend: str = 'auto',
) -> torch.Tensor:
    """Return indices (B,M,S) int64 of up to ``num_samples`` points within ``radius``.

    Semantics and padding: see the module docstring; both backends (``KERNEL_BACKENDS``) give
    the same result. Not differentiable (indices).
    """
    if radius <= 0 or num_samples < 1:
        raise ValueError(f'ball_query: radius={radius} and num_samples={num_samples} must be > 0')
    with torch.no_grad():
        idx = [
            _ball_single(p, c, radius, num_samples, backend)
            for p, c in zip(points, centers, strict=True)
        ]
    return torch.stack(idx).to(points.device)


def farthest_point_sampling(points: torch.Tensor, m: int, backend: str = 'auto') -> torch.Tensor:
    """Return indices (B,m) chosen by farthest-point sampling.

    It starts from the point farthest from the centroid, so the result does not depend on the
    input order. On the CPU the loop runs as a compiled kernel (``KERNEL_BACKENDS``; the same
    indices, ~13x faster than the torch loop's m small ops).
    """
    b, n, _ = points.shape
    if m > n:
        raise ValueError(f'farthest_point_sampling: m={m} exceeds the number of points {n}')
    p = points.detach()
    first = (p - p.mean(dim=1, keepdim=True)).square().sum(-1).argmax(dim=1)
    if use_kernel(backend, p):
        picked = [
            kernels.farthest_point_sampling(_float32_array(q), int(f), m)
            for q, f in zip(p, first, strict=True)
        ]
        return torch.from_numpy(np.stack(picked))
    idx = torch.empty(b, m, dtype=torch.int64, device=p.device)
    rows = torch.arange(b, device=p.device)
    cur = first
    best = torch.full((b, n), torch.inf, device=p.device, dtype=p.dtype)
    for i in range(m):
        idx[:, i] = cur
        best = torch.minimum(best, (p - p[rows, cur].unsqueeze(1)).square().sum(-1))
        cur = best.argmax(dim=1)
    return idx


def radius_nms(
    xyz: torch.Tensor, score: torch.Tensor, radius: float, max_neighbors: int = NMS_MAX_NEIGHBORS
) -> torch.Tensor:
    """Keep local score maxima (3DFeat-Net's NMS).

    A point is kept when no point among its ``max_neighbors`` nearest neighbours within
    ``radius`` scores higher (ties go to the lower index).

    Returns the kept indices (K,) sorted by score, descending.
    """
    n = xyz.shape[0]
    k = min(max_neighbors, n)
    dist, idx = knn(xyz.detach().unsqueeze(0), xyz.detach().unsqueeze(0), k)
    dist, idx = dist[0], idx[0]
    s = score.detach()
    sn = s[idx]
    own = torch.arange(n, device=xyz.device).unsqueeze(1)
    beats = (s.unsqueeze(1) > sn) | ((s.unsqueeze(1) == sn) & (own <= idx))
    keep = torch.nonzero((beats | (dist > radius)).all(dim=1)).squeeze(1)
    return keep[torch.argsort(s[keep], descending=True, stable=True)]


def grid_nms(
    xyz: torch.Tensor, score: torch.Tensor, cell: float, backend: str = 'auto'
) -> torch.Tensor:
    """Keep the best-scoring point of each ``cell``-sized cube of a grid (ties: lower index).

    A radius-free NMS: keypoints end at least a cell apart on average, so K of them spread over
    the scan instead of piling up where scores are high. Returns the kept indices sorted by
    score, descending (ties: in lexicographic order of their cells); both backends agree.
    """
    if xyz.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=xyz.device)
    if use_kernel(backend, xyz, score):
        keep = kernels.grid_nms(_float32_array(xyz), score.detach().contiguous().numpy(), cell)
        return torch.from_numpy(keep)
    key = torch.floor(xyz.detach() / cell).long()
    key = key - key.min(dim=0).values
    size = key.max(dim=0).values + 1
    flat = (key[:, 0] * size[1] + key[:, 1]) * size[2] + key[:, 2]
    order = torch.argsort(score.detach(), descending=True, stable=True)
    order = order[torch.argsort(flat[order], stable=True)]  # by cell, best first within each
    cells = flat[order]
    first = torch.ones_like(cells, dtype=torch.bool)
    first[1:] = cells[1:] != cells[:-1]
    best = order[first]
    return best[torch.argsort(score[best], descending=True, stable=True)]


def crop(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Return the rows (K,) int64 of finite points (N,>=3) within [min_range, max_range] m."""
    if kernels.AVAILABLE:
        return kernels.crop(points, min_range, max_range)
    finite = np.flatnonzero(np.isfinite(points[:, :3]).all(axis=1))
    distance = np.linalg.norm(points[finite, :3], axis=1)
    return finite[(distance >= min_range) & (distance <= max_range)]


def voxel_downsample(
    points: np.ndarray, voxel: float, rows: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Grid-average ``points[rows]`` ((N,3) float32; all rows if None) on a ``voxel`` grid.

    3DFeat-Net's test preprocessing. Returns (averaged points (V,3) float32, the row of
    ``points`` nearest each average (V,), ties to the lower row), so callers can map results
    back to the input. Voxels come in lexicographic order of their grid cell. The kernel
    ``kernels.voxel_grid`` where numba is installed, else ``_voxel_downsample_torch``: the same.
    """
    if voxel <= 0:
        raise ValueError(f'voxel_downsample: voxel={voxel} must be > 0')
    points = np.asarray(points, dtype=np.float32)
    rows = np.arange(len(points)) if rows is None else np.asarray(rows, dtype=np.int64)
    if kernels.AVAILABLE:
        return _voxel_grid_kernel(points, rows, voxel)
    mean, nearest = _voxel_downsample_torch(torch.from_numpy(points[rows, :3]), voxel)
    return mean.numpy(), rows[nearest.numpy()]


def _voxel_grid_kernel(
    points: np.ndarray, rows: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """``kernels.voxel_grid``, split at a plane of cells over two threads (the same result)."""
    if threads.workers() < 2 or len(rows) < _PARALLEL_VOXEL_ROWS:
        return kernels.voxel_grid(points, rows, voxel)
    halves = [h for h in kernels.split_rows_at_x_cell(points, rows, voxel) if len(h)]
    calls = [functools.partial(kernels.voxel_grid, points, half, voxel) for half in halves]
    grids = threads.run_parallel(calls)
    return np.concatenate([g[0] for g in grids]), np.concatenate([g[1] for g in grids])


def voxel_keys(points: torch.Tensor, voxel: float) -> torch.Tensor:
    """Return the key (N,) of each point's ``voxel_downsample`` cell, in the cells' order.

    Cells in float64, as both backends of the voxel grid compute them; one int64 per cell,
    lexicographic in the cell relative to the lowest one.
    """
    cell = torch.floor(points.detach().double() / voxel).long()
    cell = cell - cell.min(dim=0).values
    ext = cell.max(dim=0).values + 1
    return (cell[:, 0] * ext[1] + cell[:, 1]) * ext[2] + cell[:, 2]


def _voxel_downsample_torch(
    points: torch.Tensor, voxel: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return ``voxel_downsample``'s averages and nearest indices of (N,3), in torch."""
    p = points.detach().double()
    key = voxel_keys(p, voxel)
    _, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    v = counts.shape[0]
    mean = torch.zeros(v, 3, dtype=torch.float64).index_add_(0, inverse, p) / counts[:, None]
    d = (p - mean[inverse]).square().sum(1)
    dmin = torch.full((v,), torch.inf, dtype=torch.float64).scatter_reduce(
        0, inverse, d, reduce='amin'
    )
    candidate = torch.where(d == dmin[inverse], torch.arange(len(p)), len(p))
    nearest = torch.full((v,), len(p), dtype=torch.int64).scatter_reduce(
        0, inverse, candidate, reduce='amin'
    )
    return mean.to(points.dtype), nearest
