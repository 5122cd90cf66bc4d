"""SKD network (Tinchev et al. 2021, Sec. III-B): Phi on [s_i, PCA(f_i), context_i] -> logit.

``s_i`` is the standardised saliency (``skd_ros.nn.saliency``) of a fixed 3DFeat-Net, ``f_i`` its
descriptor reduced by a PCA fitted on training descriptors (whitened, ~90 % of the variance), and
``context_i`` the 2-D latent of the X-Conv context network (``skd_ros.nn.xconv``). The weights file
holds all three plus the SHA-256 of the 3DFeat-Net file they were trained for; ``SkdNet.load``
refuses (``WeightsError``) a different 3DFeat-Net unless told to only warn.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from skd_ros.nn.featnet import WeightsError, config_from_dict, load_weights, save_weights
from skd_ros.nn.saliency import check_layers
from skd_ros.nn.xconv import ContextConfig, ContextNet

DEFAULT_SKD_WEIGHTS = Path(__file__).resolve().parents[1] / 'weights' / 'skd.pt'


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class PCA(nn.Module):
    """Whitened PCA projection ``(f - mean) @ components.T / sqrt(variance)``."""

    def __init__(self, dim_in: int, dim_out: int) -> None:
        super().__init__()
        self.register_buffer('mean', torch.zeros(dim_in))
        self.register_buffer('components', torch.eye(dim_out, dim_in))
        self.register_buffer('variance', torch.ones(dim_out))
        self.register_buffer('explained_ratio', torch.ones(dim_out))

    @classmethod
    def fit(cls, x: torch.Tensor, variance: float = 0.9) -> PCA:
        """Fit on rows ``x`` (N,D); keep the fewest components explaining >= ``variance``."""
        if not 0 < variance <= 1 or x.ndim != 2 or x.shape[0] < 2:
            raise ValueError(f'PCA.fit: need (N>=2, D) data and 0 < variance <= 1, got {x.shape}')
        x = x.double()
        mean = x.mean(dim=0)
        eigval, eigvec = torch.linalg.eigh(torch.cov((x - mean).T))
        eigval, eigvec = eigval.flip(0).clamp_min(0), eigvec.flip(1)
        ratio = eigval / eigval.sum()
        d = int(torch.searchsorted(ratio.cumsum(0), torch.tensor(variance, dtype=ratio.dtype)))
        d = min(d + 1, x.shape[1])
        pca = cls(x.shape[1], d)
        pca.mean.copy_(mean.float())
        pca.components.copy_(eigvec[:, :d].T.float())
        pca.variance.copy_(eigval[:d].clamp_min(1e-12).float())
        pca.explained_ratio.copy_(ratio[:d].float())
        return pca

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        """Project (..., D) -> (..., d)."""
        return (f - self.mean) @ self.components.T / self.variance.sqrt()


@dataclass(frozen=True)
class SkdConfig:
    """Which saliency, which inputs, and the head's size."""

    layer: int = 4
    mode: str = 'center'
    descriptor_dim: int = 32
    pca_dim: int = 8
    hidden: int = 64
    use_saliency: bool = True
    use_descriptor: bool = True
    use_context: bool = True
    context: ContextConfig = field(default_factory=ContextConfig)

    def __post_init__(self) -> None:
        check_layers((self.layer,), self.mode)
        if not (self.use_saliency or self.use_descriptor or self.use_context):
            raise ValueError('SkdConfig: at least one of saliency/descriptor/context is needed')
        if min(self.descriptor_dim, self.pca_dim, self.hidden) < 1:
            raise ValueError(f'SkdConfig: sizes must be >= 1: {self}')

    @property
    def input_dim(self) -> int:
        """Width of Phi's input vector."""
        c = self
        return (
            int(c.use_saliency) + c.pca_dim * c.use_descriptor + c.context.latent * c.use_context
        )


class SkdNet(nn.Module):
    """PCA + context network + Phi; ``forward`` -> keypoint logits (B,N)."""

    def __init__(self, config: SkdConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or SkdConfig()
        self.pca = PCA(c.descriptor_dim, c.pca_dim)
        self.context = ContextNet(c.context)
        self.phi = nn.Sequential(
            nn.Linear(c.input_dim, c.hidden), nn.ReLU(), nn.Linear(c.hidden, 1)
        )
        self.metadata: dict = {}

    def features(
        self, xyz: torch.Tensor, saliency: torch.Tensor, descriptor: torch.Tensor
    ) -> torch.Tensor:
        """Phi's input (B,N,input_dim) from positions (B,N,3), s (B,N), descriptors (B,N,D)."""
        parts = []
        if self.config.use_saliency:
            parts.append(saliency.unsqueeze(-1))
        if self.config.use_descriptor:
            parts.append(self.pca(descriptor))
        if self.config.use_context:
            parts.append(self.context(xyz))
        return torch.cat(parts, dim=-1)

    def forward(
        self, xyz: torch.Tensor, saliency: torch.Tensor, descriptor: torch.Tensor
    ) -> torch.Tensor:
        """Keypoint logits (B,N); the likelihood is their sigmoid."""
        return self.phi(self.features(xyz, saliency, descriptor)).squeeze(-1)

    # -- weights ----------------------------------------------------------------------------
    def save(self, path: str | Path, featnet_sha256: str, **metadata) -> None:
        """Write config, state dict, the 3DFeat-Net SHA-256 and ``metadata`` to ``path``."""
        save_weights(self, path, featnet_sha256=featnet_sha256, metadata=metadata)

    @classmethod
    def load(
        cls,
        path: str | Path = DEFAULT_SKD_WEIGHTS,
        featnet_path: str | Path | None = None,
        strict_featnet: bool = True,
        device: str = 'cpu',
    ) -> SkdNet:
        """Load ``path``; with ``featnet_path`` check the 3DFeat-Net it was trained for.

        A mismatch raises ``WeightsError`` (``strict_featnet``) or warns.
        """

        def build(raw: dict) -> SkdNet:
            raw = dict(raw)
            context = config_from_dict(ContextConfig, raw.pop('context'))
            return cls(config_from_dict(SkdConfig, raw, context=context))

        model = load_weights(path, 'SKD', build, keys=('featnet_sha256',))
        expected = model.metadata['featnet_sha256']
        if featnet_path is not None:
            actual = file_sha256(featnet_path)
            if actual != expected:
                message = (
                    f'{path}: trained for the 3DFeat-Net with sha256 {expected[:16]}..., but '
                    f'{featnet_path} has sha256 {actual[:16]}...; retrain SKD for it '
                    '(skd_train skd) or use the matching featnet weights'
                )
                if strict_featnet:
                    raise WeightsError(message)
                warnings.warn(message, stacklevel=2)
        return model.to(device).eval()
