"""Point-cloud saliency of a descriptor network (SKD, Tinchev et al. 2021, Sec. III-A).

Interpretation of ``S(P) = F_l . dF_l/dP`` for 3DFeat-Net, a per-centre network: every candidate
point ``c_i`` is a centre with its own ball-query neighbourhood, and ``F_l(c_i)`` is the output of
description layer ``l`` there (all samples x channels for layers 1-3, the 32 pre-normalisation
outputs for layer 4). The contraction over the feature domain ``Omega_l`` gives
``S = sum_w F_w dF_w/dP = d(0.5 ||F_l||^2)/dP``, an (N, 3) field, computed for all candidates at
once from ``E = sum_i 0.5 ||F_l(c_i)||^2``:

- ``mode='center'`` (default): the gradient w.r.t. each candidate's own position as the centre of
  its neighbourhood (the offsets ``(p_k - c_i) / r``), neighbours held fixed. Because each centre
  enters only its own term of ``E``, one backward pass gives every ``S_i``. In eval mode that
  pass is written out by hand (``featnet_infer``: ReLU masks, transposed matrix products, each
  max-pool's gradient to its argmax) and fused with the forward pass in cache-sized blocks;
  ``autograd_saliency`` is the generic reference it is tested against.
- ``mode='points'``: the gradient w.r.t. the input points, each point collecting the terms of all
  neighbourhoods it appears in (and its own as a centre), read at the candidates.

Then ``s_i = -sum_j S_ij (x_ij - median_j) r_i`` with the per-axis median of the candidates and
``r_i = ||x_i - median||``, standardised to zero mean and unit variance within the cloud. The
ELF-3D score is ``||S_i||`` (ELF differentiates the squared feature-map norm too). The orientation
is the 3DFeat-Net's regressed one, treated as a constant (the descriptor as the pipeline uses it).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch

from skd_ros.nn.featnet import FeatNet
from skd_ros.nn.featnet_infer import infer

LAYERS = (1, 2, 3, 4)
MODES = ('center', 'points')
CACHE_SIZE = 32
_memo: list[OrderedDict[tuple, SaliencyResult]] = []  # the active memo, inside ``memoised()``


@dataclass
class SaliencyResult:
    """Per-candidate outputs; tensors are detached, on the cloud's device.

    ``initial`` {layer: (M,3)} S_i; ``score`` {layer: (M,)} standardised s_i; ``descriptor``
    (M,D) L2-normalised; ``orientation`` (M,2).
    """

    initial: dict[int, torch.Tensor]
    score: dict[int, torch.Tensor]
    descriptor: torch.Tensor
    orientation: torch.Tensor


def check_layers(layers: tuple[int, ...], mode: str) -> None:
    """Raise ``ValueError`` for a layer outside 1..4 or an unknown mode."""
    if not layers or any(layer not in LAYERS for layer in layers):
        raise ValueError(f'saliency layers must be in {LAYERS}, got {layers}')
    if mode not in MODES:
        raise ValueError(f'saliency mode must be one of {MODES}, got {mode!r}')


def median_weighted_score(initial: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """``s_i = -sum_j S_ij (x_ij - median_j) r_i``, standardised within the cloud -> (M,)."""
    centred = xyz - xyz.median(dim=0).values
    radius = centred.norm(dim=1)
    raw = -(initial * centred).sum(dim=1) * radius
    return standardise(raw)


def standardise(x: torch.Tensor) -> torch.Tensor:
    """Zero mean, unit variance (a constant vector becomes zeros)."""
    if x.numel() < 2:
        return torch.zeros_like(x)
    return (x - x.mean()) / x.std().clamp_min(1e-12)


def compute_saliency(
    model: FeatNet,
    cloud: torch.Tensor,
    candidates: torch.Tensor,
    layers: tuple[int, ...] = (4,),
    mode: str = 'center',
    dtype: torch.dtype | None = None,
) -> SaliencyResult:
    """Saliency of ``cloud`` (N,3) at the points ``candidates`` (M,) int64.

    Mode 'center' with a model in eval mode runs ``featnet_infer.infer`` (one ball query, the
    analytic backward pass, its wide layers in ``dtype``); anything else runs
    ``autograd_saliency``, the reference, to which the analytic pass is equal in fp32.
    """
    check_layers(layers, mode)
    if mode != 'center' or model.training:
        return autograd_saliency(model, cloud, candidates, layers, mode)
    points = cloud.detach()
    out = infer(model, points, points[candidates], layers, dtype)
    xyz = points[candidates]
    initial = out['center_grad']
    return SaliencyResult(
        initial=initial,
        score={layer: median_weighted_score(initial[layer], xyz) for layer in layers},
        descriptor=out['descriptor'],
        orientation=out['orientation'],
    )


def autograd_saliency(
    model: FeatNet,
    cloud: torch.Tensor,
    candidates: torch.Tensor,
    layers: tuple[int, ...] = (4,),
    mode: str = 'center',
    chunk: int = 2048,
) -> SaliencyResult:
    """Compute the saliency by generic autograd, in chunks of ``chunk`` centres (any mode/model).

    Runs with gradients enabled even when called under ``torch.inference_mode``; the cloud is
    cloned so that autograd may save it. One forward pass per chunk serves every layer.
    """
    check_layers(layers, mode)
    with torch.inference_mode(False), torch.enable_grad():
        points = cloud.detach().clone()[None]
        centers = points[:, candidates]
        with torch.no_grad():
            orientation = model.detect(points, centers)['orientation']
        grads = {layer: [] for layer in layers}
        point_grads = {layer: torch.zeros_like(points) for layer in layers}
        descriptors = []
        for start in range(0, centers.shape[1], chunk):
            part = slice(start, start + chunk)
            if mode == 'center':
                support, leaf = points, centers[:, part].clone().requires_grad_(True)
                local = leaf
            else:
                leaf = points.clone().requires_grad_(True)
                support, local = leaf, leaf[:, candidates[part]]
            out = model.describe(support, local, orientation[:, part], return_activations=True)
            descriptors.append(out['descriptor'].detach()[0])
            for n, layer in enumerate(layers):
                energy = 0.5 * out['activations'][layer - 1].square().sum()
                (grad,) = torch.autograd.grad(energy, leaf, retain_graph=n < len(layers) - 1)
                if mode == 'center':
                    grads[layer].append(grad[0])
                else:
                    point_grads[layer] += grad
        xyz = centers[0]
        initial = {}
        for layer in layers:
            if mode == 'center':
                initial[layer] = torch.cat(grads[layer])
            else:
                initial[layer] = point_grads[layer][0, candidates]
        return SaliencyResult(
            initial=initial,
            score={layer: median_weighted_score(initial[layer], xyz) for layer in layers},
            descriptor=torch.cat(descriptors),
            orientation=orientation[0],
        )


def _fingerprint(*tensors: torch.Tensor) -> str:
    digest = hashlib.sha1()
    for t in tensors:
        digest.update(t.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


@contextmanager
def memoised() -> Iterator[None]:
    """Let ``cached_saliency`` memoise its results inside this block (nested blocks share one).

    For evaluations, which run several saliency detectors on the same clouds. Outside it every
    call computes: a live stream never repeats a cloud, so a memo would only cost the hashing,
    the memory and, on a repeated test cloud, a detector that looks faster than it is.
    """
    _memo.append(_memo[-1] if _memo else OrderedDict())
    try:
        yield
    finally:
        _memo.pop()


def cached_saliency(
    model: FeatNet,
    cloud: torch.Tensor,
    candidates: torch.Tensor,
    mode: str = 'center',
    layers: tuple[int, ...] = LAYERS,
    dtype: torch.dtype | None = None,
) -> SaliencyResult:
    """``compute_saliency``, memoised on (weights, cloud, candidates, mode, dtype) in a block.

    Detectors that share the saliency (``saliency``, ``elf``, ``skd``, the layer sweep) and
    repeated calls on the same cloud with another K (the evaluation) then pay for it once: a
    cached result that has every requested layer is returned. Each layer costs a backward
    pass, so a detector that needs one asks for one (``skd``). The last ``CACHE_SIZE`` results
    are kept.
    """
    if not _memo:
        return compute_saliency(model, cloud, candidates, layers, mode, dtype)
    cache = _memo[-1]
    key = (
        mode,
        dtype,
        _fingerprint(model.desc_out.linear.weight, model.desc_mlp1[0].linear.weight),
        _fingerprint(cloud, candidates),
    )
    if key in cache and set(layers) <= set(cache[key].score):
        cache.move_to_end(key)
        return cache[key]
    result = compute_saliency(model, cloud, candidates, layers, mode, dtype)
    cache[key] = result
    while len(cache) > CACHE_SIZE:
        cache.popitem(last=False)
    return result
