"""3DFeat-Net's fused inference: detection, description and centre saliency in one pass.

``infer`` runs a ``FeatNet`` in eval mode over cache-sized blocks of centres with every
Linear+BatchNorm folded into one matrix product, the hidden layers optionally in bf16, and the
saliency's gradient by an analytic backward pass instead of autograd. Inference only: training
uses ``FeatNet.detect``/``describe``, to which this is equal in fp32 (``test_featnet_infer.py``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812

from skd_ros.nn.featnet import (
    EVAL_BLOCK_CENTERS,
    FeatNet,
    LinearBN,
    cpu_has_bf16,
    to_orientation_frame,
)
from skd_ros.nn.ops import ball_query


@torch.no_grad()
def infer(
    net: FeatNet,
    points: torch.Tensor,
    centers: torch.Tensor,
    saliency_layers: tuple[int, ...] = (),
    dtype: torch.dtype | None = None,
    describe: bool = True,
    orientation: torch.Tensor | None = None,
    num_samples: int | None = None,
    radius: float | None = None,
) -> dict:
    """``net``'s eval-mode ``forward`` plus the centre saliency, in cache-sized blocks.

    ``points`` (N,3), ``centers`` (M,3), one cloud. Returns ``attention`` (M,),
    ``orientation`` (M,2), and with ``describe`` ``descriptor`` (M,D) and ``center_grad``
    {layer: (M,3)}: the gradient of ``0.5 ||F_l||^2`` w.r.t. each centre with its
    neighbours and orientation fixed (``skd_ros.nn.saliency``, mode 'center'), by an
    analytic backward pass through the folded layers instead of autograd (same values to
    float rounding in the points' dtype, the default). ``dtype`` bfloat16 runs the hidden
    layers' matrix products in bf16 (4x fp32 on a CPU with AMX); each branch's first
    layer, the heads, the descriptor output and the gradient sums stay in the points'
    dtype. A known ``orientation`` (M,2) skips the detection branch (``attention`` NaN).
    ``num_samples``: points per ball of the description branch, the network's trained
    ``config.num_samples`` if None; the detection branch always takes the trained count (the
    first of the ball's points in the ball query's order, as a query of that count returns).
    ``radius``: the balls' radius in metres, the trained ``config.radius`` if None; offsets are
    divided by it, so the network sees a larger ball as a coarser copy of the trained one.
    """
    if net.training:
        raise RuntimeError('infer is eval-mode only; train with FeatNet.detect/describe')
    if saliency_layers and not describe:
        raise ValueError('infer: saliency needs the description branch')
    m = centers.shape[0]
    out = {'attention': points.new_empty(m), 'orientation': points.new_empty(m, 2)}
    if describe:
        out['descriptor'] = points.new_empty(m, net.config.descriptor_dim)
        out['center_grad'] = {layer: points.new_empty(m, 3) for layer in saliency_layers}
    if m == 0:
        return out
    detect_samples = net.config.num_samples
    describe_samples = detect_samples if num_samples is None else num_samples
    samples = max(detect_samples, describe_samples)
    radius = net.config.radius if radius is None else radius
    idx = ball_query(points[None], centers[None], radius, samples)[0]
    weights = _EvalWeights(net, dtype or points.dtype)
    for s in range(0, m, EVAL_BLOCK_CENTERS):
        part = slice(s, s + EVAL_BLOCK_CENTERS)
        near = points.index_select(0, idx[part].reshape(-1)).reshape(*idx[part].shape, 3)
        offsets = (near - centers[part].unsqueeze(1)) / radius
        if orientation is None:
            attention, frame = _detect_block(weights, offsets[:, :detect_samples])
        else:
            attention, frame = torch.full_like(offsets[:, 0, 0], torch.nan), orientation[part]
        out['attention'][part], out['orientation'][part] = attention, frame
        if describe:
            descriptor, grads = _describe_block(
                weights, offsets[:, :describe_samples], frame, saliency_layers
            )
            out['descriptor'][part] = descriptor
            for layer, grad in grads.items():
                out['center_grad'][layer][part] = grad / radius
    return out


class _EvalWeights:
    """The folded (weight, bias) of every layer, once per ``infer`` call.

    The hidden layers (all but each branch's first layer, the heads and the output) are cast
    to ``dtype``.
    """

    def __init__(self, net: FeatNet, dtype: torch.dtype) -> None:
        def folded(layer: LinearBN, dtype: torch.dtype | None = None):
            w, b = layer.folded()
            return (w, b) if dtype is None else (w.to(dtype), b.to(dtype))

        self.dtype = dtype
        self.det_first = folded(net.det_mlp1[0])
        self.det_hidden = [folded(layer, dtype) for layer in net.det_mlp1[1:]]
        self.det_mlp2 = [folded(layer, dtype) for layer in net.det_mlp2]
        self.attention = (net.attention_head.weight, net.attention_head.bias)
        self.orientation = (net.orientation_head.weight, net.orientation_head.bias)
        self.desc_first = folded(net.desc_mlp1[0])
        self.desc_hidden = [folded(layer, dtype) for layer in net.desc_mlp1[1:]]
        w, b = folded(net.desc_mlp2[0], dtype)
        c = w.shape[1] // 2  # the concat layer: [sample feature, max-pooled feature]
        self.concat = (w[:, :c].contiguous(), w[:, c:].contiguous(), b)
        self.desc_rest = [folded(layer, dtype) for layer in net.desc_mlp2[1:]]
        self.desc_out = folded(net.desc_out)
        if len(self.det_hidden) < 1:
            raise ValueError('infer needs at least two detect_mlp1 layers')


def _onednn_linear():
    """Return oneDNN's fused linear (+ pointwise) op, or None where torch lacks it.

    None too on a CPU without bf16 matrix instructions (e.g. AVX2 only): oneDNN has no bf16
    kernel there and the op raises.
    """
    if not cpu_has_bf16():
        return None
    try:
        return torch.ops.mkldnn._linear_pointwise.default
    except (AttributeError, RuntimeError):
        return None


ONEDNN_LINEAR = _onednn_linear()


def _linear(
    x: torch.Tensor, wb: tuple[torch.Tensor, torch.Tensor], relu: bool = False
) -> torch.Tensor:
    """``F.linear`` (then ReLU); bf16 on a CPU runs oneDNN's fused kernel (same values, ~1.8x).

    MKL's bf16 ``addmm`` first copies the bias into the output and the ReLU is another pass;
    oneDNN adds both inside the matrix product. fp32, CUDA, and CPUs without the op
    (``_onednn_linear``) keep ``F.linear``.
    """
    if ONEDNN_LINEAR is not None and x.dtype == torch.bfloat16 and x.device.type == 'cpu':
        return ONEDNN_LINEAR(x, wb[0], wb[1], 'relu' if relu else 'none', [], '')
    y = F.linear(x, *wb)
    return F.relu(y, inplace=True) if relu else y


def _relu_linear(x: torch.Tensor, wb: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    return _linear(x, wb, relu=True)


def _relu_backward(grad: torch.Tensor, output: torch.Tensor) -> torch.Tensor:
    """``grad`` where the ReLU ``output`` > 0, else 0 (aten's kernel: 7x faster than a mask)."""
    return torch.ops.aten.threshold_backward(grad, output, 0)


def _detect_block(w: _EvalWeights, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention (m,) and orientation (m,2) of one block of neighbourhoods (m,S,3)."""
    x = _relu_linear(offsets, w.det_first).to(w.dtype)
    for i, wb in enumerate(w.det_hidden):
        y = _linear(x, wb)
        # max(relu(y)) == relu(max(y)): the last layer's ReLU on the pooled feature only
        x = F.relu(y.amax(dim=1) if i == len(w.det_hidden) - 1 else y, inplace=True)
    for wb in w.det_mlp2:
        x = _relu_linear(x, wb)
    x = x.to(offsets.dtype)
    attention = F.softplus(F.linear(x, *w.attention).squeeze(-1))
    orientation = F.normalize(F.linear(x, *w.orientation), dim=-1, eps=1e-8)
    return attention, orientation


def _describe_block(
    w: _EvalWeights,
    offsets: torch.Tensor,
    orientation: torch.Tensor,
    saliency_layers: tuple[int, ...],
) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
    """Descriptors (m,D) and centre gradients {layer: (m,3)} (times the radius) of one block."""
    local = to_orientation_frame(offsets, orientation[:, None])
    acts = [_relu_linear(local, w.desc_first).to(w.dtype)]
    for wb in w.desc_hidden:
        acts.append(_relu_linear(acts[-1], wb))
    concat_layer = len(acts) + 1  # the [x, max x] layer's number
    # the argmax only serves a gradient through the concat layer (layers >= 3): skip it else
    if any(layer >= concat_layer for layer in saliency_layers):
        pooled, pooled_arg = acts[-1].max(dim=1)
    else:
        pooled, pooled_arg = acts[-1].amax(dim=1), None
    sample_w, pooled_w, bias = w.concat
    pooled_term = F.linear(pooled, pooled_w, bias).unsqueeze(1)
    acts.append(_linear(acts[-1], (sample_w, None)).add_(pooled_term).relu_())
    for wb in w.desc_rest:
        acts.append(_relu_linear(acts[-1], wb))
    last = len(acts) + 1  # the layer number of the pre-normalisation descriptor
    top, top_arg = acts[-1].max(dim=1) if last in saliency_layers else (acts[-1].amax(1), None)
    raw = F.linear(top.to(offsets.dtype), *w.desc_out)
    grads = {
        layer: _center_grad(w, acts, raw, pooled_arg, top_arg, layer, orientation)
        for layer in saliency_layers
    }
    return F.normalize(raw, dim=-1, eps=1e-8), grads


def _center_grad(
    w: _EvalWeights,
    acts: list[torch.Tensor],
    raw: torch.Tensor,
    pooled_arg: torch.Tensor | None,
    top_arg: torch.Tensor | None,
    layer: int,
    orientation: torch.Tensor,
) -> torch.Tensor:
    """``-R(t)^T d(0.5 ||F_layer||^2)/d(local offsets)``, summed over each centre's samples.

    Backpropagates by hand through the description layers: ReLU masks, the matrix products
    transposed, and each max-pool's gradient to its argmax sample (autograd splits it among
    tied samples, which are identical padded copies here, so the sums agree).
    """
    concat_at = 1 + len(w.desc_hidden)  # index in ``acts`` of the [x, max x] layer
    if layer == len(acts) + 1:  # the pre-normalisation descriptor, after the last max-pool
        g_top = (raw @ w.desc_out[0]).to(w.dtype)
        grad = torch.zeros_like(acts[-1]).scatter_(1, top_arg.unsqueeze(1), g_top.unsqueeze(1))
        j = len(acts) - 1
        grad = _relu_backward(grad, acts[j])
    else:
        j = layer - 1
        grad = acts[j]  # d(0.5 ||F||^2)/dF = F, already zero where the ReLU is off
    while j > 0:
        if j == concat_at:
            sample_w, pooled_w, _ = w.concat
            below = grad @ sample_w
            pooled = grad.sum(dim=1) @ pooled_w
            below.scatter_add_(1, pooled_arg.unsqueeze(1), pooled.unsqueeze(1))
        elif j > concat_at:
            below = grad @ w.desc_rest[j - concat_at - 1][0]
        else:
            below = grad @ w.desc_hidden[j - 1][0]
        j -= 1
        grad = _relu_backward(below, acts[j])
    local = grad.to(raw.dtype).sum(dim=1) @ w.desc_first[0]  # (m,3), in the rotated frame
    cos, sin = orientation[:, :1], orientation[:, 1:]
    gx, gy = local[:, :1], local[:, 1:2]
    return -torch.cat([cos * gx - sin * gy, sin * gx + cos * gy, local[:, 2:]], dim=1)
