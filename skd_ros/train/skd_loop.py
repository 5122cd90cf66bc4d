"""SKD training (``skd_train skd``): Phi and the context network end to end on cached pairs.

Labels (Sec. III-B): a candidate is a keypoint when its descriptor nearest neighbour among the
other cloud's candidates lies within ``radius_m`` (1 m) of its ground-truth-warped position,
computed in both directions; with ``mutual`` the two must also be each other's nearest
neighbours; with ``angular_deg`` (``skd_train adapt``: 3) also within range x tan(angular_deg),
so that a near point's match must be as precise in angle as a far one's. A cloud that is in
several pairs (a recorded scan of ``skd_train adapt``'s cache is in ~40) is trained towards the
share of its pairs in which each candidate is a keypoint (``cloud_labels``): SKD ranks a cloud
alone, so its target is the rate over the partners a scan meets, not the one partner drawn.
Loss: per-point two-class softmax cross-entropy (binary, on the logit) over the stacked clouds,
each class weighted by half the inverse of its (soft) count (balanced). The PCA stays as
fitted; the 3DFeat-Net is fixed (its saliency and descriptors are cached). The model kept is
the one with the best validation matching score of its own top-K (``val_k`` per cloud; the
evaluation's metric on held-out cached pairs, never kitti00). ``layer=0`` picks the saliency
layer with the best validation matching score of the untrained score s_i. ``init_weights``
starts from a trained SKD instead of a pretrained context (its PCA, context, Phi and layer;
``skd_train adapt`` fine-tunes the shipped one for its 3DFeat-Net), validated before the first
step so that a fine-tune that never beats it keeps it. With a ``guard`` (cached pairs of what
the start was trained on, never trained on here) a better checkpoint is kept only while its
matching score on them stays at least ``guard_floor``: a fine-tune must not forget.
``rehearsal`` is the share of steps that draw one of the cache's rehearsal pairs, whatever
their number (``draw_weights``).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812

from skd_ros.jsonl import open_appending
from skd_ros.nn.saliency import LAYERS
from skd_ros.nn.skd_net import SkdConfig, SkdNet, file_sha256
from skd_ros.nn.xconv import ContextConfig
from skd_ros.train.context_loop import random_yaw
from skd_ros.train.keep_best import LoopLimits, run_keep_best, validation_scores
from skd_ros.train.skd_data import (
    REHEARSAL_ORIGIN,
    SkdDataConfig,
    cache_dir,
    load_cache,
    load_pairs,
)

EPS = 1e-6  # the least class count balanced_bce divides by


@dataclass(frozen=True)
class SkdTrainConfig:
    """SKD training run."""

    context: str = field(
        default='runs/context/context.pt',
        metadata={'help': 'context.pt of skd_train context (not read with init_weights)'},
    )
    init_weights: str | None = None  # a trained skd.pt to fine-tune (layer, hidden, inputs too)
    out: str = field(default='runs/skd', metadata={'help': 'run folder (skd.pt is written there)'})
    data: SkdDataConfig = field(default_factory=SkdDataConfig)
    layer: int = field(default=0, metadata={'help': 'saliency layer, 0: auto (validation)'})
    hidden: int = 64
    use_saliency: bool = True
    use_descriptor: bool = True
    use_context: bool = True
    radius_m: float = 1.0
    mutual: bool = field(
        default=True, metadata={'help': 'labels with the mutual check (--no-mutual: without)'}
    )
    angular_deg: float = 0.0  # > 0: labels also within range x tan(angular_deg) (adapt's 3)
    lr: float = field(default=1e-3, metadata={'help': "Phi's learning rate"})
    context_lr: float = field(
        default=1e-4, metadata={'help': "the context network's learning rate"}
    )
    max_steps: int = field(default=4000, metadata={'help': 'step cap'})
    max_minutes: float = field(default=25.0, metadata={'help': 'wall-time cap, minutes'})
    val_every: int = field(default=100, metadata={'help': 'validation interval, steps'})
    val_k: int = 256
    guard: str | None = None  # folder of cached pairs a kept checkpoint must not forget
    guard_floor: float = 0.0  # the least matching score on them a kept checkpoint may have
    rehearsal: float = 0.0  # share of steps drawing a rehearsal pair (REHEARSAL_ORIGIN), if any
    seed: int = field(default=0, metadata={'help': 'seed of the weights and the pairs'})
    threads: int = field(default=2, metadata={'help': 'torch CPU threads'})

    def __post_init__(self) -> None:
        if not 0 <= self.rehearsal < 1:
            raise ValueError(f'SkdTrainConfig.rehearsal must be in [0, 1): {self.rehearsal}')
        if self.layer not in (0, *LAYERS):
            raise ValueError(f'SkdTrainConfig.layer must be 0 (auto) or in {LAYERS}: {self.layer}')
        if self.radius_m <= 0 or self.val_k < 1:
            raise ValueError(f'SkdTrainConfig: radius_m and val_k must be > 0: {self}')
        if not 0 <= self.angular_deg < 90:
            raise ValueError(f'SkdTrainConfig.angular_deg must be in [0, 90): {self.angular_deg}')


def _warp(xyz: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    return xyz @ transform[:3, :3].T + transform[:3, 3]


def correspondence_labels(
    pair: dict, radius_m: float = 1.0, mutual: bool = True, angular_deg: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Boolean keypoint labels (target (Mt,), source (Ms,)) conditioned on the descriptor.

    With ``angular_deg`` > 0 a match must also lie within range x tan(angular_deg) of the
    true place (range from the target's origin, at most ``radius_m``): a near point's 1 m is
    a large angle, and such matches let RANSAC settle on a turned pose.
    """
    target, source = pair['target'], pair['source']
    warped = _warp(source['xyz'], pair['T_target_source'])
    tol_t, tol_s = radius_m, radius_m
    if angular_deg > 0:
        tan = math.tan(math.radians(angular_deg))
        tol_t = (tan * target['xyz'].norm(dim=1)).clamp(max=radius_m)
        tol_s = (tan * warped.norm(dim=1)).clamp(max=radius_m)
    # each direction its own product: a row argmax is ~2x faster than a column one
    nn_ts = (target['descriptor'] @ source['descriptor'].T).argmax(dim=1)
    nn_st = (source['descriptor'] @ target['descriptor'].T).argmax(dim=1)
    label_t = (target['xyz'] - warped[nn_ts]).norm(dim=1) < tol_t
    label_s = (warped - target['xyz'][nn_st]).norm(dim=1) < tol_s
    if mutual:
        label_t &= nn_st[nn_ts] == torch.arange(len(nn_ts))
        label_s &= nn_ts[nn_st] == torch.arange(len(nn_st))
    return label_t, label_s


