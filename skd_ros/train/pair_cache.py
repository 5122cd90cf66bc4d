"""Simulated training pairs rendered once and read back (``skd_train pairs``).

Ray-casting three sweeps and building the worlds is most of a 3DFeat-Net step's cost, and it
is the same work every epoch: the cache renders ``pairs_per_source`` pairs of every stream of
``SIM_SOURCES[sources]`` (positives ``0..positive_max_m`` apart, exact poses), crops each sweep
to ``crop_radius_m`` and voxelises it at ``voxel_m`` (finer than training's 0.2 m, so the
sampler's shifted-grid voxelisation still varies), and writes one ``.npz`` per pair plus
``cache.json`` (what is in it). ``CachedPairs`` serves them with the ``PairSampler.pair(i)``
interface, so ``TripletSampler`` draws from either. Building is resumable (files already
written are kept) and a larger ``pairs_per_source`` extends a cache.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from skd_ros.nn.ops import voxel_downsample
from skd_ros.sim.pairs import ScanPair
from skd_ros.train.data import SIM_SOURCES, DataError

CACHE_VERSION = 1


@dataclass(frozen=True)
class PairCacheConfig:
    """What ``build_pair_cache`` renders."""

    sources: str = field(
        default='zoo',
        metadata={
            'help': 'simulated streams (skd_ros.train.data.SIM_SOURCES)',
            'choices': sorted(SIM_SOURCES),
        },
    )
    pairs_per_source: int = field(default=64, metadata={'help': 'pairs of each stream'})
    positive_max_m: float = field(
        default=30.0, metadata={'help': 'farthest the two scans of a pair are apart, m'}
    )
    crop_radius_m: float = field(default=25.0, metadata={'help': 'radius kept of a scan, m'})
    voxel_m: float = field(default=0.1, metadata={'help': 'voxel grid of the kept clouds, m'})

    def __post_init__(self) -> None:
        if self.sources not in SIM_SOURCES:
            raise DataError(f'sources must be one of {sorted(SIM_SOURCES)}: {self.sources!r}')
        if self.pairs_per_source < 1:
            raise DataError(f'pairs_per_source must be >= 1, got {self.pairs_per_source}')
        if not 0.1 <= self.positive_max_m <= 50.0:
            raise DataError(f'positive_max_m must be in [0.1, 50], got {self.positive_max_m}')
        if self.crop_radius_m <= 0 or self.voxel_m <= 0:
            raise DataError('crop_radius_m and voxel_m must be > 0')


def _compact(xyz: np.ndarray, config: PairCacheConfig) -> np.ndarray:
    near = xyz[np.hypot(xyz[:, 0], xyz[:, 1]) <= config.crop_radius_m]
    return voxel_downsample(np.ascontiguousarray(near, dtype=np.float32), config.voxel_m)[0]


def build_pair_cache(out: str | Path, config: PairCacheConfig) -> Path:
    """Render the pairs of ``config`` into ``out`` (kept where already there) -> ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {'version': CACHE_VERSION, **asdict(config)}
    index = out / 'cache.json'
    if index.exists():  # a larger pairs_per_source extends a cache; anything else is another
        old = json.loads(index.read_text())
        if {**old, 'pairs_per_source': 0} != {**meta, 'pairs_per_source': 0}:
            raise DataError(f'{index}: a cache of another configuration is there: {old}')
    index.write_text(json.dumps(meta, indent=2))
    sources = SIM_SOURCES[config.sources]
    samplers = [s.sampler(positive_max_m=config.positive_max_m) for s in sources]
    jobs = [(s, i) for i in range(config.pairs_per_source) for s in range(len(sources))]
    for s, i in tqdm(jobs, desc='pairs', unit='pair'):
        path = out / f'{s:02d}_{i:05d}.npz'
        if path.exists():
            continue
        pair = samplers[s].pair(i)
        tmp = path.with_suffix('.tmp.npz')
        np.savez(
            tmp,
            source=_compact(pair.source, config),
            target=_compact(pair.target, config),
            negative=_compact(pair.negative, config),
            T_target_source=pair.T_target_source,
            distance_m=pair.distance_m,
            negative_distance_m=pair.negative_distance_m,
            world_seed=pair.world_seed,
        )
        tmp.replace(path)  # a killed build leaves no half-written pair
    return out


class CachedPairs:
    """The pairs of a ``build_pair_cache`` folder, served as ``PairSampler.pair(i)`` does."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        index = self.folder / 'cache.json'
        if not index.is_file():
            raise DataError(f'{self.folder}: no cache.json (build it with `skd_train pairs`)')
        self.meta = json.loads(index.read_text())
        if self.meta.get('version') != CACHE_VERSION:
            raise DataError(f'{index}: cache version {self.meta.get("version")}, need 1')
        self.files = sorted(self.folder.glob('[0-9][0-9]_[0-9][0-9][0-9][0-9][0-9].npz'))
        if not self.files:
            raise DataError(f'{self.folder}: the cache holds no pairs yet')

    def __len__(self) -> int:
        return len(self.files)

    def pair(self, index: int) -> ScanPair:
        """Pair ``index`` modulo the cache's size."""
        path = self.files[index % len(self.files)]
        try:
            with np.load(path) as f:
                return ScanPair(
                    source=f['source'],
                    target=f['target'],
                    T_target_source=f['T_target_source'],
                    negative=f['negative'],
                    distance_m=float(f['distance_m']),
                    negative_distance_m=float(f['negative_distance_m']),
                    world_seed=int(f['world_seed']),
                )
        except (OSError, KeyError, ValueError) as exc:
            raise DataError(f'{path}: unreadable cached pair ({exc})') from None
