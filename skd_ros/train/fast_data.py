"""Cached distillation pairs for ``skd_fast``: the student's features and SKD's logits.

The pairs are SKD's own training pairs (``skd_ros.train.skd_data``: real scans against moved
copies, simulated sweeps of the ``sim_sources`` streams; the same validation rule), here with
the preprocessed cloud, and at every candidate the teacher's logit and the 3DFeat-Net
descriptor (the student's features are computed from the cloud when training, so that a new
feature design needs no new teacher pass). Cached under ``<cache>/<skd sha256[:12]>_c<num_
candidates>_<sim_sources>_s<seed>/pair_NNNNN.pt`` (resumable: existing files are kept). kitti00 is
never read here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from skd_ros.detectors.base import random_subset
from skd_ros.nn.skd_net import SkdNet, file_sha256
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.train.skd_data import PairSource, SkdDataConfig


@dataclass(frozen=True)
class FastDataConfig:
    """Teacher and pairs of the cache."""

    skd_weights: str = field(
        default='skd_ros/weights/skd.pt', metadata={'help': 'the teacher SKD weights'}
    )
    pairs: SkdDataConfig = field(
        default_factory=lambda: SkdDataConfig(sim_sources='zoo', num_pairs=200)
    )
    cache: str = field(default='build/fast_cache', metadata={'help': 'cached pairs root'})


def fast_cache_dir(config: FastDataConfig) -> Path:
    """Cache folder: the teacher's SHA-256 prefix, the candidates, the streams, the pairs' seed."""
    p = config.pairs
    name = f'{file_sha256(config.skd_weights)[:12]}_c{p.num_candidates}_{p.sim_sources}_s{p.seed}'
    return Path(config.cache) / name


def teach_cloud(pipeline: Pipeline, points: np.ndarray, config: FastDataConfig, seed: int):
    """One raw cloud: cloud (N,3), candidates (M,), xyz (M,3), teacher (M,), descriptor (M,D)."""
    cloud = torch.from_numpy(pipeline.preprocess(points)[0])
    candidates = random_subset(len(cloud), config.pairs.num_candidates, seed, 'cpu')
    with torch.inference_mode():
        logits, descriptor = pipeline.detector.logits(cloud, pipeline.model, candidates)
    return {
        'cloud': cloud,
        'candidates': candidates,
        'xyz': cloud[candidates].clone(),
        'teacher': logits.float().clone(),
        'descriptor': descriptor.float().clone(),
    }


def build_fast_cache(config: FastDataConfig, progress: bool = True) -> Path:
    """Compute the missing pairs of the cache; return its folder."""
    p = config.pairs
    torch.set_num_threads(p.threads)
    out = fast_cache_dir(config)
    out.mkdir(parents=True, exist_ok=True)
    pipeline = Pipeline(
        PipelineConfig(
            detector='skd', featnet_weights=p.featnet_weights, skd_weights=config.skd_weights
        )
    )
    pairs = PairSource(p)
    for i in tqdm(range(p.num_pairs), disable=not progress, desc='skd_fast cache', unit='pair'):
        path = out / f'pair_{i:05d}.pt'
        if path.is_file():
            continue
        rng = np.random.default_rng([p.seed, 0xFA5, i])
        target, source, transform, origin = pairs.pair(i, rng)
        blob = {
            'target': teach_cloud(pipeline, target, config, 2 * i),
            'source': teach_cloud(pipeline, source, config, 2 * i + 1),
            'T_target_source': torch.from_numpy(transform).float(),
            'origin': origin,
        }
        torch.save(blob, path.with_suffix('.pt.tmp'))
        path.with_suffix('.pt.tmp').replace(path)
    return out


def teach_cached_pairs(skd_cache: Path, skd_weights: Path, out: Path) -> int:
    """Write the teacher's logits for the pairs of an SKD cache kept with their clouds.

    ``skd_train adapt`` caches its recording's pairs for SKD with the clouds
    (``describe_cloud(keep_cloud=True)``); SKD's logits come from the cached candidates
    without a new 3DFeat-Net pass. Same file names (pairs and the scan files they name), so
    the same validation split. Returns the number of pairs written.
    """
    net = SkdNet.load(skd_weights)
    layer = net.config.layer

    def teach(cloud: dict) -> dict:
        with torch.no_grad():
            logits = net(cloud['xyz'][None], cloud['score'][layer - 1][None],
                         cloud['descriptor'][None])[0]  # fmt: skip
        taught = {key: cloud[key] for key in ('cloud', 'candidates', 'xyz', 'descriptor')}
        return {**taught, 'teacher': logits.float()}

    out.mkdir(parents=True, exist_ok=True)
    files = sorted(Path(skd_cache).glob('*.pt'))
    for path in tqdm(files, desc='skd_fast teacher', unit='file'):
        blob = torch.load(path, weights_only=True)
        if path.name.startswith('scan_'):
            blob = teach(blob)
        else:  # a pair: its clouds, or the names of its scans
            for side in ('target', 'source'):
                if isinstance(blob[side], dict):
                    blob[side] = teach(blob[side])
        torch.save(blob, out / (path.name + '.tmp'))
        (out / (path.name + '.tmp')).replace(out / path.name)
    return sum(path.name.startswith('pair_') for path in files)
