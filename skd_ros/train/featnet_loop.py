"""Training loop of 3DFeat-Net (``skd_train featnet``): two stages, checkpoints, DDP.

Stage 1 (``stage1_steps``): descriptor only, no attention, no orientation, small rotations.
Stage 2: the detector is re-initialised and trained jointly (attention weights the triplet
loss, regressed orientation rotates the neighbourhoods), with random yaw in [0, 2 pi).
The positive cloud's keypoints are the anchor keypoints warped by the known pose; with
``corr_weight`` > 0 a symmetric InfoNCE term over those exact correspondences is added, with
``orient_weight`` > 0 (stage 2) a term that asks the regressed orientation to turn with the yaw.
Simulated triplets come live from the simulator or, with ``pair_cache``, from pairs rendered
once by ``skd_train pairs`` (its positives' reach then also sets the simulated validation's);
forward and backward run under autocast at ``precision`` (bf16 where the CPU has it).
Rank 0 writes ``<out>/checkpoint.pt`` (resumable), ``<out>/featnet.pt`` (weights only),
``<out>/featnet_best.pt`` (the best validation sum, real + simulated, since this process started),
``<out>/log.jsonl`` (one line per step, plus validation lines) and ``<out>/config.json``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from skd_ros.jsonl import open_appending
from skd_ros.nn.featnet import PRECISIONS, FeatNet, FeatNetConfig, inference_dtype
from skd_ros.sim import SamplerConfig
from skd_ros.train.checkpoint import load_checkpoint, save_checkpoint
from skd_ros.train.data import (
    SIM_SOURCES,
    PairConfig,
    TripletSampler,
    load_real_scans,
    sim_samplers,
    sim_validation_samplers,
)
from skd_ros.train.losses import (
    correspondence_nce,
    orientation_equivariance,
    weighted_triplet_loss,
)
from skd_ros.train.pair_cache import CachedPairs

HOLDOUT_SCANS = ('kitti_object_testing_000005', 'nuscenes_n015-2018-07-24-11-22-45+0800')


class TrainError(ValueError):
    """A training configuration or checkpoint is invalid."""


@dataclass(frozen=True)
class FeatNetTrainConfig:
    """Everything one ``skd_train featnet`` run depends on."""

    data_root: str = field(
        default='../shared/data/real_scans', metadata={'help': 'folder with manifest.tsv'}
    )
    holdout: tuple[str, ...] = HOLDOUT_SCANS
    out: str = field(default='', metadata={'help': 'run folder (default runs/featnet/<time>)'})
    seed: int = field(default=0, metadata={'help': 'seed of the weights and the triplets'})
    device: str = field(
        default='cpu', metadata={'help': 'where to train', 'choices': ('cpu', 'cuda')}
    )
    threads: int = field(default=2, metadata={'help': 'torch CPU threads'})
    batch_size: int = field(default=2, metadata={'help': 'triplets per step'})
    lr: float = field(default=1e-3, metadata={'help': "Adam's learning rate"})
    stage1_steps: int = field(default=150, metadata={'help': 'steps of stage 1 (descriptor only)'})
    max_steps: int = field(default=100000, metadata={'help': 'step cap'})
    max_minutes: float = field(default=35.0, metadata={'help': 'wall-time cap, minutes'})
    checkpoint_minutes: float = field(
        default=3.0, metadata={'help': 'minutes between checkpoints'}
    )
    val_every: int = field(default=50, metadata={'help': 'validation interval, steps'})
    val_triplets: int = field(default=8, metadata={'help': 'triplets of each validation'})
    margin: float = field(default=0.2, metadata={'help': 'margin of the triplet loss'})
    corr_weight: float = field(
        default=0.0,
        metadata={'help': 'weight of the InfoNCE term on known correspondences (0: paper loss)'},
    )
    orient_weight: float = field(
        default=0.0,
        metadata={'help': 'weight of the orientation-equivariance term (stage 2; 0: paper loss)'},
    )
    temperature: float = 0.1
    init_weights: str = field(
        default='',
        metadata={'help': 'featnet.pt to fine-tune from (new run; default: random init)'},
    )
    sim_sources: str = field(
        default='streets',
        metadata={
            'help': 'simulated sensors/rigs/worlds to train on (skd_ros.train.data.SIM_SOURCES)',
            'choices': sorted(SIM_SOURCES),
        },
    )
    pair_cache: str = field(
        default='',
        metadata={'help': 'simulated pairs from `skd_train pairs` DIR (default: simulated live)'},
    )
    freeze_bn: bool = field(
        default=False,
        metadata={
            'help': 'batch norm keeps the running statistics it starts with (its scale and '
            'shift still learn): fine-tunes stay comparable step to step'
        },
    )
    describe_samples: int = field(
        default=0,
        metadata={
            'help': "points per ball of the description only (the pipeline's describe_samples; "
            "0: the network's num_samples); the detection takes the first num_samples"
        },
    )
    positive_jitter_m: float = field(
        default=0.0,
        metadata={
            'help': "sigma, m, of noise on the positive's keypoints (per axis): descriptors "
            'that match keypoints detected independently, not at exact correspondences'
        },
    )
    precision: str = field(
        default='auto',
        metadata={
            'help': 'autocast of forward/backward '
            '(auto: bf16 where the CPU multiplies it natively)',
            'choices': PRECISIONS,
        },
    )
    pair: PairConfig = field(default_factory=PairConfig)
    model: FeatNetConfig = field(default_factory=FeatNetConfig)

    def __post_init__(self) -> None:
        if self.device not in ('cpu', 'cuda'):
            raise TrainError(f'device must be cpu or cuda, got {self.device!r}')
        for name in ('batch_size', 'max_steps', 'threads', 'val_every'):
            if getattr(self, name) < 1:
                raise TrainError(f'{name} must be >= 1, got {getattr(self, name)}')
        if self.lr <= 0 or self.max_minutes <= 0 or self.checkpoint_minutes <= 0:
            raise TrainError('lr, max_minutes and checkpoint_minutes must be > 0')
        if min(self.stage1_steps, self.corr_weight, self.orient_weight) < 0:
            raise TrainError('stage1_steps, corr_weight and orient_weight must be >= 0')
        if self.temperature <= 0:
            raise TrainError(f'temperature must be > 0, got {self.temperature}')
        if self.sim_sources not in SIM_SOURCES:
            raise TrainError(
                f'sim_sources must be one of {sorted(SIM_SOURCES)}: {self.sim_sources!r}'
            )
        if self.freeze_bn and not self.init_weights:
            raise TrainError('freeze_bn keeps the running statistics of --init-weights: name them')
        if self.describe_samples and self.describe_samples < self.model.num_samples:
            raise TrainError(
                f'describe_samples must be 0 or >= model.num_samples ({self.model.num_samples}),'
                f' got {self.describe_samples}'
            )
        if not 0.0 <= self.positive_jitter_m <= 1.0:
            raise TrainError(f'positive_jitter_m must be in [0, 1], got {self.positive_jitter_m}')
        if self.precision not in PRECISIONS:
            raise TrainError(f'precision must be one of {PRECISIONS}, got {self.precision!r}')


class TripletObjective(nn.Module):
    """Wraps FeatNet so one ``forward`` computes the loss (what DDP needs to hook)."""

    def __init__(self, net: FeatNet, cfg: FeatNetTrainConfig):
        super().__init__()
        self.net, self.cfg = net, cfg

    def _run(self, support, centers, stage2: bool):
        """-> descriptors, attention (None in stage 1), orientation (None in stage 1)."""
        if not stage2:
            return self.net.describe(support, centers, None)['descriptor'], None, None
        out = self.net(support, centers, self.cfg.describe_samples or None)  # one ball query
        return out['descriptor'], out['attention'], out['orientation']

    def forward(self, b: dict[str, torch.Tensor], stage2: bool) -> dict[str, torch.Tensor]:
        """Loss terms of one batch of triplets (stage 2: with attention and orientation)."""
        warped = b['anchor_centers'] @ b['R'].transpose(1, 2) + b['t'].unsqueeze(1)
        if self.cfg.positive_jitter_m > 0:
            warped = warped + self.cfg.positive_jitter_m * torch.randn_like(warped)
        anchor, attention, orient_a = self._run(b['anchor_support'], b['anchor_centers'], stage2)
        positive, _, orient_p = self._run(b['positive_support'], warped, stage2)
        negative, _, _ = self._run(b['negative_support'], b['negative_centers'], stage2)
        out = weighted_triplet_loss(anchor, positive, negative, attention, self.cfg.margin)
        out['nce'] = correspondence_nce(anchor, positive, self.cfg.temperature)
        out['loss'] = out['triplet'] + self.cfg.corr_weight * out['nce']
        if stage2:
            out['orient'] = orientation_equivariance(orient_a, orient_p, b['R'])
            out['loss'] = out['loss'] + self.cfg.orient_weight * out['orient']
        return out


def freeze_batch_norm(net: nn.Module) -> None:
    """Normalise with the running statistics and stop updating them (the affine still learns).

    Small batches of mixed sensors move the statistics with every step (momentum 0.1), so an
    evaluation depends on the last few batches' domain; frozen, it depends on the weights.
    """
    for module in net.modules():
        if isinstance(module, nn.BatchNorm1d):
            module.eval()


@torch.no_grad()
def match_accuracy(
    net: FeatNet,
    batch: dict[str, torch.Tensor],
    device: str,
    orient: bool = True,
    describe_samples: int | None = None,
) -> float:
    """Held-out matching score at 1 m of FPS keypoints on held-out triplets.

    Anchor keypoints count when a positive keypoint (independent FPS) lies within 0.75 m of
    their true position; the score is the fraction whose nearest descriptor is < 1 m from it.
    ``orient``: rotate neighbourhoods by the regressed orientation (stage 2);
    ``describe_samples``: as ``FeatNet.forward``'s.
    """
    net.eval()
    hits, total = 0, 0
    for i in range(batch['R'].shape[0]):
        a_s, a_c = (
            batch['anchor_support'][i : i + 1].to(device),
            batch['anchor_centers'][i : i + 1],
        )
        p_s, p_c = (
            batch['positive_support'][i : i + 1].to(device),
            batch['positive_centers'][i : i + 1],
        )
        fa = _describe(net, a_s, a_c.to(device), orient, describe_samples)[0]
        fp = _describe(net, p_s, p_c.to(device), orient, describe_samples)[0]
        true = a_c[0] @ batch['R'][i].T + batch['t'][i]
        has = torch.cdist(true, p_c[0]).amin(dim=1) < 0.75
        match = p_c[0][torch.cdist(fa, fp).argmin(dim=1).cpu()]
        ok = (match - true).norm(dim=1) < 1.0
        hits, total = hits + int((ok & has).sum()), total + int(has.sum())
    return hits / max(total, 1)


def _describe(net: FeatNet, support, centers, orient: bool, describe_samples) -> torch.Tensor:
    if orient:
        return net(support, centers, describe_samples)['descriptor']
    return net.describe(support, centers, None)['descriptor']


def _reset_detector(net: FeatNet) -> None:
    for mod in (net.det_mlp1, net.det_mlp2, net.attention_head, net.orientation_head):
        for m in mod.modules():
            if hasattr(m, 'reset_parameters'):
                m.reset_parameters()


def _out_dir(cfg: FeatNetTrainConfig) -> Path:
    if cfg.out:
        return Path(cfg.out)
    root = Path('runs/featnet')
    return root / datetime.now().strftime('%Y%m%d-%H%M%S')


def _link_latest(out: Path) -> None:
    latest = out.parent / 'latest'
    if latest.is_symlink() or latest.exists():
        latest.unlink()
    latest.symlink_to(out.name)


def _save(out: Path, net, opt, step, sampler, cfg, log_meta) -> None:
    state = {
        'step': step,
        'model': net.state_dict(),
        'optimizer': opt.state_dict(),
        'sampler_rng': sampler.rng.bit_generator.state,
        'torch_rng': torch.get_rng_state(),
        'config': json.loads(json.dumps(asdict(cfg))),
    }
    save_checkpoint(state, out / 'checkpoint.pt')
    net.save(out / 'featnet.pt', step=step, seed=cfg.seed, **log_meta)


def train_featnet(
    cfg: FeatNetTrainConfig,
    resume: str | None = None,
    sampler: TripletSampler | None = None,
    val: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Train 3DFeat-Net per ``cfg`` and return the run directory.

    ``resume``: a run directory or ``checkpoint.pt`` to continue (its directory becomes the
    output). ``sampler`` / ``val``: the training triplets and the validation batch (default:
    from ``cfg.data_root``'s real scans, plus simulated pairs, and its held-out scans); a
    ``sampler`` needs its ``val``.
    """
    if sampler is not None and val is None:
        raise TrainError('train_featnet: a sampler needs its validation batch (val)')
    world = int(os.environ.get('WORLD_SIZE', '1'))
    rank = int(os.environ.get('RANK', '0'))
    if world > 1:
        dist.init_process_group('nccl' if cfg.device == 'cuda' else 'gloo')
    device = cfg.device
    if device == 'cuda':
        device = f'cuda:{int(os.environ.get("LOCAL_RANK", "0"))}'
        torch.cuda.set_device(device)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)

    ckpt = None
    if resume:
        path = Path(resume)
        path = path / 'checkpoint.pt' if path.is_dir() else path
        ckpt = load_checkpoint(path)
        out = path.parent
    else:
        out = _out_dir(cfg)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / 'config.json').write_text(json.dumps(asdict(cfg), indent=2))
        if not cfg.out and not resume:
            _link_latest(out)

    net = FeatNet(cfg.model).to(device)
    if cfg.init_weights:
        net.load_state_dict(FeatNet.load(cfg.init_weights).state_dict())
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    step = 0
    cache = CachedPairs(cfg.pair_cache) if cfg.pair_cache else None
    if cache is not None and cache.meta['sources'] != cfg.sim_sources:
        raise TrainError(
            f'{cfg.pair_cache} holds sim_sources {cache.meta["sources"]!r}, the run names '
            f'{cfg.sim_sources!r} (its validation worlds follow sim_sources)'
        )
    if sampler is None:
        scans = load_real_scans(Path(cfg.data_root), exclude=cfg.holdout)
        sims = None
        if cfg.pair.sim_fraction > 0:
            sims = [cache] if cache is not None else sim_samplers(cfg.sim_sources)
        sampler = TripletSampler(scans, cfg.pair, seed=cfg.seed * 1000 + rank, sims=sims)
    if ckpt is not None:
        net.load_state_dict(ckpt['model'])
        opt.load_state_dict(ckpt['optimizer'])
        step = ckpt['step']
        sampler.rng.bit_generator.state = ckpt['sampler_rng']  # rank 0's stream
        if rank > 0:
            sampler.rng = np.random.default_rng([cfg.seed, rank, step])
        torch.set_rng_state(ckpt['torch_rng'])
    stage2 = step >= cfg.stage1_steps
    if stage2:
        sampler.config = replace(cfg.pair, random_yaw=True)
    if rank == 0 and val is None:
        held = load_real_scans(Path(cfg.data_root)) if cfg.holdout else scans
        held = {k: v for k, v in held.items() if k in cfg.holdout} or scans
        if len(held) < 2:
            held = {**held, **dict(list(scans.items())[:1])}
        val_pair = replace(cfg.pair, random_yaw=True, sim_fraction=0.0)  # real held-out scans
        val = TripletSampler(held, val_pair, seed=12345)
        val = val.batch(cfg.val_triplets)
    sim_val = None
    if rank == 0 and cfg.pair.sim_fraction > 0:
        sim_pair = replace(cfg.pair, random_yaw=True, sim_fraction=1.0)
        reach = SamplerConfig.positive_max_m if cache is None else cache.meta['positive_max_m']
        sims_val = sim_validation_samplers(cfg.sim_sources, positive_max_m=reach)
        sim_val = TripletSampler({}, sim_pair, seed=54321, sims=sims_val).batch(cfg.val_triplets)

    objective = TripletObjective(net, cfg)
    autocast_dtype = inference_dtype(cfg.precision, device)
    model = objective
    if world > 1:
        model = nn.parallel.DistributedDataParallel(objective, find_unused_parameters=True)
    log = open_appending(out / 'log.jsonl') if rank == 0 else None
    start = last_ckpt = time.monotonic()
    best_val = float('-inf')  # this process's best validation sum -> featnet_best.pt
    bar = tqdm(total=cfg.max_steps, initial=step, disable=rank != 0, desc='featnet')
    while step < cfg.max_steps:
        if step == cfg.stage1_steps and not stage2:
            stage2 = True
            _reset_detector(net)
            if world > 1:  # every rank must start stage 2 from rank 0's detector
                for t in [*net.parameters(), *net.buffers()]:
                    dist.broadcast(t.data, src=0)
            opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
            sampler.config = replace(cfg.pair, random_yaw=True)
        net.train()
        if cfg.freeze_bn:
            freeze_batch_norm(net)
        batch = {k: v.to(device) for k, v in sampler.batch(cfg.batch_size).items()}
        with torch.autocast(
            torch.device(device).type,
            dtype=autocast_dtype,
            enabled=autocast_dtype != torch.float32,
        ):
            losses = model(batch, stage2)
        opt.zero_grad(set_to_none=True)
        losses['loss'].backward()
        opt.step()
        step += 1
        elapsed = time.monotonic() - start
        stop = torch.tensor([float(elapsed > 60 * cfg.max_minutes)], device=device)
        if world > 1:
            dist.all_reduce(stop, op=dist.ReduceOp.MAX)
        bar.update(1)
        if rank == 0:
            row = {k: round(float(v.detach()), 5) for k, v in losses.items()}
            row.update(step=step, stage=2 if stage2 else 1, seconds=round(elapsed, 1))
            bar.set_postfix(loss=row['loss'], stage=row['stage'])
            if step % cfg.val_every == 0 or stop.item() or step == cfg.max_steps:
                samples = cfg.describe_samples or None
                row['val_match_1m'] = round(match_accuracy(net, val, device, stage2, samples), 4)
                if sim_val is not None:
                    row['val_sim_match_1m'] = round(
                        match_accuracy(net, sim_val, device, stage2, samples), 4
                    )
                score = row['val_match_1m'] + row.get('val_sim_match_1m', 0.0)
                if score > best_val:
                    best_val = score
                    net.save(out / 'featnet_best.pt', step=step, seed=cfg.seed, stage=row['stage'])
            log.write(json.dumps(row) + '\n')
            log.flush()
            due = time.monotonic() - last_ckpt > 60 * cfg.checkpoint_minutes
            if due or stop.item() or step == cfg.max_steps:
                _save(out, net, opt, step, sampler, cfg, {'stage': row['stage']})
                last_ckpt = time.monotonic()
        if stop.item():
            break
    bar.close()
    if log is not None:
        log.close()
    if world > 1:
        dist.destroy_process_group()
    return out
