"""Context pretraining (``skd_train context``): PCA of the descriptors, then the X-Conv network.

The feature task: from geometry alone (the candidates' positions), predict the whitened PCA
components of the 3DFeat-Net descriptor at every candidate through the 2-D context latent and a
linear decoder (MSE), so that the latent summarises what the descriptor sees around a point. The
PCA (the fewest components with >= ``variance`` of the training descriptors' variance) is fitted
here on the cached training pairs (``skd_ros.train.skd_data``) and saved with the context
weights in ``context.pt``; ``skd_train skd`` starts from that file.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from skd_ros.jsonl import open_appending
from skd_ros.nn.skd_net import PCA, file_sha256
from skd_ros.nn.xconv import ContextConfig, ContextNet
from skd_ros.train.checkpoint import restore_training, save_training
from skd_ros.train.skd_data import SkdDataConfig, cache_dir, load_cache


@dataclass(frozen=True)
class ContextTrainConfig:
    """Context pretraining run."""

    out: str = field(
        default='runs/context', metadata={'help': 'run folder (context.pt is written there)'}
    )
    data: SkdDataConfig = field(default_factory=SkdDataConfig)
    context: ContextConfig = field(default_factory=ContextConfig)
    variance: float = field(default=0.9, metadata={'help': 'PCA variance kept'})
    lr: float = field(default=1e-3, metadata={'help': "Adam's learning rate"})
    max_steps: int = field(default=3000, metadata={'help': 'step cap'})
    max_minutes: float = field(default=10.0, metadata={'help': 'wall-time cap, minutes'})
    checkpoint_every: int = 100
    val_every: int = 100
    seed: int = field(default=0, metadata={'help': 'seed of the weights and the pairs'})
    threads: int = field(default=2, metadata={'help': 'torch CPU threads'})


def random_yaw(xyz: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Rotate (N,3) about z by a uniform random angle (the context net is not yaw invariant)."""
    angle = float(torch.rand(1, generator=generator)) * 2 * torch.pi
    c, s = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
    rotation = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return xyz @ rotation.T


def _clouds(pairs: list[dict]) -> list[dict]:
    return [pair[side] for pair in pairs for side in ('target', 'source')]


def train_context(cfg: ContextTrainConfig, resume: bool = False) -> Path:
    """Fit the PCA, pretrain the context network; write ``<out>/context.pt``; return ``out``."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'config.json').write_text(json.dumps(asdict(cfg), indent=2))
    train, val = load_cache(cache_dir(cfg.data))
    train, val = _clouds(train), _clouds(val)
    pca = PCA.fit(torch.cat([c['descriptor'] for c in train]), cfg.variance)
    net = ContextNet(cfg.context)
    decoder = nn.Linear(cfg.context.latent, pca.components.shape[0])
    modules = {'net': net, 'decoder': decoder}
    params = [*net.parameters(), *decoder.parameters()]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    step, best = 0, float('inf')
    ckpt_path = out / 'checkpoint.pt'
    if resume and ckpt_path.is_file():
        step, best, _ = restore_training(ckpt_path, modules, opt, generator)

    def loss_of(cloud: dict, augment: bool) -> torch.Tensor:
        xyz = random_yaw(cloud['xyz'], generator) if augment else cloud['xyz']
        pred = decoder(net(xyz[None]))[0]
        return (pred - pca(cloud['descriptor'])).square().mean()

    log = open_appending(out / 'log.jsonl')
    start = time.monotonic()
    bar = tqdm(total=cfg.max_steps, initial=step, desc='context')
    while step < cfg.max_steps and time.monotonic() - start < 60 * cfg.max_minutes:
        cloud = train[int(torch.randint(len(train), (1,), generator=generator))]
        loss = loss_of(cloud, augment=True)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        bar.update()
        record = {'step': step, 'loss': float(loss), 'minutes': (time.monotonic() - start) / 60}
        if step % cfg.val_every == 0 or step == cfg.max_steps:
            with torch.no_grad():
                record['val_mse'] = float(sum(loss_of(c, False) for c in val) / len(val))
            if record['val_mse'] < best:
                best = record['val_mse']
                _save_context(out / 'context.pt', net, pca, cfg, step, best)
        if step % cfg.checkpoint_every == 0:
            save_training(ckpt_path, modules, opt, generator, step, best)
        log.write(json.dumps(record) + '\n')
        log.flush()
    bar.close()
    if not (out / 'context.pt').is_file():
        _save_context(out / 'context.pt', net, pca, cfg, step, best)
    return out


def _save_context(path: Path, net: ContextNet, pca: PCA, cfg, step: int, val_mse: float) -> None:
    torch.save(
        {
            'context_config': asdict(cfg.context),
            'context_state': net.state_dict(),
            'pca_state': pca.state_dict(),
            'pca_dim': int(pca.components.shape[0]),
            'featnet_sha256': file_sha256(cfg.data.featnet_weights),
            'metadata': {'step': step, 'val_mse': val_mse, 'variance': cfg.variance},
        },
        path,
    )
