"""Compiled CPU kernels (numba) for the per-point loops of a scan: a pass or two, no temporaries.

The torch versions of the same operations (``skd_ros.nn.skd_fast_net``, ``skd_ros.nn.ops``) run on
any device and stay the reference; on the CPU these kernels give the same results (to float
rounding: they accumulate in float64) several times faster, because a scan's work there is
dominated by memory passes and per-op overhead, not arithmetic. Cells are grouped by hashing
(O(N)), never by sorting the points. Each kernel is compiled once per machine (``cache=True``:
under ``__pycache__``, or numba's user cache where the package is read-only) and runs
single-threaded and without the GIL: safe from any thread, a node's executor keeps running
beside it, and callers can run independent calls side by side (``skd_fast``'s scales).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np

try:
    import numba
except ImportError:  # an image with CUDA torch only: the torch paths run, these kernels do not
    numba = None

AVAILABLE = numba is not None  # False: ``skd_ros.nn.ops`` takes its torch/numpy paths

_KEY_BASE = 1 << 20  # cells per axis in a packed key
_HALF = _KEY_BASE // 2  # a cloud may span up to this many cells per axis (262 km at 0.5 m)
_JIT = {'cache': True, 'error_model': 'numpy', 'nogil': True}  # no division checks, no GIL


def _compiled(inline: bool = False) -> Callable:
    """Return ``numba.njit`` with this module's options (without numba: a stub that says so)."""
    if numba is None:
        return _unavailable
    return numba.njit(inline='always', **_JIT) if inline else numba.njit(**_JIT)


def _unavailable(function: Callable) -> Callable:
    @functools.wraps(function)
    def missing(*args, **kwargs):
        name = function.__name__
        raise RuntimeError(f'skd_ros.nn.kernels.{name} needs numba (pip install numba)')

    return missing


@_compiled(inline=True)
def _pack(cx: int, cy: int, cz: int) -> int:
    """One int64 per cell, in lexicographic order of (cx, cy, cz) in [-_HALF, _HALF)."""
    return ((cx + _HALF) * _KEY_BASE + (cy + _HALF)) * _KEY_BASE + (cz + _HALF)


@_compiled()
def _scaled(points: np.ndarray, edge: float) -> np.ndarray:
    """``points / edge`` in float32, as torch divides a float32 cloud (so: the same cells)."""
    e = np.float32(edge)
    grid = np.empty((points.shape[0], 3), np.float32)
    for i in range(points.shape[0]):
        for k in range(3):
            grid[i, k] = np.float32(points[i, k]) / e
    return grid


@_compiled()
def _cells(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return cells (N,3) of points in cell units relative to the lowest, keys (N,), lowest (3,).

    Raises ValueError when the cloud spans too many cells for a key.
    """
    n = grid.shape[0]
    cell = np.empty((n, 3), np.int64)
    low = np.zeros(3, np.int64)
    for k in range(3):
        lo, hi = 0, 0
        for i in range(n):
            c = math.floor(grid[i, k])
            cell[i, k] = c
            lo, hi = (c, c) if i == 0 else (min(lo, c), max(hi, c))
        if hi - lo >= _HALF - 1:
            raise ValueError('the cloud spans too many grid cells (> 524286 on an axis)')
        low[k] = lo
        for i in range(n):
            cell[i, k] -= lo
    key = np.empty(n, np.int64)
    for i in range(n):
        key[i] = _pack(cell[i, 0], cell[i, 1], cell[i, 2])
    return cell, key, low


@_compiled()
def _group(key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return group ids (N,) of equal ``key`` values (>= 0), the keys (G,) and a hash table.

    Groups are numbered by first appearance; the open-addressing table maps key -> id (``_find``).
    """
    n = key.shape[0]
    bits = 1
    while (1 << bits) < 2 * n:
        bits += 1
    mask = (1 << bits) - 1
    slot_key = np.full(1 << bits, -1, np.int64)
    slot_id = np.empty(1 << bits, np.int64)
    group = np.empty(n, np.int64)
    keys = np.empty(n, np.int64)
    g = 0
    for j in range(n):
        s = _slot(key[j], bits)
        while slot_key[s] != -1 and slot_key[s] != key[j]:
            s = (s + 1) & mask
        if slot_key[s] == -1:
            slot_key[s], slot_id[s] = key[j], g
            keys[g] = key[j]
            g += 1
        group[j] = slot_id[s]
    return group, keys[:g], slot_key, slot_id


@_compiled(inline=True)
def _slot(key: int, bits: int) -> int:
    """Fibonacci hashing: the top ``bits`` bits of key * 2^64 / golden ratio."""
    return np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(64 - bits))


