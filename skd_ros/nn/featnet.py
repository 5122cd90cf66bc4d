"""3DFeat-Net (Yew & Lee, ECCV 2018) in pure PyTorch: detection and description branches.

Layers are channels-last ``Linear`` over the last dimension (faster than 1x1 ``Conv2d`` on CPU);
in eval mode each Linear+BatchNorm pair runs as one folded Linear. Orientation convention: the
regressed unit vector (cos t, sin t) is a direction in the input frame, and the description
branch rotates each neighbourhood by -t about z, so that rotating the cloud by a yaw and the
orientation with it leaves the descriptor unchanged (the reference writes the rotation by +t;
the sign only flips what the detector learns). Max-pools over the samples use ``max`` with
indices: its backward writes one sample per channel where ``amax``'s splits the gradient between
ties through full-size masks (40 % of a training step on a 2-core CPU); the gradients are the
same, since tied samples are the ball query's padded repeats of one point. The inference-only
fused path (folded layers in cache-sized blocks, bf16, the analytic saliency) is
``skd_ros.nn.featnet_infer``.
"""

from __future__ import annotations

import functools
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from skd_ros.nn.ops import ball_query, group

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / 'weights' / 'featnet.pt'
EVAL_BLOCK_CENTERS = 256  # centres per MLP block in eval mode: 256x64 rows per matrix product
PRECISIONS = ('auto', 'fp32', 'bf16')
_CPU_BF16_FLAGS = ('amx_bf16', 'avx512_bf16')  # bf16 matrix products in hardware


def inference_dtype(precision: str, device: str | torch.device) -> torch.dtype:
    """Return the dtype of ``featnet_infer.infer``'s wide layers for ``precision`` on ``device``.

    'auto' is bf16 where the hardware multiplies bf16 matrices natively (CUDA with bf16
    support, x86 CPUs with AMX or AVX-512 BF16) and fp32 elsewhere, where bf16 would be slower.
    """
    if precision not in PRECISIONS:
        raise ValueError(f'precision must be one of {PRECISIONS}, got {precision!r}')
    if precision != 'auto':
        return torch.bfloat16 if precision == 'bf16' else torch.float32
    if torch.device(device).type == 'cuda':
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
    return torch.bfloat16 if cpu_has_bf16() else torch.float32


@functools.cache  # a fact of the machine: read /proc/cpuinfo once
def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bf16 matrices in hardware (AMX or AVX-512 BF16)."""
    try:
        flags = Path('/proc/cpuinfo').read_text().split()
    except OSError:  # not Linux: stay with fp32
        return False
    return any(flag in flags for flag in _CPU_BF16_FLAGS)


def to_orientation_frame(offsets: torch.Tensor, orientation: torch.Tensor) -> torch.Tensor:
    """Rotate neighbourhood offsets (..., 3) by -t about z: into the orientation's frame.

    ``orientation``: unit (cos t, sin t) (..., 2), broadcastable against ``offsets``' leading
    dimensions (the training path and the fused inference, ``featnet_infer``, both use this).
    """
    cos, sin = orientation[..., :1], orientation[..., 1:]
    ox, oy = offsets[..., :1], offsets[..., 1:2]
    return torch.cat([cos * ox + sin * oy, cos * oy - sin * ox, offsets[..., 2:]], dim=-1)


class WeightsError(ValueError):
    """A weights file is missing, unreadable or does not fit the model."""


def check_weights_file(path: str | Path) -> None:
    """Refuse a weights file whose zip records fail their CRC32 (``WeightsError``).

    ``torch.load`` does not check them: a .pt with flipped bytes in a tensor loads as other
    weights. Every loader here calls this first.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError) as exc:
        raise WeightsError(f'{path}: not a torch weights file (no readable zip: {exc})') from None
    if bad is not None:
        raise WeightsError(f'{path}: corrupt weights file (record {bad} fails its CRC check)')


def save_weights(model: nn.Module, path: str | Path, **fields) -> None:
    """Write ``model``'s config, its fp32 state dict and ``fields`` (metadata, ...) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.detach().float().cpu() if v.is_floating_point() else v.cpu()
        for k, v in model.state_dict().items()
    }
    torch.save({'config': asdict(model.config), 'state_dict': state, **fields}, path)


def load_weights(
    path: str | Path, kind: str, build: Callable[[dict], nn.Module], keys: tuple[str, ...] = ()
) -> nn.Module:
    """Return the model ``build(config)`` makes from a ``save_weights`` file, its state loaded.

    ``model.metadata``: the file's metadata and its string fields ``keys``. A missing, corrupt
    or unreadable file, or one that does not fit, is a ``WeightsError`` naming ``kind``.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f'{path}: {kind} weights file not found')
    check_weights_file(path)
    try:
        blob = torch.load(path, map_location='cpu', weights_only=True)
        model = build(blob['config'])
        model.load_state_dict(blob['state_dict'])
        stored = {key: str(blob[key]) for key in keys}
    except Exception as exc:  # unpickling/shape/key problems all mean a bad file
        raise WeightsError(f'{path}: not a valid {kind} weights file ({exc})') from exc
    model.metadata = {**blob.get('metadata', {}), **stored}
    return model