def draw_weights(pairs: list[dict], rehearsal: float) -> torch.Tensor | None:
    """Weights that draw rehearsal pairs at the rate ``rehearsal``; None: uniform draws.

    ``skd_train adapt`` caches a few dozen simulated pairs beside a recording's thousands
    (each costs two 3DFeat-Net passes, a recorded scan one for all its pairs).
    """
    simulated = torch.tensor([pair['origin'].startswith(REHEARSAL_ORIGIN) for pair in pairs])
    if rehearsal == 0 or simulated.all() or not simulated.any():
        return None
    share = torch.where(simulated, rehearsal, 1 - rehearsal)
    return share / torch.where(simulated, simulated.sum(), (~simulated).sum())


def cloud_labels(
    pairs: list[dict], labels: list[tuple[torch.Tensor, torch.Tensor]]
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each cloud's ``labels`` averaged over every pair it is in (a cloud is its dict).

    A cloud in one pair keeps its labels (as floats); a recorded scan shared by many pairs gets
    the share of them in which each of its candidates is a keypoint.
    """
    sums: dict[int, torch.Tensor] = {}
    counts: dict[int, int] = {}
    for pair, pair_labels in zip(pairs, labels, strict=True):
        for side, label in zip(('target', 'source'), pair_labels, strict=True):
            key = id(pair[side])
            sums[key] = sums.get(key, 0) + label.float()
            counts[key] = counts.get(key, 0) + 1
    means = {key: total / counts[key] for key, total in sums.items()}  # one tensor per cloud
    return [(means[id(p['target'])], means[id(p['source'])]) for p in pairs]


def balanced_bce(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy, each class weighted 0.5 / its count (a missing class weighs 0).

    ``labels`` may be soft (``cloud_labels``): a label y counts y positive and 1 - y negative.
    """
    labels = labels.float()
    pos, neg = labels.sum().clamp_min(EPS), (1 - labels).sum().clamp_min(EPS)
    positive = labels * F.softplus(-logits) * (0.5 / pos)  # -log sigmoid(logit)
    negative = (1 - labels) * F.softplus(logits) * (0.5 / neg)  # -log(1 - sigmoid(logit))
    return (positive + negative).sum()


def topk_matching_score(
    pair: dict, score_t: torch.Tensor, score_s: torch.Tensor, k: int, radius_m: float = 1.0
) -> tuple[int, int]:
    """(correct, anchors): top-k per cloud, descriptor NN of each target keypoint, < radius.

    As the evaluation: anchors are target keypoints within 0.75 m of a warped source candidate.
    """
    target, source = pair['target'], pair['source']
    kt = torch.topk(score_t, min(k, len(score_t))).indices
    ks = torch.topk(score_s, min(k, len(score_s))).indices
    warped = _warp(source['xyz'], pair['T_target_source'])
    overlap = torch.cdist(target['xyz'][kt], warped).min(dim=1).values < 0.75
    nn = (target['descriptor'][kt] @ source['descriptor'][ks].T).argmax(dim=1)
    error = (target['xyz'][kt] - warped[ks][nn]).norm(dim=1)
    return int(((error < radius_m) & overlap).sum()), int(overlap.sum())


def matching_score(pairs: list[dict], scorer: Callable[[dict], torch.Tensor], k: int) -> float:
    """Pooled ``topk_matching_score`` of each cloud's top ``k`` by ``scorer(cloud)``."""
    counts = [topk_matching_score(p, scorer(p['target']), scorer(p['source']), k) for p in pairs]
    return sum(c for c, _ in counts) / max(1, sum(a for _, a in counts))


def choose_layer(val: list[dict], k: int) -> dict[int, float]:
    """Return the validation matching score of the untrained s_i per layer."""
    return {
        layer: matching_score(val, lambda cloud, n=n: cloud['score'][n], k)
        for n, layer in enumerate(LAYERS)
    }


def skd_matching_score(net: SkdNet, pairs: list[dict], k: int) -> float:
    """``matching_score`` of ``net``'s top ``k`` on cached pairs (eval mode, no gradients)."""
    net.eval()
    with torch.no_grad():
        return matching_score(pairs, lambda cloud: _logits(net, cloud, net.config.layer), k)


def _logits(net: SkdNet, cloud: dict, layer: int, generator=None) -> torch.Tensor:
    xyz = cloud['xyz'] if generator is None else random_yaw(cloud['xyz'], generator)
    s = cloud['score'][layer - 1]
    return net(xyz[None], s[None], cloud['descriptor'][None])[0]


def train_skd(cfg: SkdTrainConfig, resume: bool = False) -> Path:
    """Train per ``cfg``; write ``<out>/skd.pt`` (best on validation); return ``out``."""
    start = time.monotonic()  # max_minutes bounds the call, loading the cache included
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    train, val = load_cache(cache_dir(cfg.data))
    guard = [] if cfg.guard is None else load_pairs(Path(cfg.guard))
    sweep = choose_layer(val, cfg.val_k)
    if cfg.init_weights is None:
        net, sha = _from_context(cfg, cfg.layer or max(sweep, key=sweep.get))
    else:
        net, sha = SkdNet.load(cfg.init_weights), file_sha256(cfg.data.featnet_weights)
    layer = net.config.layer
    opt = torch.optim.Adam(
        [
            {'params': net.phi.parameters(), 'lr': cfg.lr},
            {'params': net.context.parameters(), 'lr': cfg.context_lr},
        ]
    )
    labels = [correspondence_labels(p, cfg.radius_m, cfg.mutual, cfg.angular_deg) for p in train]
    positive = sum(int(a.sum() + b.sum()) for a, b in labels)
    total = sum(len(a) + len(b) for a, b in labels)
    labels = cloud_labels(train, labels)
    weights = draw_weights(train, cfg.rehearsal)
    generator = torch.Generator().manual_seed(cfg.seed)
    info = {
        'layer': layer,
        'layer_sweep_val_ms': sweep,
        'train_pairs': len(train),
        'rehearsal_pairs': sum(p['origin'].startswith(REHEARSAL_ORIGIN) for p in train),
        'val_pairs': len(val),
        'num_candidates': cfg.data.num_candidates,
        'sim_sources': cfg.data.sim_sources,
        'positive_fraction': positive / max(1, total),
        'guard_pairs': len(guard),
        'guard_floor': cfg.guard_floor,
    }
    (out / 'config.json').write_text(json.dumps({**asdict(cfg), **info}, indent=2))
    log = open_appending(out / 'log.jsonl')
    log.write(json.dumps(info) + '\n')

    def train_step() -> float:
        if weights is None:
            n = int(torch.randint(len(train), (1,), generator=generator))
        else:
            n = int(torch.multinomial(weights, 1, generator=generator))
        pair, (label_t, label_s) = train[n], labels[n]
        net.train()
        logits = torch.cat(
            [
                _logits(net, pair['target'], layer, generator),
                _logits(net, pair['source'], layer, generator),
            ]
        )
        loss = balanced_bce(logits, torch.cat([label_t, label_s]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    def validate() -> dict[str, float]:
        return validation_scores(lambda pairs: skd_matching_score(net, pairs, cfg.val_k),
                                 val, guard)  # fmt: skip

    def save_best(at: int, scores: dict[str, float]) -> None:
        net.save(out / 'skd.pt', sha, step=at, seed=cfg.seed, **scores, **info)

    run_keep_best(
        LoopLimits.of(cfg, start),
        {'net': net},
        opt,
        generator,
        train_step,
        validate,
        save_best,
        out / 'skd.pt',
        log,
        resume=resume,
        start_is_candidate=cfg.init_weights is not None,
        desc='skd',
    )
    return out


def _from_context(cfg: SkdTrainConfig, layer: int) -> tuple[SkdNet, str]:
    """Build a new SKD around the pretrained context and PCA; return it, its 3DFeat-Net sha."""
    pretrained = torch.load(cfg.context, weights_only=True)
    sha = pretrained['featnet_sha256']
    if sha != file_sha256(cfg.data.featnet_weights):
        raise ValueError(
            f'{cfg.context}: pretrained for featnet {sha[:12]}, not {cfg.data.featnet_weights}'
        )
    context_cfg = pretrained['context_config']
    context_cfg = ContextConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in context_cfg.items()}
    )
    net = SkdNet(
        SkdConfig(
            layer=layer,
            mode=cfg.data.mode,
            pca_dim=pretrained['pca_dim'],
            hidden=cfg.hidden,
            use_saliency=cfg.use_saliency,
            use_descriptor=cfg.use_descriptor,
            use_context=cfg.use_context,
            context=context_cfg,
        )
    )
    net.pca.load_state_dict(pretrained['pca_state'])
    net.context.load_state_dict(pretrained['context_state'])
    return net, sha


def ablation(cfg: SkdTrainConfig, inputs: str) -> SkdTrainConfig:
    """Config with only the inputs named in ``inputs`` (letters of 'sdc')."""
    return replace(
        cfg, use_saliency='s' in inputs, use_descriptor='d' in inputs, use_context='c' in inputs
    )
