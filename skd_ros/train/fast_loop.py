"""skd_fast distillation (``skd_train fast``): the student learns SKD's likelihood.

Loss: binary cross-entropy of the student's logit against the teacher's likelihood (soft
targets) over random batches of the cached candidates of the training pairs, plus
``label_weight`` times SKD's own loss on its targets (``skd_loop``: balanced cross-entropy
towards each cloud's rate of descriptor nearest neighbours within 1 m over its pairs), which
the student may learn beyond the teacher. With ``sparse_copies``, each training cloud is also
given thinned or voxelised (``sparser_copy``) with the same targets at its candidates, so
that the student's keypoints stay where they are when the input is sparser (a coarser driver
grid, a scan taken from farther away). ``init_weights`` starts from a trained student (its
feature standardisation kept), as ``skd_train adapt`` does from the shipped one; it is then
validated before the first step, so a fine-tune that never beats it keeps it. The model kept is
the one with the best validation matching score of its own top-K on the held-out cached pairs,
the measure by which SKD itself was chosen (``skd_loop.matching_score``; the teacher's score on
the same pairs is logged beside it); with a ``guard``, only while its score on those pairs
(what the start was trained on) stays at least ``guard_floor``, as in ``skd_loop``.
kitti00 is never read.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812

from skd_ros.jsonl import open_appending
from skd_ros.nn.ops import voxel_downsample, voxel_keys
from skd_ros.nn.skd_fast_net import FastConfig, SkdFastNet
from skd_ros.nn.skd_net import file_sha256
from skd_ros.train.fast_data import FastDataConfig, fast_cache_dir
from skd_ros.train.keep_best import LoopLimits, run_keep_best, validation_scores
from skd_ros.train.skd_data import load_cache, load_pairs
from skd_ros.train.skd_loop import (
    balanced_bce,
    cloud_labels,
    correspondence_labels,
    matching_score,
)


@dataclass(frozen=True)
class FastTrainConfig:
    """One distillation run."""

    out: str = field(
        default='runs/skd_fast', metadata={'help': 'run folder (skd_fast.pt is written there)'}
    )
    data: FastDataConfig = field(default_factory=FastDataConfig)
    student: FastConfig = field(default_factory=FastConfig)  # ignored with init_weights
    init_weights: str | None = None
    lr: float = field(default=1e-3, metadata={'help': "Adam's learning rate"})
    batch: int = field(default=8192, metadata={'help': 'candidates per step'})
    label_weight: float = field(default=0.0, metadata={'help': "weight of SKD's own labels"})
    sparse_copies: int = field(
        default=0, metadata={'help': 'thinned or voxelised copies of each training cloud'}
    )
    max_steps: int = field(default=3000, metadata={'help': 'step cap'})
    max_minutes: float = field(default=15.0, metadata={'help': 'wall-time cap, minutes'})
    val_every: int = field(default=100, metadata={'help': 'validation interval, steps'})
    val_k: int = 256
    guard: str | None = None  # folder of SKD-cached pairs (with clouds) not to forget
    guard_floor: float = 0.0  # the least matching score on them a kept checkpoint may have
    seed: int = field(default=0, metadata={'help': 'seed of the weights and the batches'})
    threads: int = field(default=2, metadata={'help': 'torch CPU threads'})

    def __post_init__(self) -> None:
        if self.label_weight < 0:
            raise ValueError(f'FastTrainConfig.label_weight must be >= 0: {self.label_weight}')
        if self.sparse_copies < 0:
            raise ValueError(f'FastTrainConfig.sparse_copies must be >= 0: {self.sparse_copies}')
        if self.lr <= 0 or min(self.batch, self.max_steps, self.val_every, self.val_k) < 1:
            raise ValueError(f'FastTrainConfig: lr, batch, steps and val_k must be > 0: {self}')


def _stack(pairs: list[dict], key: str) -> torch.Tensor:
    return torch.cat([p[side][key] for p in pairs for side in ('target', 'source')])


def add_features(net: SkdFastNet, pairs: list[dict]) -> None:
    """Compute the student's input of each cached cloud (``features``) from its cloud.

    A cloud shared by several pairs (a recorded scan, ``skd_data``) is computed once.
    """
    clouds = {id(pair[side]): pair[side] for pair in pairs for side in ('target', 'source')}
    for cloud in clouds.values():
        cloud['features'] = net.features(cloud['cloud'], cloud['candidates'])


THIN_SHARE = (0.3, 0.7)  # the share of its points a thinned copy keeps
COARSE_VOXEL = (0.3, 0.5)  # m, the grid edge of a voxelised copy


def sparser_copy(
    points: np.ndarray,
    candidates: np.ndarray,
    rng: np.random.Generator,
    voxel: float = 0.0,
    share: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Return a sparser copy of ``points`` (N,3) and the row in it of each candidate.

    ``voxel`` > 0: grid averages on that edge, a candidate at the average of its cell (where
    the pipeline would find a keypoint in such a cloud). Else each other point is kept with
    probability ``share``, the candidates always.
    """
    if voxel > 0:
        sparse, nearest = voxel_downsample(points, voxel)
        key = voxel_keys(torch.from_numpy(points), voxel).numpy()
        return sparse, np.searchsorted(key[nearest], key[candidates])  # voxels in cell order
    keep = rng.random(len(points)) < share
    keep[candidates] = True
    return points[keep], np.cumsum(keep)[candidates] - 1


