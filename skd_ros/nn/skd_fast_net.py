"""skd_fast: a forward-only student of SKD that scores points from their local shape alone.

SKD's likelihood needs the 3DFeat-Net's detection branch, its description branch and the
saliency's backward pass at every candidate (~90 % of a scan's cost). The student predicts that
likelihood from cheap, yaw-invariant statistics of the points around each candidate, so the
3DFeat-Net runs only at the K keypoints it keeps. Features (``shape_features``), per scale ``h``
in ``scales`` (a smooth neighbourhood about 2h wide, interpolated from an h grid): its point
count, spread, vertical share, horizontal anisotropy, tilt coupling and normalised eigenvalues,
and the point's offset from its mean (height and horizontal distance); plus the range and height
of the point in the sensor frame. A small MLP
maps them to SKD's logit; it is trained by distillation (``skd_ros.train.fast_loop``). The
weights file names the SKD and 3DFeat-Net files it was distilled for (SHA-256).
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from skd_ros.nn import kernels, threads
from skd_ros.nn.featnet import config_from_dict, load_weights, save_weights
from skd_ros.nn.featnet_infer import ONEDNN_LINEAR
from skd_ros.nn.ops import use_kernel
from skd_ros.nn.skd_net import file_sha256

DEFAULT_FAST_WEIGHTS = Path(__file__).resolve().parents[1] / 'weights' / 'skd_fast.pt'
POINT_FEATURES = 2  # first: the point's log range and height in the sensor frame
SCALE_FEATURES = 10  # per scale: 8 of the neighbourhood's shape, 2 of the point in it
VERTICAL_SHARE = POINT_FEATURES + 2  # zz / trace at the first of ``scales`` (1 m when shipped)
_KEY_BASE = 1 << 20  # cells per axis in a key (+-5e5 cells: 250 km at 0.5 m)


@dataclass(frozen=True)
class FastConfig:
    """Grid edges (m) of the shape features, the MLP's width, how point counts enter.

    ``relative_count``: each scale's log point count less its median over the scan, so that a
    uniformly thinner scan gives the same features (files without the field: absolute counts).
    ``density_cell`` > 0: each point weighs 1 / (points in its grid cell of that edge, m) in
    the moments, so a neighbourhood counts the cells it occupies, which thinning or a coarser
    grid change less than its points (files without the field: 0, every point weighs 1).
    """

    scales: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    hidden: int = 64
    relative_count: bool = False
    density_cell: float = 0.0

    def __post_init__(self) -> None:
        if not self.scales or min(self.scales) <= 0 or self.hidden < 1 or self.density_cell < 0:
            raise ValueError(
                f'FastConfig: scales must be > 0, hidden >= 1, density_cell >= 0: {self}'
            )

    @property
    def feature_dim(self) -> int:
        """Width of ``shape_features``' rows."""
        return POINT_FEATURES + len(self.scales) * SCALE_FEATURES


def shape_features(
    cloud: torch.Tensor,
    scales: tuple[float, ...],
    rows: torch.Tensor | None = None,
    backend: str = 'auto',
    density_cell: float = 0.0,
) -> torch.Tensor:
    """Features (M, 2 + 10 len(scales)) float32 of the points ``rows`` of ``cloud`` (N,3).

    ``rows`` None: every point. The cell moments are summed over all points; only the rows
    asked for are interpolated. ``density_cell`` > 0: each point's moments weigh 1 / (points in
    its cell of that edge) (``FastConfig``). On the CPU the kernels ``skd_ros.nn.kernels``
    compute them (the same values to float rounding, ~5x faster); elsewhere torch.
    """
    cloud = cloud.float()
    at = cloud if rows is None else cloud[rows]
    parts = [at.norm(dim=1, keepdim=True).log1p(), at[:, 2:3]]
    if use_kernel(backend, cloud):  # backend: one of ops.KERNEL_BACKENDS
        parts += _local_shapes_cpu(cloud, rows, scales, density_cell)
    else:
        weight = _cell_weights(cloud, density_cell) if density_cell > 0 else None
        parts += [_local_shape(cloud, at, h, weight) for h in scales]
    return torch.cat(parts, dim=1)


