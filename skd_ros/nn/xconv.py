"""X-Conv (PointCNN, Li et al. NeurIPS 2018) and SKD's context network built from four of them.

X-Conv at a representative point p with neighbours p_1..p_K (its K nearest, sorted by distance,
p itself first): local coordinates d_k = (p_k - p) / scale are lifted by an MLP to C_delta
channels and concatenated with the neighbours' features; an MLP on all K local coordinates
predicts a K x K matrix X that weights and permutes the neighbours; the X-transformed (K, C)
block is convolved (one linear map over the flattened block) to C_out channels. All points are
representative points here (no down-sampling): the context is wanted at every candidate.
The output is equivariant to the order of the input points (same neighbour sets, same result).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from skd_ros.nn.ops import group, knn


class XConv(nn.Module):
    """X-Conv: (B,N,3) positions, (B,N,C_in) features, (B,N,K) neighbours -> (B,N,C_out)."""

    def __init__(self, c_in: int, c_out: int, k: int, c_delta: int, scale: float = 2.0) -> None:
        super().__init__()
        if min(c_out, k, c_delta) < 1 or c_in < 0 or scale <= 0:
            raise ValueError(f'XConv: bad sizes c_in={c_in} c_out={c_out} k={k} c_delta={c_delta}')
        self.k, self.scale = k, scale
        self.lift = nn.Sequential(
            nn.Linear(3, c_delta), nn.ReLU(), nn.Linear(c_delta, c_delta), nn.ReLU()
        )
        self.x_mlp = nn.Sequential(nn.Linear(3 * k, k * k), nn.ReLU(), nn.Linear(k * k, k * k))
        self.conv = nn.Sequential(nn.Linear(k * (c_delta + c_in), c_out), nn.ReLU())

    def forward(
        self, xyz: torch.Tensor, features: torch.Tensor | None, neighbors: torch.Tensor
    ) -> torch.Tensor:
        """Apply at every point; ``neighbors`` (B,N,>=K) indices, the first K are used."""
        idx = neighbors[..., : self.k]
        local = (group(xyz, idx) - xyz.unsqueeze(2)) / self.scale  # (B,N,K,3)
        lifted = self.lift(local)
        if features is not None:
            lifted = torch.cat([lifted, group(features, idx)], dim=-1)
        b, n, k, _ = local.shape
        transform = self.x_mlp(local.reshape(b, n, 3 * k)).reshape(b, n, k, k)
        return self.conv((transform @ lifted).reshape(b, n, -1))


@dataclass(frozen=True)
class ContextConfig:
    """Context network sizes: four X-Conv layers, then two FC layers to a ``latent``-D output."""

    channels: tuple[int, ...] = (16, 32, 48, 64)
    neighbors: int = 12
    c_delta: int = 8
    scale: float = 2.0  # m, divides local coordinates
    hidden: int = 32
    latent: int = 2
    height_scale: float = 2.0  # m, divides z, the one input feature

    def __post_init__(self) -> None:
        if len(self.channels) != 4 or min(self.channels) < 1:
            raise ValueError(f'ContextConfig.channels: need four sizes >= 1, got {self.channels}')
        if min(self.neighbors, self.c_delta, self.hidden, self.latent) < 1:
            raise ValueError(f'ContextConfig: sizes must be >= 1: {self}')


class ContextNet(nn.Module):
    """Per-point context latent (B,N,latent) of a cloud (B,N,3) (its own points as neighbours)."""

    def __init__(self, config: ContextConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or ContextConfig()
        c_in = [1, *c.channels[:-1]]
        self.layers = nn.ModuleList(
            XConv(a, b, c.neighbors, c.c_delta, c.scale)
            for a, b in zip(c_in, c.channels, strict=True)
        )
        self.fc = nn.Sequential(
            nn.Linear(c.channels[-1], c.hidden), nn.ReLU(), nn.Linear(c.hidden, c.latent)
        )

    def neighbors(self, xyz: torch.Tensor) -> torch.Tensor:
        """Return indices (B,N,K) of each point's K nearest points (itself first)."""
        k = min(self.config.neighbors, xyz.shape[1])
        return knn(xyz.detach(), xyz.detach(), k)[1]

    def forward(self, xyz: torch.Tensor, neighbors: torch.Tensor | None = None) -> torch.Tensor:
        """Latent (B,N,latent); pass ``neighbors`` to reuse a kNN."""
        if xyz.shape[1] < self.config.neighbors:
            raise ValueError(
                f'ContextNet: need at least {self.config.neighbors} points, got {xyz.shape[1]}'
            )
        idx = self.neighbors(xyz) if neighbors is None else neighbors
        x = xyz[..., 2:] / self.config.height_scale
        for layer in self.layers:
            x = layer(xyz, x, idx)
        return self.fc(x)