def sparse_copies(net: SkdFastNet, pairs: list[dict], copies: int, seed: int) -> torch.Tensor:
    """Rows (copies * M, F): ``copies`` sparser copies of each cloud, in ``_stack``'s order.

    The copies alternate thinned and voxelised; their targets are the teacher's logits at the
    same candidates, ``_stack``'s rows repeated. A cloud shared by pairs gets the same copies.
    """
    rng = np.random.default_rng([seed, 0x5A4])
    clouds = {id(pair[side]): pair[side] for pair in pairs for side in ('target', 'source')}
    features = {}
    for key, cloud in clouds.items():
        points, candidates = cloud['cloud'].numpy(), cloud['candidates'].numpy()
        features[key] = []
        for c in range(copies):
            if c % 2:
                copy = sparser_copy(points, candidates, rng, voxel=rng.uniform(*COARSE_VOXEL))
            else:
                copy = sparser_copy(points, candidates, rng, share=rng.uniform(*THIN_SHARE))
            sparse, rows = (torch.from_numpy(a) for a in copy)
            features[key].append(net.features(sparse, rows))
    sides = [id(pair[side]) for pair in pairs for side in ('target', 'source')]
    return torch.cat([features[key][c] for c in range(copies) for key in sides])


def fast_matching_score(net: SkdFastNet, pairs: list[dict], k: int) -> float:
    """``matching_score`` of the student's top ``k`` on pairs with ``features`` (no grad)."""
    net.eval()
    with torch.no_grad():
        return matching_score(pairs, lambda cloud: net(cloud['features']), k)


def train_fast(cfg: FastTrainConfig, resume: bool = False) -> Path:
    """Distil per ``cfg``; write ``<out>/skd_fast.pt`` (best on validation); return ``out``."""
    start = time.monotonic()  # max_minutes bounds the call, loading the cache included
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    train, val = load_cache(fast_cache_dir(cfg.data))
    start_from = cfg.init_weights
    net = SkdFastNet(cfg.student) if start_from is None else SkdFastNet.load(start_from)
    guard = [] if cfg.guard is None else load_pairs(Path(cfg.guard))
    add_features(net, train + val + guard)
    features, target = _stack(train, 'features'), torch.sigmoid(_stack(train, 'teacher'))
    if cfg.label_weight > 0:  # SKD's targets: each cloud's rate over its pairs, as stacked
        rates = cloud_labels(train, [correspondence_labels(p) for p in train])
        labels = torch.cat([torch.cat(pair_rates) for pair_rates in rates])
        labels = labels.repeat(cfg.sparse_copies + 1)
    if cfg.sparse_copies:
        copies = sparse_copies(net, train, cfg.sparse_copies, cfg.seed)
        features = torch.cat([features, copies])
        target = target.repeat(cfg.sparse_copies + 1)
    if cfg.init_weights is None:
        net.fit_standardisation(features)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    shas = {
        'skd_sha256': file_sha256(cfg.data.skd_weights),
        'featnet_sha256': file_sha256(cfg.data.pairs.featnet_weights),
    }
    info = {
        'train_pairs': len(train),
        'val_pairs': len(val),
        'train_candidates': len(features),
        'teacher_val_ms': matching_score(val, lambda c: c['teacher'], cfg.val_k),
        'guard_pairs': len(guard),
        'guard_floor': cfg.guard_floor,
    }
    (out / 'config.json').write_text(json.dumps({**asdict(cfg), **info}, indent=2))
    log = open_appending(out / 'log.jsonl')
    log.write(json.dumps(info) + '\n')

    def train_step() -> float:
        rows = torch.randint(len(features), (cfg.batch,), generator=generator)
        net.train()
        logits = net(features[rows])
        loss = F.binary_cross_entropy_with_logits(logits, target[rows])
        if cfg.label_weight > 0:
            loss = loss + cfg.label_weight * balanced_bce(logits, labels[rows])
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    def validate() -> dict[str, float]:
        return validation_scores(lambda pairs: fast_matching_score(net, pairs, cfg.val_k),
                                 val, guard)  # fmt: skip

    def save_best(at: int, scores: dict[str, float]) -> None:
        net.save(out / 'skd_fast.pt', **shas, step=at, **scores, **info)

    run_keep_best(
        LoopLimits.of(cfg, start),
        {'net': net},
        opt,
        generator,
        train_step,
        validate,
        save_best,
        out / 'skd_fast.pt',
        log,
        resume=resume,
        start_is_candidate=start_from is not None,
        desc='skd_fast',
        postfix={'teacher': f'{info["teacher_val_ms"]:.3f}'},
    )
    return out