def _local_shapes_cpu(
    cloud: torch.Tensor, rows: torch.Tensor | None, scales: tuple[float, ...], density_cell: float
) -> list[torch.Tensor]:
    """``kernels.local_shape`` at every scale, the scales side by side (``nn.threads``)."""
    points = cloud.detach().contiguous().numpy()
    index = np.arange(len(points)) if rows is None else rows.cpu().numpy().astype(np.int64)
    if density_cell > 0:
        weight = kernels.cell_weights(points, density_cell)
    else:
        weight = np.ones(len(points))
    outs = [np.empty((len(index), SCALE_FEATURES), np.float32) for _ in scales]
    threads.run_parallel(
        [
            functools.partial(kernels.local_shape, points, index, h, weight, out)
            for h, out in zip(scales, outs, strict=True)
        ]
    )
    return [torch.from_numpy(out) for out in outs]


def _cell_key(cell: torch.Tensor) -> torch.Tensor:
    q = cell.long() + _KEY_BASE // 2
    return (q[:, 0] * _KEY_BASE + q[:, 1]) * _KEY_BASE + q[:, 2]


def _corner_keys(corners: torch.Tensor) -> torch.Tensor:
    """Key offsets (8,) of the 0/1 ``corners``: key(cell + corner) = key(cell) + offset."""
    c = corners.long()
    return (c[:, 0] * _KEY_BASE + c[:, 1]) * _KEY_BASE + c[:, 2]


def _moments(x: torch.Tensor) -> torch.Tensor:
    """Rows [1, x, y, z, xx, xy, xz, yy, yz, zz] (N,10) of offsets ``x`` (N,3)."""
    a, b, c = x.unbind(1)
    ones = torch.ones_like(a)
    return torch.stack([ones, a, b, c, a * a, a * b, a * c, b * b, b * c, c * c], dim=1)


_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # the six second moments
_UPPER = torch.tensor([3 * i + j for i, j in _PAIRS])  # their places in a flat 3x3
_LOWER = torch.tensor([3 * j + i for i, j in _PAIRS])  # the transposed places
_CORNERS = torch.cartesian_prod(*[torch.tensor([0.0, 1.0])] * 3)  # (8,3) trilinear corners


def _cell_weights(cloud: torch.Tensor, edge: float) -> torch.Tensor:
    """Each point's 1 / (points of ``cloud`` (N,3) in its grid cell of ``edge``) (N,)."""
    _, inverse, counts = torch.unique(
        _cell_key(torch.floor(cloud / edge)), return_inverse=True, return_counts=True
    )
    return 1.0 / counts[inverse].float()