@_compiled(inline=True)
def _find(slot_key: np.ndarray, slot_id: np.ndarray, bits: int, key: int) -> int:
    """Return the id of ``key`` in a ``_group`` hash table of 2^``bits`` slots; -1 if absent."""
    mask = slot_key.shape[0] - 1
    s = _slot(key, bits)
    while slot_key[s] != -1:
        if slot_key[s] == key:
            return slot_id[s]
        s = (s + 1) & mask
    return -1


@_compiled()
def _buckets(label: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Return each label's rows, a counting sort: label c's are members[start[c]:start[c+1]]."""
    start = np.zeros(count + 1, np.int64)
    for i in range(label.shape[0]):
        start[label[i] + 1] += 1
    for c in range(count):
        start[c + 1] += start[c]
    members = np.empty(label.shape[0], np.int64)
    fill = start[:count].copy()
    for i in range(label.shape[0]):
        members[fill[label[i]]] = i
        fill[label[i]] += 1
    return start, members


@_compiled(inline=True)
def _bits(table: np.ndarray) -> int:
    return int(np.log2(table.shape[0]))


@_compiled()
def local_shape(
    cloud: np.ndarray, rows: np.ndarray, edge: float, weight: np.ndarray, out: np.ndarray
) -> None:
    """Write ``skd_fast``'s 10 shape features of scale ``edge`` at ``cloud[rows]`` into ``out``.

    The quantities of ``skd_ros.nn.skd_fast_net._local_shape``: point moments (each point's
    times its ``weight``, (N,)) summed per cell (about the cell centre, in cell units),
    interpolated trilinearly at each point from the 8 cells around it, then the count, spread,
    shape ratios and eigenvalues of that neighbourhood. Points that share a base cell (the
    first of their 8) share its 8 shifted cell moments.
    """
    grid = _scaled(cloud, edge)
    cell, key, low = _cells(grid)  # cells relative to ``low``
    group, keys, slot_key, slot_id = _group(key)
    sums = np.zeros((keys.shape[0], 10))
    for i in range(grid.shape[0]):
        a = grid[i, 0] - (cell[i, 0] + low[0]) - 0.5
        b = grid[i, 1] - (cell[i, 1] + low[1]) - 0.5
        c = grid[i, 2] - (cell[i, 2] + low[2]) - 0.5
        s, w = sums[group[i]], weight[i]
        s[0] += w
        s[1] += w * a
        s[2] += w * b
        s[3] += w * c
        s[4] += w * a * a
        s[5] += w * a * b
        s[6] += w * a * c
        s[7] += w * b * b
        s[8] += w * b * c
        s[9] += w * c * c
    # each point's base cell is its own cell or the one below on each axis (an octant bit)
    m = rows.shape[0]
    frac = np.empty((m, 3))
    base_of = np.empty(m, np.int64)
    base_id = np.full(keys.shape[0] * 8, -1, np.int64)
    base_key = np.empty(m, np.int64)
    bases = 0
    half = np.float32(0.5)
    for j in range(m):
        i = rows[j]
        octant = 0
        for k in range(3):
            p = np.float32(grid[i, k] - half)
            frac[j, k] = p - math.floor(p)
            octant = octant * 2 + (math.floor(p) < cell[i, k] + low[k])
        slot = group[i] * 8 + octant
        if base_id[slot] < 0:
            base_id[slot] = bases
            bx, by, bz = octant >> 2, (octant >> 1) & 1, octant & 1
            base_key[bases] = _pack(cell[i, 0] - bx, cell[i, 1] - by, cell[i, 2] - bz)
            bases += 1
        base_of[j] = base_id[slot]
    # the points grouped by base: each base's 8 shifted cells are computed once and used while
    # they are in cache
    start, members = _buckets(base_of, bases)
    bits = _bits(slot_key)
    v = np.empty((8, 10))
    moments = np.zeros((m, 10))  # of each point's neighbourhood, about its base cell's centre
    for t in range(bases):
        for corner in range(8):  # the corner cell's moments about the base's centre (0/1 away)
            cx, cy, cz = corner >> 2, (corner >> 1) & 1, corner & 1
            corner_key = base_key[t] + (cx * _KEY_BASE + cy) * _KEY_BASE + cz
            g = _find(slot_key, slot_id, bits, corner_key)
            if g < 0:
                v[corner, :] = 0.0
                continue
            s = sums[g]
            v[corner, 0] = s[0]
            v[corner, 1] = s[1] + s[0] * cx
            v[corner, 2] = s[2] + s[0] * cy
            v[corner, 3] = s[3] + s[0] * cz
            v[corner, 4] = s[4] + (2 * s[1] + s[0] * cx) * cx
            v[corner, 5] = s[5] + s[1] * cy + s[2] * cx + s[0] * cx * cy
            v[corner, 6] = s[6] + s[1] * cz + s[3] * cx + s[0] * cx * cz
            v[corner, 7] = s[7] + (2 * s[2] + s[0] * cy) * cy
            v[corner, 8] = s[8] + s[2] * cz + s[3] * cy + s[0] * cy * cz
            v[corner, 9] = s[9] + (2 * s[3] + s[0] * cz) * cz
        for r in range(start[t], start[t + 1]):
            j = members[r]
            fx, fy, fz = frac[j, 0], frac[j, 1], frac[j, 2]
            for corner in range(8):
                w = (fx if corner >> 2 else 1.0 - fx) * (fy if (corner >> 1) & 1 else 1.0 - fy)
                w *= fz if corner & 1 else 1.0 - fz
                for k in range(10):
                    moments[j, k] += w * v[corner, k]
    _shape_features(moments, frac, out)


@_compiled()
def cell_weights(cloud: np.ndarray, edge: float) -> np.ndarray:
    """Each point's 1 / (points of ``cloud`` (N,3) in its grid cell of ``edge``) (N,) float64."""
    _, key, _ = _cells(_scaled(cloud, edge))
    group, keys, _, _ = _group(key)
    count = np.zeros(keys.shape[0])
    for i in range(group.shape[0]):
        count[group[i]] += 1.0
    weight = np.empty(group.shape[0])
    for i in range(group.shape[0]):
        weight[i] = 1.0 / count[group[i]]
    return weight


@_compiled()
def _shape_features(moments: np.ndarray, frac: np.ndarray, out: np.ndarray) -> None:
    """Write the 10 features (M,10) of neighbourhood ``moments`` (M,10) into ``out``.

    The moments are about each point's base cell centre, the point at ``frac`` (M,3) from it.
    Two loops: the arithmetic (which the compiler vectorises), then the transcendental calls.
    """
    m = moments.shape[0]
    q, p, r, trace = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    for j in range(m):
        inv = 1.0 / max(moments[j, 0], 1e-6)
        mx, my, mz = moments[j, 1] * inv, moments[j, 2] * inv, moments[j, 3] * inv
        xx = max(moments[j, 4] * inv - mx * mx, 0.0)
        xy = moments[j, 5] * inv - mx * my
        xz = moments[j, 6] * inv - mx * mz
        yy = max(moments[j, 7] * inv - my * my, 0.0)
        yz = moments[j, 8] * inv - my * mz
        zz = max(moments[j, 9] * inv - mz * mz, 0.0)
        t = max(xx + yy + zz, 1e-9)
        inv_t = 1.0 / t
        # the covariance's eigenvalues in closed form (Smith 1961): q + 2 p cos(phi + k 2pi/3)
        mean = (xx + yy + zz) / 3
        spread = ((xx - mean) ** 2 + (yy - mean) ** 2 + (zz - mean) ** 2) / 6
        scale = max(math.sqrt(spread + (xy * xy + xz * xz + yz * yz) / 3), 1e-12)
        inv_p = 1.0 / scale
        a, d, f = (xx - mean) * inv_p, (yy - mean) * inv_p, (zz - mean) * inv_p
        b, c, e = xy * inv_p, xz * inv_p, yz * inv_p
        det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
        q[j], p[j], r[j], trace[j] = mean, scale, min(max(det / 2, -1.0), 1.0), t
        out[j, 1] = 12 * t  # ~1 for points spread uniformly
        out[j, 2] = zz * inv_t
        out[j, 3] = 2 * math.sqrt(((xx - yy) / 2) ** 2 + xy * xy) * inv_t
        out[j, 4] = math.sqrt(xz * xz + yz * yz) * inv_t
        out[j, 8] = frac[j, 2] - mz  # the point's height above the neighbourhood mean
        out[j, 9] = math.sqrt((mx - frac[j, 0]) ** 2 + (my - frac[j, 1]) ** 2)
    half_root3 = math.sqrt(3.0) / 2
    for j in range(m):
        cos = math.cos(math.acos(r[j]) / 3)
        sin = math.sqrt(max(1.0 - cos * cos, 0.0))  # phi in [0, pi/3]: sin >= 0
        largest = q[j] + 2 * p[j] * cos
        smallest = q[j] + 2 * p[j] * (-0.5 * cos - half_root3 * sin)  # cos(phi + 2pi/3)
        middle = 3 * q[j] - largest - smallest
        out[j, 0] = math.log1p(max(moments[j, 0], 1e-6))
        out[j, 5] = max(smallest, 0.0) / trace[j]
        out[j, 6] = max(middle, 0.0) / trace[j]
        out[j, 7] = max(largest, 0.0) / trace[j]


@_compiled()
def order_keys(points: np.ndarray) -> np.ndarray:
    """Keys (N,) int64 whose ascending order is ``skd_ros.nn.ops._order_rank``'s order.

    A hash of the 1 mm-quantised coordinates, then the row: the same integer arithmetic as
    the torch version (wrapping int64 products, arithmetic shifts).
    """
    key = np.empty(points.shape[0], np.int64)
    for i in range(points.shape[0]):
        q0 = np.int64(np.rint(np.float64(points[i, 0]) * 1000.0))
        q1 = np.int64(np.rint(np.float64(points[i, 1]) * 1000.0))
        q2 = np.int64(np.rint(np.float64(points[i, 2]) * 1000.0))
        h = (q0 * np.int64(73856093)) ^ (q1 * np.int64(19349663)) ^ (q2 * np.int64(83492791))
        h = (h ^ (h >> 17)) * np.int64(0x2545F491)
        h = (h ^ (h >> 13)) & np.int64(0x7FFFFFFF)
        key[i] = h * np.int64(1 << 31) + i
    return key


@_compiled()
def ball_query(points: np.ndarray, centers: np.ndarray, radius: float, s: int) -> np.ndarray:
    """Return ``skd_ros.nn.ops.ball_query``'s idx (M,s) int64 for one cloud.

    The first ``s`` points within ``radius`` of each centre in ``order_keys`` order, padded with
    the first found (none found: the nearest point). The points are bucketed on a ``radius``
    grid, so each centre scans its 27 cells only.
    """
    n, m = points.shape[0], centers.shape[0]
    rank = order_keys(points)
    cell, key, low = _cells(_scaled(points, radius))
    group, keys, slot_key, slot_id = _group(key)
    start, members = _buckets(group, keys.shape[0])  # cell c: members[start[c]:start[c + 1]]
    bits = _bits(slot_key)
    r2 = np.float32(radius) * np.float32(radius)
    centre_cells = _scaled(centers, radius)
    idx = np.empty((m, s), np.int64)
    found = np.empty(n, np.int64)
    found_rank = np.empty(n, np.int64)
    for j in range(m):
        x, y, z = centers[j, 0], centers[j, 1], centers[j, 2]
        c0 = np.empty(3, np.int64)
        for k in range(3):
            c0[k] = math.floor(centre_cells[j, k]) - low[k]
        count = 0
        inside = abs(c0[0]) < _HALF - 1 and abs(c0[1]) < _HALF - 1 and abs(c0[2]) < _HALF - 1
        for d in range(27 if inside else 0):
            c = _find(
                slot_key,
                slot_id,
                bits,
                _pack(c0[0] + d // 9 - 1, c0[1] + (d // 3) % 3 - 1, c0[2] + d % 3 - 1),
            )
            if c < 0:
                continue
            for t in range(start[c], start[c + 1]):
                i = members[t]
                dx = np.float32(points[i, 0] - x)
                dy = np.float32(points[i, 1] - y)
                dz = np.float32(points[i, 2] - z)
                if dx * dx + dy * dy + dz * dz <= r2:
                    found[count] = i
                    found_rank[count] = rank[i]
                    count += 1
        if count == 0:
            idx[j, :] = _nearest(points, x, y, z)
            continue
        keep = np.argsort(found_rank[:count])[:s]
        for k in range(s):
            idx[j, k] = found[keep[k]] if k < keep.shape[0] else found[keep[0]]
    return idx


@_compiled()
def _nearest(points: np.ndarray, x: float, y: float, z: float) -> int:
    """Return the row of the point nearest (x, y, z) (ties: the lower row)."""
    best, best_d = 0, np.inf
    for i in range(points.shape[0]):
        d = (points[i, 0] - x) ** 2 + (points[i, 1] - y) ** 2 + (points[i, 2] - z) ** 2
        if d < best_d:
            best, best_d = i, d
    return best


@_compiled()
def farthest_point_sampling(points: np.ndarray, first: int, m: int) -> np.ndarray:
    """Return ``skd_ros.nn.ops.farthest_point_sampling``'s m rows (m,) int64, from row ``first``.

    Squared distances in float32 as the torch loop computes them; ties: the lower row.
    """
    n = points.shape[0]
    best = np.full(n, np.inf, np.float32)
    idx = np.empty(m, np.int64)
    cur = first
    for i in range(m):
        idx[i] = cur
        x, y, z = points[cur, 0], points[cur, 1], points[cur, 2]
        far, far_d = 0, np.float32(-1.0)
        for j in range(n):
            dx, dy, dz = points[j, 0] - x, points[j, 1] - y, points[j, 2] - z
            d = dx * dx + dy * dy + dz * dz
            if d < best[j]:
                best[j] = d
            if best[j] > far_d:
                far, far_d = j, best[j]
        cur = far
    return idx


@_compiled()
def grid_nms(points: np.ndarray, score: np.ndarray, edge: float) -> np.ndarray:
    """Return ``skd_ros.nn.ops.grid_nms``: each ``edge`` cube's best-scoring point, best first.

    Ties: the lower index within a cube; in lexicographic order of their cubes in the output.
    """
    _, key, _ = _cells(_scaled(points, edge))
    group, keys, _, _ = _group(key)
    best = np.full(keys.shape[0], -1, np.int64)
    for i in range(points.shape[0]):
        b = best[group[i]]
        if b < 0 or score[i] > score[b]:
            best[group[i]] = i
    by_cell = best[np.argsort(keys)]
    order = np.argsort(-score[by_cell], kind='mergesort')  # stable: ties stay in cell order
    return by_cell[order]


@_compiled()
def crop(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Return the rows (K,) int64 of finite points (N,>=3) within [min_range, max_range] m."""
    rows = np.empty(points.shape[0], np.int64)
    k = 0
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
            r = math.sqrt(x * x + y * y + z * z)
            if min_range <= r <= max_range:
                rows[k] = i
                k += 1
    return rows[:k]


@_compiled()
def split_rows_at_x_cell(
    points: np.ndarray, rows: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """Split ``rows`` (ascending) at a plane of ``voxel`` cells near the median x.

    Returns (rows whose cell lies below the plane, the others), both ascending: no cell has
    rows on both sides, and every cell of the first comes before every cell of the second in
    ``voxel_grid``'s lexicographic order, so the two halves' grids concatenated are the whole's.
    The cells are computed as ``voxel_grid`` computes them (float64 x / voxel, floored).
    """
    k = rows.shape[0]
    step = max(1, k // 1024)
    sample = np.empty((k + step - 1) // step)
    for j in range(sample.shape[0]):
        sample[j] = np.float64(points[rows[j * step], 0]) / voxel
    plane = math.floor(np.median(sample))
    low = np.empty(k, np.int64)
    high = np.empty(k, np.int64)
    n_low, n_high = 0, 0
    for j in range(k):
        if math.floor(np.float64(points[rows[j], 0]) / voxel) < plane:
            low[n_low] = rows[j]
            n_low += 1
        else:
            high[n_high] = rows[j]
            n_high += 1
    return low[:n_low], high[:n_high]


@_compiled()
def voxel_grid(
    points: np.ndarray, rows: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """Grid-average the points ``points[rows]`` on a ``voxel`` grid (``ops.voxel_downsample``).

    Returns (averages (V,3) float32 in lexicographic order of their cells, the row of
    ``points`` nearest each average (V,) int64, ties to the lower row; ``rows`` ascending).
    The cells and sums are float64, as 3DFeat-Net's preprocessing in torch computed them.
    """
    k = rows.shape[0]
    grid = np.empty((k, 3))
    for j in range(k):
        for a in range(3):
            grid[j, a] = np.float64(points[rows[j], a]) / voxel
    _, key, _ = _cells(grid)
    group, keys, _, _ = _group(key)
    v = keys.shape[0]
    position = np.empty(v, np.int64)  # a group's place in lexicographic order of the cells
    position[np.argsort(keys)] = np.arange(v)
    sums = np.zeros((v, 4))
    for j in range(k):
        g = position[group[j]]
        for a in range(3):
            sums[g, a] += points[rows[j], a]
        sums[g, 3] += 1.0
    mean = np.empty((v, 3))
    for g in range(v):
        for a in range(3):
            mean[g, a] = sums[g, a] / sums[g, 3]
    best = np.full(v, np.inf)
    nearest = np.empty(v, np.int64)
    for j in range(k):  # rows ascend: the first at the least distance is the lower row
        g = position[group[j]]
        d = 0.0
        for a in range(3):
            d += (points[rows[j], a] - mean[g, a]) ** 2
        if d < best[g]:
            best[g], nearest[g] = d, rows[j]
    return mean.astype(np.float32), nearest


@_compiled()
def ransac_hypotheses(
    source: np.ndarray, target: np.ndarray, triples: np.ndarray, threshold_sq: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC's 3-point hypotheses and their inlier counts, for ``skd_ros.registration.ransac``.

    For each triple (T,3) of correspondences ``source[i] <-> target[i]`` (N,3) float64: the
    least-squares rotation (T,3,3) and translation (T,3) of its three pairs (Horn's quaternion
    method, the same proper rotation as Kabsch's SVD with its reflection fix), and the number of
    correspondences it brings within ``sqrt(threshold_sq)`` (strictly).
    """
    t_count = triples.shape[0]
    rotations = np.empty((t_count, 3, 3))
    translations = np.empty((t_count, 3))
    counts = np.zeros(t_count, np.int64)
    cov = np.empty((3, 3))
    quad = np.empty((4, 4))
    vectors = np.empty((4, 4))
    for h in range(t_count):
        s_mean, t_mean = np.zeros(3), np.zeros(3)
        for k in range(3):
            for a in range(3):
                s_mean[a] += source[triples[h, k], a] / 3
                t_mean[a] += target[triples[h, k], a] / 3
        cov[:] = 0.0
        for k in range(3):
            for a in range(3):
                for b in range(3):
                    cov[a, b] += (source[triples[h, k], a] - s_mean[a]) * (
                        target[triples[h, k], b] - t_mean[b]
                    )
        _horn_rotation(cov, quad, vectors, rotations[h])
        r = rotations[h]
        for a in range(3):
            translations[h, a] = t_mean[a] - (
                r[a, 0] * s_mean[0] + r[a, 1] * s_mean[1] + r[a, 2] * s_mean[2]
            )
        count = 0
        for i in range(source.shape[0]):
            d2 = 0.0
            for a in range(3):
                moved = (
                    r[a, 0] * source[i, 0]
                    + r[a, 1] * source[i, 1]
                    + r[a, 2] * source[i, 2]
                    + translations[h, a]
                )
                d2 += (moved - target[i, a]) ** 2
            count += d2 < threshold_sq
        counts[h] = count
    return counts, rotations, translations


@_compiled(inline=True)
def _horn_rotation(
    cov: np.ndarray, quad: np.ndarray, vectors: np.ndarray, rotation: np.ndarray
) -> None:
    """Write the rotation maximising trace(R cov) (``cov`` = sum s t^T) into ``rotation``.

    Horn (1987): the unit quaternion is the top eigenvector of a symmetric 4x4 matrix of
    ``cov``, found by cyclic Jacobi rotations (``quad`` and ``vectors``: scratch).
    """
    sxx, sxy, sxz = cov[0, 0], cov[0, 1], cov[0, 2]
    syx, syy, syz = cov[1, 0], cov[1, 1], cov[1, 2]
    szx, szy, szz = cov[2, 0], cov[2, 1], cov[2, 2]
    quad[0, 0], quad[0, 1], quad[0, 2], quad[0, 3] = (
        sxx + syy + szz,
        syz - szy,
        szx - sxz,
        sxy - syx,
    )
    quad[1, 1], quad[1, 2], quad[1, 3] = sxx - syy - szz, sxy + syx, szx + sxz
    quad[2, 2], quad[2, 3] = -sxx + syy - szz, syz + szy
    quad[3, 3] = -sxx - syy + szz
    for a in range(4):
        for b in range(a):
            quad[a, b] = quad[b, a]
    vectors[:] = 0.0
    for a in range(4):
        vectors[a, a] = 1.0
    scale = 0.0
    for a in range(4):
        for b in range(4):
            scale += quad[a, b] ** 2
    for _ in range(50):
        off = 0.0
        for a in range(4):
            for b in range(a + 1, 4):
                off += quad[a, b] ** 2
        if off <= 1e-30 * scale:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                if quad[p, q] == 0.0:
                    continue
                theta = (quad[q, q] - quad[p, p]) / (2 * quad[p, q])
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1))
                t = t if theta >= 0 else -t
                c = 1.0 / math.sqrt(t * t + 1)
                s = t * c
                for k in range(4):  # columns p, q of quad, then rows p, q
                    kp, kq = quad[k, p], quad[k, q]
                    quad[k, p], quad[k, q] = c * kp - s * kq, s * kp + c * kq
                for k in range(4):
                    pk, qk = quad[p, k], quad[q, k]
                    quad[p, k], quad[q, k] = c * pk - s * qk, s * pk + c * qk
                for k in range(4):
                    vp, vq = vectors[k, p], vectors[k, q]
                    vectors[k, p], vectors[k, q] = c * vp - s * vq, s * vp + c * vq
    top = 0
    for a in range(1, 4):
        if quad[a, a] > quad[top, top]:
            top = a
    w, x, y, z = vectors[0, top], vectors[1, top], vectors[2, top], vectors[3, top]
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    rotation[0, 0] = w * w + x * x - y * y - z * z
    rotation[0, 1] = 2 * (x * y - w * z)
    rotation[0, 2] = 2 * (x * z + w * y)
    rotation[1, 0] = 2 * (x * y + w * z)
    rotation[1, 1] = w * w - x * x + y * y - z * z
    rotation[1, 2] = 2 * (y * z - w * x)
    rotation[2, 0] = 2 * (x * z - w * y)
    rotation[2, 1] = 2 * (y * z + w * x)
    rotation[2, 2] = w * w - x * x - y * y + z * z
