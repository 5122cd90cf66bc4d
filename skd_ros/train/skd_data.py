"""Cached training pairs for SKD: per-candidate saliency, descriptors and positions, with poses.

SKD is trained for a fixed 3DFeat-Net, so everything that depends only on it is computed once
per cloud and cached under ``<cache>/<featnet sha256[:12]>_c<num_candidates>_<sim_sources>_s<seed>/
pair_NNNNN.pt`` (resumable: existing files are kept). Pair ``i`` is self-supervised real (even
``i``: a ``real_scans/`` scan against a rigidly moved (random yaw, <= 3 m shift, small
roll/pitch), 80 %-resampled, jittered copy) or simulated (odd ``i``: the
``SIM_SOURCES[sim_sources]`` streams in turn, source rotated by a random yaw). Both clouds
go through ``Pipeline.preprocess`` (0.2 m voxel grid) and ``num_candidates`` candidates are drawn
as the detectors draw them. Pairs with ``i % VAL_EVERY >= VAL_EVERY - 2`` (one real, one
simulated in each block) are validation pairs. ``skd_train adapt`` writes the same files for
the pairs of a recording, whose clouds are the names of scan files of the folder (each scan
described once, however many pairs it is in; ``load_cache`` shares them).
kitti00 is never read here.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from skd_ros.datasets._geometry import rotation_zyx
from skd_ros.detectors.base import random_subset
from skd_ros.nn.featnet import FeatNet
from skd_ros.nn.saliency import LAYERS, compute_saliency
from skd_ros.nn.skd_net import file_sha256
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.train.data import SIM_SOURCES, load_real_scans

VAL_EVERY = 10
REHEARSAL_ORIGIN = 'rehearsal:'  # origin prefix of a rehearsal pair (skd_train adapt)


@dataclass(frozen=True)
class SkdDataConfig:
    """Where the cached pairs come from and how many."""

    featnet_weights: str = field(
        default='skd_ros/weights/featnet.pt',
        metadata={'help': '3DFeat-Net weights to use', 'flag': '--featnet'},
    )
    real_root: str = field(
        default='../shared/data/real_scans', metadata={'help': 'folder with manifest.tsv'}
    )
    cache: str = field(default='build/skd_cache', metadata={'help': 'cached pairs root'})
    num_pairs: int = field(default=48, metadata={'help': 'pairs to cache'})
    num_candidates: int = field(
        default=4096,
        metadata={'help': 'candidates per scan (what the skd detector scores, PipelineConfig)'},
    )
    mode: str = 'center'
    max_shift_m: float = 3.0
    keep_fraction: float = 0.8
    jitter_sigma: float = 0.01
    tilt_sigma_rad: float = 0.02
    sim_sources: str = field(
        default='streets',
        metadata={
            'help': 'simulated streams of the odd pairs (skd_ros.train.data.SIM_SOURCES)',
            'choices': sorted(SIM_SOURCES),
        },
    )
    seed: int = 0
    threads: int = 2

    def __post_init__(self) -> None:
        if self.num_pairs < 2 or self.num_candidates < 64:
            raise ValueError(f'SkdDataConfig: need num_pairs >= 2, num_candidates >= 64: {self}')
        if self.sim_sources not in SIM_SOURCES:
            raise ValueError(f'SkdDataConfig.sim_sources must be one of {sorted(SIM_SOURCES)}')


def cache_dir(config: SkdDataConfig) -> Path:
    """Cache folder: the 3DFeat-Net's SHA-256 prefix, the candidates, the streams, the seed.

    The seed draws the pairs, so a run of another seed never reads this one's.
    """
    name = f'{file_sha256(config.featnet_weights)[:12]}_c{config.num_candidates}'
    return Path(config.cache) / f'{name}_{config.sim_sources}_s{config.seed}'


def _moved_copy(scan: np.ndarray, config: SkdDataConfig, rng: np.random.Generator):
    """Source = R (resampled, jittered scan) + t; returns (source, T_target_source)."""
    keep = rng.random(len(scan)) < config.keep_fraction
    noise = np.clip(rng.normal(0, config.jitter_sigma, (int(keep.sum()), 3)), -0.05, 0.05)
    tilt = np.clip(rng.normal(0, config.tilt_sigma_rad, 2), -0.06, 0.06)
    rotation = rotation_zyx(tilt[0], tilt[1], rng.uniform(0, 2 * np.pi))
    shift = np.append(rng.uniform(-1, 1, 2) * config.max_shift_m / np.sqrt(2), 0.0)
    source = (scan[keep] + noise) @ rotation.T + shift
    moved = np.eye(4)
    moved[:3, :3], moved[:3, 3] = rotation, shift
    return source.astype(np.float32), np.linalg.inv(moved)


def sim_pair(sampler, index: int, rng: np.random.Generator):
    """Return pair ``index`` of a simulated ``sampler``: target, source (yawed at random), T."""
    pair = sampler.pair(index)
    yaw = np.eye(4)
    yaw[:3, :3] = rotation_zyx(0.0, 0.0, rng.uniform(0, 2 * np.pi))
    source = (pair.source @ yaw[:3, :3].T).astype(np.float32)
    return pair.target, source, pair.T_target_source @ np.linalg.inv(yaw)


class PairSource:
    """The raw clouds of SKD's training pairs (real scans and ``sim_sources`` streams)."""

    def __init__(self, config: SkdDataConfig) -> None:
        self.config = config
        self.scans = load_real_scans(Path(config.real_root))
        self.names = sorted(self.scans)
        self.sources = [
            replace(s, seed=s.seed + config.seed) for s in SIM_SOURCES[config.sim_sources]
        ]
        self.samplers = [s.sampler(negatives=False) for s in self.sources]

    def pair(self, i: int, rng: np.random.Generator):
        """Pair ``i``: (target, source, T_target_source, origin); even real, odd simulated."""
        if i % 2 == 0:
            name = self.names[(i // 2) % len(self.names)]
            source, transform = _moved_copy(self.scans[name], self.config, rng)
            return self.scans[name], source, transform, f'real:{name}'
        index, stream = divmod(i // 2, len(self.sources))  # the streams in turn
        target, source, transform = sim_pair(self.samplers[stream], index, rng)
        s = self.sources[stream]
        return target, source, transform, f'sim:{s.world}/{s.sensor}/{s.rig}:{index}'


def describe_cloud(
    pipeline: Pipeline,
    model: FeatNet,
    points: np.ndarray,
    config: SkdDataConfig,
    seed: int,
    keep_cloud: bool = False,
) -> dict[str, torch.Tensor]:
    """Candidates of one raw cloud: xyz (M,3), score (4,M) for layers 1-4, descriptor (M,D).

    ``keep_cloud`` adds the preprocessed cloud (N,3) and the candidates' rows (M,) in it, what
    the ``skd_fast`` student computes its features from.
    """
    cloud = torch.from_numpy(pipeline.preprocess(points)[0])
    candidates = random_subset(len(cloud), config.num_candidates, seed, 'cpu')
    result = compute_saliency(model, cloud, candidates, LAYERS, config.mode)
    blob = {
        'xyz': cloud[candidates].clone(),
        'score': torch.stack([result.score[layer] for layer in LAYERS]),
        'descriptor': result.descriptor.clone(),
    }
    if keep_cloud:
        blob.update(cloud=cloud, candidates=candidates)
    return blob


def build_cache(
    config: SkdDataConfig, worker: int = 0, workers: int = 1, progress: bool = True
) -> Path:
    """Compute the missing pairs ``i % workers == worker`` of the cache; return its folder."""
    torch.set_num_threads(config.threads)
    out = cache_dir(config)
    out.mkdir(parents=True, exist_ok=True)
    # the preprocessing and the 3DFeat-Net only: no detector weights to load
    pipeline = Pipeline(PipelineConfig(detector='random', featnet_weights=config.featnet_weights))
    model = pipeline.model
    pairs = PairSource(config)
    todo = [i for i in range(worker, config.num_pairs, workers)]
    for i in tqdm(todo, disable=not progress, desc='skd cache', unit='pair'):
        if (out / f'pair_{i:05d}.pt').is_file():
            continue
        rng = np.random.default_rng([config.seed, 0x5CD, i])
        target, source, transform, origin = pairs.pair(i, rng)
        blob = {
            'target': describe_cloud(pipeline, model, target, config, 2 * i),
            'source': describe_cloud(pipeline, model, source, config, 2 * i + 1),
            'T_target_source': torch.from_numpy(transform).float(),
            'origin': origin,
        }
        torch.save(blob, out / f'pair_{i:05d}.pt.tmp')
        (out / f'pair_{i:05d}.pt.tmp').replace(out / f'pair_{i:05d}.pt')
    return out


def _cached(folder: Path, hint: str = '') -> list[tuple[int, dict]]:
    """(file index, pair) of every cached pair of a folder, in index order.

    A pair's cloud is its dict, or the name of a scan file of the folder (``scan_NNNNN``:
    a recorded scan described once for all the pairs it is in, shared by them here).
    """
    folder = Path(folder)
    files = sorted(folder.glob('pair_*.pt'))
    if not files:
        raise FileNotFoundError(f'{folder}: no cached pairs{hint}')
    scans: dict[str, dict] = {}

    def cloud(side: dict | str) -> dict:
        if isinstance(side, dict):
            return side
        if side not in scans:
            scans[side] = torch.load(folder / f'{side}.pt', weights_only=True)
        return scans[side]

    pairs = []
    for path in files:
        blob = torch.load(path, weights_only=True)
        blob['target'], blob['source'] = cloud(blob['target']), cloud(blob['source'])
        pairs.append((int(path.stem.split('_')[1]), blob))
    return pairs


def load_pairs(folder: Path) -> list[dict]:
    """Every cached pair of a folder, in index order (no split: e.g. the forgetting guard's)."""
    return [blob for _, blob in _cached(folder)]


def load_cache(folder: Path) -> tuple[list[dict], list[dict]]:
    """(train pairs, validation pairs) of a cache folder, in index order."""
    train, val = [], []
    for index, blob in _cached(folder, ' (run skd_train skd --build-cache)'):
        (val if index % VAL_EVERY >= VAL_EVERY - 2 else train).append(blob)
    return train, val


def main() -> None:
    """Build the cache: ``python -m skd_ros.train.skd_data [N [WORKER WORKERS]]``."""
    import sys

    n = int(sys.argv[1]) if len(sys.argv) > 1 else SkdDataConfig.num_pairs
    worker, workers = (int(sys.argv[2]), int(sys.argv[3])) if len(sys.argv) > 3 else (0, 1)
    print(build_cache(SkdDataConfig(num_pairs=n, threads=1), worker, workers))


if __name__ == '__main__':
    main()
