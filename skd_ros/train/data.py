"""Training triplets for 3DFeat-Net: (anchor, positive, negative) clouds with known poses.

Self-supervised from ``real_scans/``: the positive is the anchor scan rigidly moved (translation
<= ``max_shift_m`` horizontally, so positives are <= 5 m apart), voxelised on a shifted grid,
randomly subsampled and jittered; the negative is a different scan (different places, > 50 m
apart by construction). Frames that are not sensor-centred (manifest ``note``) need no special
care: the crop is a horizontal disc about the origin, and the network sees only offsets.

Simulated pairs (``PairConfig.sim_fraction`` of the triplets, from ``skd_ros.sim.PairSampler``):
anchor and positive are two real sweeps of one simulated place (<= 5 m apart, exact relative
pose), the negative a sweep > 50 m away; the anchor keypoints are drawn where the positive saw
the scene too, so their warped positions have a neighbourhood in the positive.

Every cloud is returned as ``support`` (``support_points`` points of the 0.2 m voxel crop, the
neighbourhoods are drawn from it, as dense as the test data) and ``centers`` (``num_clusters``
points by farthest-point sampling of a ``sample_points`` subset: 4096 / 512, as in 3DFeat-Net's
training, Yew & Lee, ECCV 2018).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from skd_ros.datasets._geometry import rotation_zyx
from skd_ros.nn.ops import farthest_point_sampling, voxel_downsample
from skd_ros.sim import PairSampler, SamplerConfig


@dataclass(frozen=True)
class SimSource:
    """One stream of simulated training pairs: world style, sensor, rig, sampler seed.

    negative_min_m: the negative's minimum distance (the indoor and construction worlds are
    50-110 m across, so there it must be at most ~30 m).
    """

    world: str
    sensor: str
    rig: str
    seed: int
    negative_min_m: float = 50.0

    def sampler(
        self, negatives: bool = True, positive_max_m: float = SamplerConfig.positive_max_m
    ) -> PairSampler:
        """Return the endless pair stream of this source.

        ``negatives``: with far scans. ``positive_max_m``: the farthest positive, capped at
        the source's ``negative_min_m`` (a positive must be nearer than any negative).
        """
        return PairSampler(
            SamplerConfig(
                seed=self.seed,
                sensor=self.sensor,
                world=self.world,
                rig=self.rig,
                positive_max_m=min(positive_max_m, self.negative_min_m),
                negative_min_m=self.negative_min_m if negatives else None,
            )
        )


# Training streams by name. Held-out descriptor validation (train/descriptor_eval.py) uses
# sampler seeds >= 1000, so its worlds are never trained on. 'streets': the vehicle LiDARs the
# first weights trained on; 'zoo': those plus other sensors, rigs and scenes, never one of
# HELD_OUT_SENSORS or HELD_OUT_WORLDS.
SIM_SOURCES: dict[str, tuple[SimSource, ...]] = {
    'streets': (
        SimSource('urban', 'hdl64', 'car', 0),
        SimSource('suburban', 'os1-128', 'car', 1),
        SimSource('sparse', 'hdl32', 'car', 2),
    ),
}
SIM_SOURCES['zoo'] = SIM_SOURCES['streets'] + (
    SimSource('forest', 'os1-64', 'legged', 3, negative_min_m=30.0),
    SimSource('construction', 'xt32', 'handheld', 4, negative_min_m=25.0),
    SimSource('suburban', 'livox', 'car', 5),
    SimSource('urban', 'os1-64', 'handheld', 6),
    SimSource('sparse', 'xt32', 'legged', 7),
)
SIM_TRIES = 20  # simulated triplets drawn before a too-sparse stream is an error

# Never trained on (the held-out-sensor evaluation's sensors and world; a test checks it).
HELD_OUT_SENSORS = ('vlp16', 'os0-128')
HELD_OUT_WORLDS = ('indoor',)


def sim_samplers(
    sources: str = 'streets',
    seed_offset: int = 0,
    positive_max_m: float = SamplerConfig.positive_max_m,
) -> list[PairSampler]:
    """Return the simulated-pair streams ``SIM_SOURCES[sources]``, sampler seeds + offset."""
    if sources not in SIM_SOURCES:
        raise DataError(f'unknown simulated sources {sources!r}: one of {sorted(SIM_SOURCES)}')
    return [
        replace(s, seed=s.seed + seed_offset).sampler(positive_max_m=positive_max_m)
        for s in SIM_SOURCES[sources]
    ]


def sim_validation_samplers(
    sources: str = 'streets', positive_max_m: float = SamplerConfig.positive_max_m
) -> list[PairSampler]:
    """Return the same streams in other worlds (sampler seed + 1000): validation only."""
    return sim_samplers(sources, seed_offset=1000, positive_max_m=positive_max_m)


class DataError(ValueError):
    """Training data is missing or malformed."""


@dataclass(frozen=True)
class PairConfig:
    """How training clouds are cut, moved and noised (by default as 3DFeat-Net's training)."""

    crop_radius_m: float = 20.0
    voxel_m: float = 0.2
    support_points: int = field(default=16384, metadata={'help': 'points of each cloud'})
    sample_points: int = field(default=4096, metadata={'help': 'points the net samples'})
    num_clusters: int = field(default=512, metadata={'help': 'keypoint clusters per cloud'})
    max_shift_m: float = 3.0
    keep_fraction: float = 0.8
    jitter_sigma: float = 0.01
    jitter_clip: float = 0.05
    shift_m: float = 0.1
    rot_sigma: float = 0.06
    rot_clip: float = 0.18
    random_yaw: bool = False
    sim_fraction: float = field(
        default=0.0,
        metadata={
            'help': 'share of triplets from simulated pairs (skd_ros.sim), '
            'the rest from real scans'
        },
    )
    overlap_cell_m: float = 0.5

    def __post_init__(self) -> None:
        if not 0 <= self.sim_fraction <= 1:
            raise ValueError(f'PairConfig.sim_fraction must be in [0, 1], got {self.sim_fraction}')
        if not 0 < self.keep_fraction <= 1:
            raise ValueError(
                f'PairConfig.keep_fraction must be in (0, 1], got {self.keep_fraction}'
            )
        if not self.num_clusters <= self.sample_points <= self.support_points:
            raise ValueError(
                'PairConfig: need num_clusters <= sample_points <= support_points, got '
                f'{self.num_clusters}, {self.sample_points}, {self.support_points}'
            )
        if self.max_shift_m > 5.0:
            raise ValueError(
                f'PairConfig.max_shift_m={self.max_shift_m}: positives must be <= 5 m'
            )


def load_real_scans(root: Path, exclude: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read ``root/manifest.tsv`` and the float32 N x 4 scans it names -> name: xyz (N,3)."""
    manifest = Path(root) / 'manifest.tsv'
    if not manifest.is_file():
        raise DataError(f'{manifest}: manifest not found')
    with manifest.open() as f:
        names = [row['name'] for row in csv.DictReader(f, delimiter='\t')]
    scans = {}
    for name in names:
        if name in exclude:
            continue
        path = Path(root) / f'{name}.bin'
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size == 0 or raw.size % 4:
            raise DataError(f'{path}: expected float32 N x 4, got {raw.size} values')
        scans[name] = raw.reshape(-1, 4)[:, :3].copy()
    if len(scans) < 2:
        raise DataError(f'{manifest}: need at least 2 scans (negatives), found {len(scans)}')
    return scans


class TripletSampler:
    """Draws (anchor, positive, negative) triplets from real scans; reproducible per seed."""

    def __init__(
        self,
        scans: dict[str, np.ndarray],
        config: PairConfig,
        seed: int,
        sims: list[PairSampler] | None = None,
    ):
        if config.sim_fraction > 0 and not sims:
            raise DataError('PairConfig.sim_fraction > 0 needs simulated pair samplers')
        self.names = sorted(scans)
        self.scans = scans
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.sims = sims or []

    def _small_rotation(self) -> np.ndarray:
        c = self.config
        angles = np.clip(self.rng.normal(0, c.rot_sigma, 3), -c.rot_clip, c.rot_clip)
        if c.random_yaw:
            angles[2] = self.rng.uniform(0, 2 * np.pi)
        return rotation_zyx(*angles)

    def _cloud(self, xyz: np.ndarray, keep: float) -> np.ndarray:
        """Voxelise on a randomly shifted grid, subsample, crop to a disc, jitter."""
        c = self.config
        near = xyz[np.hypot(xyz[:, 0], xyz[:, 1]) <= c.crop_radius_m]
        offset = self.rng.uniform(0, c.voxel_m, 3)
        vox, _ = voxel_downsample((near + offset).astype(np.float32), c.voxel_m)
        vox = vox - offset
        if keep < 1:
            vox = vox[self.rng.random(len(vox)) < keep]
        noise = np.clip(
            self.rng.normal(0, c.jitter_sigma, vox.shape), -c.jitter_clip, c.jitter_clip
        )
        return (vox + noise).astype(np.float32)

    def _finish(
        self, cloud: np.ndarray, keypoint_mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """-> support (support_points, 3), centres (num_clusters, 3).

        ``keypoint_mask``: the points that centres may be drawn from (all when None or when
        fewer than ``num_clusters`` are allowed).
        """
        c = self.config
        if len(cloud) < c.num_clusters:  # sparser than sample_points: drawn with replacement
            raise DataError(f'cloud has {len(cloud)} points after cropping, < {c.num_clusters}')
        pick = self.rng.choice(len(cloud), c.support_points, replace=len(cloud) < c.support_points)
        support = cloud[pick]
        pool = cloud
        if keypoint_mask is not None and keypoint_mask.sum() >= c.num_clusters:
            pool = cloud[keypoint_mask]
        take = self.rng.choice(len(pool), c.sample_points, replace=len(pool) < c.sample_points)
        sample = torch.from_numpy(pool[take])
        fps = farthest_point_sampling(sample.unsqueeze(0), c.num_clusters)[0]
        return support, sample[fps].numpy()

    def _pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Draw a random augmentation pose: rotation and a +-shift_m shift."""
        shift = self.rng.uniform(-self.config.shift_m, self.config.shift_m, 3)
        return self._small_rotation(), shift

    def sample(self) -> dict[str, np.ndarray]:
        """One triplet: support/centres of anchor, positive, negative, and T_positive_anchor."""
        if self.sims and self.rng.random() < self.config.sim_fraction:
            for _ in range(SIM_TRIES):  # a sweep of a wall at arm's length can be too sparse
                try:
                    return self._sim_sample()
                except DataError:
                    continue
            raise DataError(f'{SIM_TRIES} simulated triplets in a row too sparse to sample')
        c = self.config
        a, n = self.rng.choice(len(self.names), 2, replace=False)
        scan = self.scans[self.names[a]]
        ang, dist = self.rng.uniform(0, 2 * np.pi), c.max_shift_m * np.sqrt(self.rng.random())
        centre = np.array([dist * np.cos(ang), dist * np.sin(ang), 0.0])
        (rot_a, s_a), (rot_p, s_p), (rot_n, s_n) = self._pose(), self._pose(), self._pose()
        # x_a = R_a x + s_a, x_p = R_p (x - centre) + s_p  =>  x_p = R x_a + t
        anchor = self._cloud(scan @ rot_a.T + s_a, 1.0)
        positive = self._cloud((scan - centre) @ rot_p.T + s_p, c.keep_fraction)
        negative = self._cloud(self.scans[self.names[n]] @ rot_n.T + s_n, 1.0)
        r = rot_p @ rot_a.T
        t = s_p - rot_p @ centre - r @ s_a
        return self._triplet(anchor, positive, negative, r, t)

    def _sim_sample(self) -> dict[str, np.ndarray]:
        """Draw a triplet from a simulated pair: two sweeps of one place and a far one."""
        sim = self.sims[int(self.rng.integers(len(self.sims)))]
        pair = sim.pair(int(self.rng.integers(2**31)))
        (rot_a, s_a), (rot_p, s_p), (rot_n, s_n) = self._pose(), self._pose(), self._pose()
        anchor = self._cloud(pair.source @ rot_a.T + s_a, 1.0)
        positive = self._cloud(pair.target @ rot_p.T + s_p, self.config.keep_fraction)
        negative = self._cloud(pair.negative @ rot_n.T + s_n, 1.0)
        # x_t = R0 x_s + t0, x_a = R_a x_s + s_a, x_p = R_p x_t + s_p  =>  x_p = R x_a + t
        rot0, t0 = pair.T_target_source[:3, :3], pair.T_target_source[:3, 3]
        r = rot_p @ rot0 @ rot_a.T
        t = rot_p @ t0 + s_p - r @ s_a
        seen = _cells(positive, self.config.overlap_cell_m)
        overlap = np.isin(_cells(anchor @ r.T + t, self.config.overlap_cell_m), seen)
        return self._triplet(anchor, positive, negative, r, t, overlap)

    def _triplet(self, anchor, positive, negative, r, t, anchor_mask=None) -> dict:
        """Support/centres of the three clouds (in that order) and the pose x_p = R x_a + t."""
        out = {}
        for key, cloud, mask in (
            ('anchor', anchor, anchor_mask),
            ('positive', positive, None),
            ('negative', negative, None),
        ):
            out[f'{key}_support'], out[f'{key}_centers'] = self._finish(cloud, mask)
        out['R'] = r.astype(np.float32)
        out['t'] = t.astype(np.float32)
        return out

    def batch(self, size: int) -> dict[str, torch.Tensor]:
        """``size`` triplets stacked into tensors (B, ...)."""
        items = [self.sample() for _ in range(size)]
        return {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}


def _cells(xyz: np.ndarray, cell_m: float) -> np.ndarray:
    """One int64 key per point: its cell of a ``cell_m`` grid (for overlap tests)."""
    ijk = np.floor(xyz / cell_m).astype(np.int64) + (1 << 20)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]