def config_from_dict(cls: type, values: dict, **extra):
    """Rebuild the config dataclass ``cls`` stored in a weights file (``asdict``).

    Lists become tuples again (``torch.save`` keeps tuples as lists); keys ``cls`` does not
    have are ignored (files from other versions); ``extra`` fields are passed as they are.
    """
    names = {f.name for f in fields(cls)}
    kept = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in names}
    return cls(**kept, **extra)


@dataclass(frozen=True)
class FeatNetConfig:
    """Architecture of 3DFeat-Net; defaults are the paper's (Yew & Lee, ECCV 2018)."""

    radius: float = 2.0
    num_samples: int = 64
    descriptor_dim: int = 32
    detect_mlp1: tuple[int, ...] = (64, 128, 256)
    detect_mlp2: tuple[int, ...] = (128, 64)
    describe_mlp1: tuple[int, ...] = (32, 64)
    describe_mlp2: tuple[int, ...] = (128,)
    bn_momentum: float = 0.1
    chunk_centers: int = 2048  # centres per detect() chunk (eval: at most EVAL_BLOCK_CENTERS)

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.num_samples < 1 or self.descriptor_dim < 1:
            raise ValueError(
                f'FeatNetConfig: radius, num_samples, descriptor_dim must be > 0: {self}'
            )
        if self.chunk_centers < 1:
            raise ValueError(f'FeatNetConfig.chunk_centers must be >= 1, got {self.chunk_centers}')