def _local_shape(
    cloud: torch.Tensor, at: torch.Tensor, h: float, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Return the 10 features of scale ``h`` at the points ``at`` (M,3).

    Point moments (times ``weight`` (N,), if given) are summed per cell of edge ``h`` (about
    the cell centre, in cell units) and interpolated trilinearly at each point from the 8
    cells around it, shifted to the point: a smooth 2h-wide neighbourhood, so that the
    features move little when the grid does.
    """
    grid = cloud / h
    cell = torch.floor(grid)
    keys, inverse = torch.unique(_cell_key(cell), return_inverse=True)
    moments = _moments(grid - cell - 0.5)
    if weight is not None:
        moments = moments * weight[:, None]
    sums = grid.new_zeros(len(keys), 10).index_add_(0, inverse, moments)
    point = at / h - 0.5
    base = torch.floor(point)
    frac = point - base
    corners = _CORNERS.to(point.device)
    key = _cell_key(base)[None] + _corner_keys(corners)[:, None]  # (8,M): no carry between axes
    pos = torch.searchsorted(keys, key).clamp_max(len(keys) - 1)
    w = torch.stack([1 - frac, frac], dim=0)  # (2,M,3): the trilinear factors per axis
    weight = (w[:, None, None, :, 0] * w[None, :, None, :, 1] * w[None, None, :, :, 2]).reshape(
        8, -1
    )
    weighted = (weight * (keys[pos] == key))[..., None] * sums[pos]  # (8,M,10), about each centre
    # shift each corner cell's moments to the base cell's centre (by its 0/1 corner offset), as
    # one matrix product over the corners: rows 1, cx, cy, cz of sum_c w_c [..] S_c ...
    rows = torch.cat([torch.ones_like(corners[:, :1]), corners], dim=1).T  # (4,8)
    by_row = (rows @ weighted.reshape(8, -1)).reshape(4, -1, 10)
    acc = by_row[0].clone()
    upper, lower = _UPPER.to(point.device), _LOWER.to(point.device)
    cross = by_row[1:4, :, 1:4].permute(1, 2, 0).reshape(-1, 9)  # [m, 3i+j]: sum_c w S1_i c_j
    acc[:, 4:] += cross.index_select(1, upper) + cross.index_select(1, lower)
    pairs = _upper(corners[:, :, None] * corners[:, None, :], upper)  # (8,6): c_i c_j
    acc[:, 4:] += weighted[..., 0].T @ pairs
    acc[:, 1:4] += by_row[1:4, :, 0].T
    # ... then all of them to the point, at -frac from that centre
    n, first, shift = acc[:, :1], acc[:, 1:4], -frac
    cross = (first[:, :, None] * shift[:, None, :]).reshape(-1, 9)
    acc[:, 4:] += cross.index_select(1, upper) + cross.index_select(1, lower)
    acc[:, 4:] += n * _upper(shift[:, :, None] * shift[:, None, :], upper)
    acc[:, 1:4] += n * shift
    count = acc[:, 0].clamp_min(1e-6)
    mean = acc[:, 1:4] / count[:, None]  # the neighbourhood mean relative to the point
    cov = acc[:, 4:] / count[:, None] - _upper(mean[:, :, None] * mean[:, None, :], upper)
    xx, xy, xz, yy, yz, zz = cov.unbind(1)
    xx, yy, zz = xx.clamp_min(0), yy.clamp_min(0), zz.clamp_min(0)
    eig = _symmetric_eigenvalues(xx, xy, xz, yy, yz, zz).clamp_min(0)
    trace = (xx + yy + zz).clamp_min(1e-9)
    half_gap_xy = torch.sqrt(((xx - yy) / 2).square() + xy.square())
    return torch.stack(
        [
            count.log1p(),
            12 * trace,  # ~1 for points spread uniformly
            zz / trace,
            2 * half_gap_xy / trace,
            torch.sqrt(xz.square() + yz.square()) / trace,
            eig[:, 0] / trace,
            eig[:, 1] / trace,
            eig[:, 2] / trace,
            -mean[:, 2],  # the point's height above the neighbourhood mean
            mean[:, :2].norm(dim=1),
        ],
        dim=1,
    )


def _upper(matrix: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """Return the six ``_PAIRS`` entries (M,6) of symmetric (M,3,3) matrices."""
    return matrix.flatten(1).index_select(1, upper)


def _symmetric_eigenvalues(xx, xy, xz, yy, yz, zz) -> torch.Tensor:
    """Ascending eigenvalues (V,3) of symmetric 3x3 matrices, closed form (Smith 1961)."""
    q = (xx + yy + zz) / 3
    off = xy.square() + xz.square() + yz.square()
    p = torch.sqrt(((xx - q).square() + (yy - q).square() + (zz - q).square() + 2 * off) / 6)
    p = p.clamp_min(1e-12)
    a, d, f = (xx - q) / p, (yy - q) / p, (zz - q) / p
    b, c, e = xy / p, xz / p, yz / p
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    phi = torch.acos((det / 2).clamp(-1, 1)) / 3
    largest = q + 2 * p * torch.cos(phi)
    smallest = q + 2 * p * torch.cos(phi + 2 * math.pi / 3)
    return torch.stack([smallest, 3 * q - largest - smallest, largest], dim=1)


class SkdFastNet(nn.Module):
    """Standardised shape features -> MLP -> SKD's keypoint logit."""

    def __init__(self, config: FastConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or FastConfig()
        self.register_buffer('feature_mean', torch.zeros(c.feature_dim))
        self.register_buffer('feature_std', torch.ones(c.feature_dim))
        self.mlp = nn.Sequential(
            nn.Linear(c.feature_dim, c.hidden),
            nn.ReLU(),
            nn.Linear(c.hidden, c.hidden),
            nn.ReLU(),
            nn.Linear(c.hidden, 1),
        )
        self.metadata: dict = {}

    def fit_standardisation(self, features: torch.Tensor) -> None:
        """Set the input standardisation from training features (M, F)."""
        self.feature_mean.copy_(features.mean(dim=0))
        self.feature_std.copy_(features.std(dim=0).clamp_min(1e-6))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Logits (M,) of feature rows (M, F).

        Inference on a CPU with oneDNN's fused linear (``featnet_infer.ONEDNN_LINEAR``) adds each
        bias and ReLU inside the matrix product: the same values, ~1.3-2x faster.
        """
        x = (features - self.feature_mean) / self.feature_std
        if torch.is_grad_enabled() or ONEDNN_LINEAR is None or x.device.type != 'cpu':
            return self.mlp(x).squeeze(-1)
        hidden, last = self.mlp[:-1:2], self.mlp[-1]  # the Linear + ReLU pairs, the head
        for layer in hidden:
            x = ONEDNN_LINEAR(x, layer.weight, layer.bias, 'relu', [], '')
        return last(x).squeeze(-1)

    def features(self, cloud: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Return the MLP's input (M, F) at the points ``rows`` of ``cloud`` (N,3) (None: all).

        ``shape_features``; with ``relative_count`` each count column less its median over
        ``rows`` (every point at inference, a random sample of them in training).
        """
        features = shape_features(
            cloud, self.config.scales, rows, density_cell=self.config.density_cell
        )
        if self.config.relative_count and len(features):
            counts = [POINT_FEATURES + SCALE_FEATURES * s for s in range(len(self.config.scales))]
            features[:, counts] -= features[:, counts].median(dim=0).values
        return features

    # -- weights ----------------------------------------------------------------------------
    def save(self, path: str | Path, skd_sha256: str, featnet_sha256: str, **metadata) -> None:
        """Write config, state dict, the teacher's and 3DFeat-Net's SHA-256 and ``metadata``."""
        save_weights(self, path, skd_sha256=skd_sha256, featnet_sha256=featnet_sha256,
                     metadata=metadata)  # fmt: skip

    @classmethod
    def load(
        cls,
        path: str | Path = DEFAULT_FAST_WEIGHTS,
        featnet_path: str | Path | None = None,
        device: str = 'cpu',
    ) -> SkdFastNet:
        """Load ``path``; warn when ``featnet_path`` is not the 3DFeat-Net of its teacher.

        The student's score does not use the 3DFeat-Net, but it learnt which points suit that
        network's descriptors: another one still runs, with a warning.
        """
        model = load_weights(path, 'skd_fast', lambda c: cls(config_from_dict(FastConfig, c)),
                             keys=('skd_sha256', 'featnet_sha256'))  # fmt: skip
        shas = model.metadata
        if featnet_path is not None and file_sha256(featnet_path) != shas['featnet_sha256']:
            warnings.warn(
                f'{path}: distilled for the 3DFeat-Net with sha256 '
                f'{shas["featnet_sha256"][:16]}..., not {featnet_path}; its keypoints may '
                'suit that network less (skd_train fast distils a new student)',
                stacklevel=2,
            )
        return model.to(device).eval()