class LinearBN(nn.Module):
    """Linear (no bias) + BatchNorm over the last dim, optional ReLU; BN folded in eval mode."""

    def __init__(self, c_in: int, c_out: int, relu: bool = True, momentum: float = 0.1):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=False)
        self.bn = nn.BatchNorm1d(c_out, momentum=momentum)
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply to the last dim of ``x`` (..., c_in) -> (..., c_out)."""
        y = self.affine(x)
        # in place: saves a pass over a fresh buffer; autograd-safe (neither Linear nor
        # BatchNorm needs its output for the backward pass)
        return F.relu(y, inplace=True) if self.relu else y

    def affine(self, x: torch.Tensor) -> torch.Tensor:
        """Linear + BatchNorm without the ReLU (callers that max-pool apply it after the max)."""
        if self.training:
            return self._batch_norm(self.linear(x))
        weight, bias = self.folded()
        return F.linear(x, weight, bias)

    def affine_concat(self, x: torch.Tensor, pooled: torch.Tensor) -> torch.Tensor:
        """``affine(cat([x, pooled.expand_as(x)], -1))`` without building the concatenation.

        ``pooled`` (..., 1, c) is the same for every sample: its half of the matrix product runs
        once per centre instead of once per sample (3DFeat-Net's tiled max-pool feature).
        """
        c = x.shape[-1]
        if self.training:
            weight = self.linear.weight
            return self._batch_norm(F.linear(x, weight[:, :c]) + F.linear(pooled, weight[:, c:]))
        weight, bias = self.folded()
        return F.linear(x, weight[:, :c]) + F.linear(pooled, weight[:, c:], bias)

    def _batch_norm(self, y: torch.Tensor) -> torch.Tensor:
        """Training-mode BatchNorm1d over every leading position of ``y`` (..., c_out)."""
        return self.bn(y.reshape(-1, y.shape[-1])).reshape(y.shape)

    def folded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Linear weight and bias with the batch norm's running statistics folded in."""
        scale = self.bn.weight * torch.rsqrt(self.bn.running_var + self.bn.eps)
        bias = self.bn.bias - self.bn.running_mean * scale
        return self.linear.weight * scale.unsqueeze(1), bias


def _mlp(channels: list[int], momentum: float) -> nn.Sequential:
    pairs = zip(channels[:-1], channels[1:], strict=True)
    return nn.Sequential(*[LinearBN(a, b, momentum=momentum) for a, b in pairs])


class FeatNet(nn.Module):
    """3DFeat-Net: ``detect`` (attention, orientation) and ``describe`` (32-D descriptors)."""

    def __init__(self, config: FeatNetConfig | None = None):
        super().__init__()
        self.config = config or FeatNetConfig()
        c, mom = self.config, self.config.bn_momentum
        self.det_mlp1 = _mlp([3, *c.detect_mlp1], mom)
        self.det_mlp2 = _mlp([c.detect_mlp1[-1], *c.detect_mlp2], mom)
        self.attention_head = nn.Linear(c.detect_mlp2[-1], 1)
        self.orientation_head = nn.Linear(c.detect_mlp2[-1], 2)
        self.desc_mlp1 = _mlp([3, *c.describe_mlp1], mom)
        self.desc_mlp2 = _mlp([2 * c.describe_mlp1[-1], *c.describe_mlp2], mom)
        self.desc_out = LinearBN(c.describe_mlp2[-1], c.descriptor_dim, relu=False, momentum=mom)

    # -- grouping ---------------------------------------------------------------------------
    def neighbourhoods(self, points: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
        """Offsets (B,M,S,3) of each centre's ball-query neighbours, divided by the radius."""
        return self._offsets(points, centers, self._ball(points, centers))

    def _offsets(self, points: torch.Tensor, centers: torch.Tensor, idx: torch.Tensor):
        return (group(points, idx) - centers.unsqueeze(2)) / self.config.radius

    # -- detection branch -------------------------------------------------------------------
    def detect(self, points: torch.Tensor, centers: torch.Tensor) -> dict[str, torch.Tensor]:
        """Attention (B,M) > 0 and orientation (B,M,2) unit vectors at ``centers``.

        One ball query for all centres; the MLP runs in chunks of ``chunk_centers`` (training:
        batch-norm statistics per chunk) or, in eval mode, of at most ``EVAL_BLOCK_CENTERS``
        so that each block's activations stay in the CPU cache (3x faster on CPU, same result).
        """
        return self._detect(points, centers, self._ball(points, centers))

    def _ball(
        self, points: torch.Tensor, centers: torch.Tensor, samples: int | None = None
    ) -> torch.Tensor:
        count = self.config.num_samples if samples is None else samples
        return ball_query(points, centers, self.config.radius, count)

    def _detect(self, points: torch.Tensor, centers: torch.Tensor, idx: torch.Tensor) -> dict:
        step = self.config.chunk_centers
        if not self.training:
            step = min(step, EVAL_BLOCK_CENTERS)
        parts = [
            self._detect_chunk(points, centers[:, s : s + step], idx[:, s : s + step])
            for s in range(0, centers.shape[1], step)
        ]
        return {
            'attention': torch.cat([p[0] for p in parts], dim=1),
            'orientation': torch.cat([p[1] for p in parts], dim=1),
        }

    def _detect_chunk(self, points: torch.Tensor, centers: torch.Tensor, idx: torch.Tensor):
        x = self._offsets(points, centers, idx)
        for layer in self.det_mlp1[:-1]:
            x = layer(x)
        # max(relu(y)) == relu(max(y)) exactly (relu is monotone): ReLU on the pooled feature only
        x = F.relu(self.det_mlp1[-1].affine(x).max(dim=2).values)
        x = self.det_mlp2(x)
        attention = F.softplus(self.attention_head(x).squeeze(-1))
        orientation = F.normalize(self.orientation_head(x), dim=-1, eps=1e-8)
        return attention, orientation

    # -- description branch -----------------------------------------------------------------
    def describe(
        self,
        points: torch.Tensor,
        centers: torch.Tensor,
        orientation: torch.Tensor | None = None,
        return_activations: bool = False,
    ) -> dict:
        """Describe ``centers``: L2-normalised descriptors (B,M,D).

        ``orientation`` (B,M,2) or None (no rotation). With ``return_activations`` also the
        four layers' outputs:
        [(B,M,S,32), (B,M,S,64), (B,M,S,128) before the max, (B,M,D) before normalising].
        """
        return self._describe(
            points, centers, self._ball(points, centers), orientation, return_activations
        )

    def _describe(self, points, centers, idx, orientation, return_activations: bool) -> dict:
        x = self._offsets(points, centers, idx)
        if orientation is not None:
            x = to_orientation_frame(x, orientation.unsqueeze(2))
        acts = []
        for layer in self.desc_mlp1:
            x = layer(x)
            acts.append(x)
        first, *rest = self.desc_mlp2  # its input: [x, max over samples of x] per sample
        x = F.relu(first.affine_concat(x, x.max(dim=2, keepdim=True).values), inplace=True)
        acts.append(x)
        for layer in rest:
            x = layer(x)
            acts.append(x)
        x = self.desc_out(x.max(dim=2).values)
        acts.append(x)
        out = {'descriptor': F.normalize(x, dim=-1, eps=1e-8)}
        if return_activations:
            out['activations'] = acts
        return out

    def forward(
        self, points: torch.Tensor, centers: torch.Tensor, describe_samples: int | None = None
    ) -> dict[str, torch.Tensor]:
        """Detect at ``centers``, then describe there with the regressed orientation.

        Same result as ``detect`` then ``describe``, with one ball query shared by both.
        ``describe_samples``: points per ball of the description only (``infer``'s
        ``num_samples``); the detection takes the first ``config.num_samples`` of them, exactly
        a query of that many.
        """
        samples = self.config.num_samples
        idx = self._ball(points, centers, max(samples, describe_samples or samples))
        det = self._detect(points, centers, idx[..., :samples])
        desc = self._describe(points, centers, idx, det['orientation'], False)
        return {**det, 'descriptor': desc['descriptor']}

    # -- weights ----------------------------------------------------------------------------
    def save(self, path: str | Path, **metadata) -> None:
        """Write config, fp32 state dict and ``metadata`` (steps, seed, ...) to ``path``."""
        save_weights(self, path, metadata=metadata)

    @classmethod
    def load(cls, path: str | Path = DEFAULT_WEIGHTS, device: str = 'cpu') -> FeatNet:
        """Load weights written by ``save`` -> model in eval mode on ``device``."""
        model = load_weights(path, 'FeatNet', lambda c: cls(config_from_dict(FeatNetConfig, c)))
        return model.to(device).eval()
