"""Descriptor validation on held-out simulated clusters: false-positive rate at 95 % recall.

The 3DFeat-Net / 3DMatch-style descriptor metric, here on simulated pairs with exact poses, for
the shipped 3DFeat-Net weights, an untrained FeatNet (random init, torch seed 0, the floor) and
Open3D FPFH (the classical reference), all on the same clusters.

    python -m skd_ros.train.descriptor_eval --pairs 12 --clusters 128 --seed 1000 \
        --output build/descriptor_eval.json

Protocol
1. Pairs: ``PairSampler(SamplerConfig(seed=S + w, world=WORLD_STYLES[w], positive_max_m=5,
   negative_min_m=None, n_worlds=1))``; pair k goes to world style ``w = k % 3`` (urban, suburban,
   sparse) as that sampler's pair ``k // 3``. Training draws simulated pairs from sampler seeds
   0-2 only (``skd_ros.train.data.SIM_SOURCES``); world seeds derive from the sampler seed, so
   the default S = 1000 gives worlds that neither training nor the tests (seeds 0-12) use.
2. Two conditions per pair, on the same simulated scans: ``yaw``: the raw source cloud is
   rotated about z by a uniform yaw (``default_rng([S, 0xDE5C, k])``) and the ground truth
   updated; ``no_yaw``: yaw 0. Both clouds are then preprocessed as the pipeline does
   (``Pipeline.preprocess``: range crop, 0.2 m voxel grid, cap at 32768 points).
3. Clusters: a source point is in the overlap when its ground-truth-warped position has a
   target point within ``overlap_m`` (0.3 m); ``clusters`` centres (128) are chosen by
   farthest-point sampling among the overlap points. Each centre's counterpart is the target
   point nearest its warped position.
4. Pairs of clusters, ratio 1:1: matching = (centre i, counterpart i); non-matching = (centre i,
   counterpart j) for one j drawn uniformly among the other centres whose counterpart lies more
   than ``negative_min_m`` (5 m) from centre i's warped position (``default_rng([S, 0x0E6, k,
   condition])``); centres without such a j are dropped from both sets. Negatives are thus real
   cluster centres of the same kind of surface, not random background points.
5. Descriptors at every centre and counterpart, each cloud on its own: ``featnet`` (the shipped
   weights, orientation regressed by its detection branch on both sides), ``featnet_no_orient``
   (same weights, no rotation: shows what the orientation buys under yaw), ``random_init``
   (untrained FeatNet, regressed orientation) and ``fpfh`` (``evaluation.fpfh_at``: 2 m radius,
   100 neighbours, normals from 1 m, L2-normalised 33-D).
6. Distance = L2 between descriptors. FPR@95 = the fraction of non-matching pairs whose distance
   is <= the threshold that accepts 95 % of the matching pairs (``fpr_at_recall``), pooled over
   all pairs of a condition; also per world style.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
from tqdm import tqdm

from skd_ros.evaluation import fpfh_at, yaw_matrix
from skd_ros.formatting import number
from skd_ros.nn.featnet import FeatNet
from skd_ros.nn.ops import farthest_point_sampling, knn
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.sim import PairSampler, SamplerConfig
from skd_ros.sim.config import WORLD_STYLES

CONDITIONS = ('yaw', 'no_yaw')
METHODS = ('featnet', 'featnet_no_orient', 'random_init', 'fpfh')


class DescriptorEvalError(ValueError):
    """A descriptor-evaluation setting is out of range; the message names the field."""


@dataclass(frozen=True)
class DescriptorEvalConfig:
    """What the measurement runs on; ``validate()`` is the one place that checks it."""

    pairs: int = 12
    clusters: int = 128
    seed: int = 1000
    sensor: str = 'hdl64'
    azimuth_steps: int | None = None  # None: the sensor preset (tests use a coarse one)
    max_points: int | None = None  # subsample each simulated scan (None keeps all)
    n_worlds: int = 1  # worlds per style that pairs are drawn from
    positive_max_m: float = 5.0
    overlap_m: float = 0.3
    negative_min_m: float = 5.0
    recall: float = 0.95
    weights: str | None = None  # None: the shipped skd_ros/weights/featnet.pt
    fpfh_radius: float = 2.0
    fpfh_max_nn: int = 100
    normal_radius: float = 1.0

    def validate(self) -> DescriptorEvalConfig:
        """Raise ``DescriptorEvalError`` naming the field, its value and the allowed range."""
        for name in ('pairs', 'clusters', 'n_worlds', 'fpfh_max_nn'):
            if getattr(self, name) < 1:
                _fail(name, getattr(self, name), 'an integer >= 1')
        if self.seed < 0:
            _fail('seed', self.seed, 'an integer >= 0')
        for name in ('positive_max_m', 'overlap_m', 'negative_min_m', 'fpfh_radius'):
            if not getattr(self, name) > 0:
                _fail(name, getattr(self, name), 'a number > 0')
        if not 0.0 < self.recall <= 1.0:
            _fail('recall', self.recall, 'in (0, 1]')
        PipelineConfig(featnet_weights=self.weights).validate()
        return self


def fpr_at_recall(matching: np.ndarray, non_matching: np.ndarray, recall: float = 0.95) -> float:
    """False-positive rate at ``recall``: share of ``non_matching`` distances <= the threshold.

    The threshold is the smallest matching distance that accepts at least ``recall`` of the
    ``matching`` distances, i.e. the ceil(recall * n)-th smallest.
    """
    matching, non_matching = np.asarray(matching), np.asarray(non_matching)
    if matching.size == 0 or non_matching.size == 0:
        raise ValueError('fpr_at_recall: needs at least one matching and one non-matching pair')
    rank = max(1, math.ceil(recall * matching.size - 1e-9))
    threshold = np.partition(matching, rank - 1)[rank - 1]
    return float(np.mean(non_matching <= threshold))


def select_clusters(
    source: np.ndarray,
    target: np.ndarray,
    transform: np.ndarray,
    config: DescriptorEvalConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centres in ``source``, their counterparts in ``target`` and non-matching partners.

    Returns ``centre`` (C,) source indices, ``counterpart`` (C,) target indices, ``partner``
    (C,) positions into ``counterpart`` (centre i's non-matching partner is counterpart
    ``partner[i]``, > negative_min_m from centre i's warped position) and ``keep`` (C,) bool:
    False for a centre that has no such partner (it is left out of both sets).
    """
    warped = (source @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)
    tgt = torch.from_numpy(np.ascontiguousarray(target))[None]
    dist, nearest = knn(tgt, torch.from_numpy(warped)[None], 1)
    overlap = np.flatnonzero(dist[0, :, 0].numpy() <= config.overlap_m)
    if overlap.size < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, np.zeros(0, dtype=bool)
    m = min(config.clusters, overlap.size)
    picked = farthest_point_sampling(torch.from_numpy(source[overlap])[None], m)[0].numpy()
    centre = overlap[picked]
    counterpart = nearest[0, centre, 0].numpy()
    gap = np.linalg.norm(warped[centre, None] - target[counterpart][None], axis=-1)
    score = np.where(gap > config.negative_min_m, rng.random(gap.shape), -1.0)
    partner = score.argmax(axis=1)
    keep = score[np.arange(m), partner] >= 0.0
    return centre, counterpart, partner, keep


def featnet_describer(
    net: FeatNet, oriented: bool
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``f(cloud, index) -> (K, D)`` descriptors of ``net`` at ``cloud[index]``."""

    def describe(cloud: np.ndarray, index: np.ndarray) -> np.ndarray:
        points = torch.from_numpy(np.ascontiguousarray(cloud))[None]
        centres = points[:, torch.from_numpy(index)]
        with torch.inference_mode():
            orientation = net.detect(points, centres)['orientation'] if oriented else None
            return net.describe(points, centres, orientation)['descriptor'][0].numpy()

    return describe


def evaluate(config: DescriptorEvalConfig, progress: bool = True) -> dict:
    """Run the protocol of the module docstring; returns the JSON-ready results."""
    config.validate()
    start = time.perf_counter()
    pipeline = Pipeline(PipelineConfig(detector='random', featnet_weights=config.weights))
    torch.manual_seed(0)
    untrained = FeatNet().eval()
    fpfh = _fpfh_describer(config)
    describers = {
        'featnet': featnet_describer(pipeline.model, True),
        'featnet_no_orient': featnet_describer(pipeline.model, False),
        'random_init': featnet_describer(untrained, True),
    }
    samplers = [_sampler(_sampler_config(config, w)) for w in range(len(WORLD_STYLES))]
    dists = {c: {m: {s: ([], []) for s in WORLD_STYLES} for m in METHODS} for c in CONDITIONS}
    pairs = []
    for k in tqdm(range(config.pairs), desc='descriptor pairs', disable=not progress):
        style = WORLD_STYLES[k % len(WORLD_STYLES)]
        pair = samplers[k % len(WORLD_STYLES)].pair(k // len(WORLD_STYLES))
        target, _ = pipeline.preprocess(pair.target)
        target_fpfh = fpfh(target, np.arange(len(target)))
        yaw = float(np.random.default_rng([config.seed, 0xDE5C, k]).uniform(0.0, 2.0 * math.pi))
        record = {'index': k, 'world': style, 'world_seed': pair.world_seed}
        record |= {'distance_m': pair.distance_m, 'yaw_deg': math.degrees(yaw)}
        for c, condition in enumerate(CONDITIONS):
            rotation = yaw_matrix(yaw if condition == 'yaw' else 0.0)
            raw = pair.source @ rotation[:3, :3].T.astype(np.float32)
            source, _ = pipeline.preprocess(raw)
            rng = np.random.default_rng([config.seed, 0x0E6, k, c])
            transform = pair.T_target_source @ rotation.T
            centre, counterpart, partner, keep = select_clusters(
                source, target, transform, config, rng
            )
            record[f'clusters_{condition}'] = int(keep.sum())
            if not keep.any():
                continue
            for method in METHODS:
                if method == 'fpfh':
                    desc_s, desc_t = fpfh(source, centre[keep]), target_fpfh[counterpart]
                else:
                    desc_s = describers[method](source, centre[keep])
                    desc_t = describers[method](target, counterpart)
                match, other = desc_t[keep], desc_t[partner[keep]]
                dists[condition][method][style][0].append(np.linalg.norm(desc_s - match, axis=1))
                dists[condition][method][style][1].append(np.linalg.norm(desc_s - other, axis=1))
        pairs.append(record)
    return {
        'config': asdict(config),
        'results': {
            c: {m: _summary(per_world, config.recall) for m, per_world in dists[c].items()}
            for c in CONDITIONS
        },
        'pairs': pairs,
        'time_s': time.perf_counter() - start,
    }


def format_table(results: dict) -> str:
    """Markdown table: FPR@95 (pooled and per world style) per condition and method."""
    styles = ' | '.join(WORLD_STYLES)
    lines = [
        f'| condition | method | FPR@95 | {styles} | matching pairs | mean d+ | mean d- |',
        '|---|---|---|' + '---|' * len(WORLD_STYLES) + '---|---|---|',
    ]
    for condition, methods in results['results'].items():
        for method, r in methods.items():
            per_world = ' | '.join(number(r['per_world'][s]['fpr']) for s in WORLD_STYLES)
            lines.append(
                f'| {condition} | {method} | {number(r["fpr"])} | {per_world} | {r["matching"]} | '
                f'{number(r["mean_matching"])} | {number(r["mean_non_matching"])} |'
            )
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: run the measurement, print the table, optionally write JSON."""
    parser = argparse.ArgumentParser(
        prog='python -m skd_ros.train.descriptor_eval',
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument('--pairs', type=int, default=DescriptorEvalConfig.pairs)
    parser.add_argument('--clusters', type=int, default=DescriptorEvalConfig.clusters)
    parser.add_argument('--seed', type=int, default=DescriptorEvalConfig.seed)
    parser.add_argument('--sensor', default=DescriptorEvalConfig.sensor)
    parser.add_argument('--azimuth-steps', type=int, default=None)
    parser.add_argument('--max-points', type=int, default=None)
    parser.add_argument('--weights', default=None, help='3DFeat-Net weights (default: shipped)')
    parser.add_argument('--threads', type=int, default=2, help='torch CPU threads')
    parser.add_argument('--output', default=None, help='write the results JSON here')
    parser.add_argument('--no-progress', action='store_true')
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = DescriptorEvalConfig(
        pairs=args.pairs,
        clusters=args.clusters,
        seed=args.seed,
        sensor=args.sensor,
        azimuth_steps=args.azimuth_steps,
        max_points=args.max_points,
        weights=args.weights,
    )
    results = evaluate(config, progress=not args.no_progress)
    print(format_table(results))
    print(f'{len(results["pairs"])} pairs in {results["time_s"]:.0f} s')
    if args.output:
        with open(args.output, 'w') as f:
            json.dump(results, f, indent=1)
            f.write('\n')
        print(f'wrote {args.output}')
    return 0


def _sampler_config(config: DescriptorEvalConfig, w: int) -> SamplerConfig:
    return SamplerConfig(
        seed=config.seed + w,
        sensor=config.sensor,
        world=WORLD_STYLES[w],
        n_worlds=config.n_worlds,
        positive_max_m=config.positive_max_m,
        negative_min_m=None,
        max_points=config.max_points,
        azimuth_steps=config.azimuth_steps,
    )


@functools.lru_cache(maxsize=len(WORLD_STYLES))
def _sampler(config: SamplerConfig) -> PairSampler:
    """One sampler per sampler config, so its worlds are built once per process."""
    return PairSampler(config)


def _fpfh_describer(
    config: DescriptorEvalConfig,
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    def describe(cloud: np.ndarray, index: np.ndarray) -> np.ndarray:
        return fpfh_at(cloud, index, config.fpfh_radius, config.fpfh_max_nn, config.normal_radius)

    return describe


def _summary(per_world: dict[str, tuple[list, list]], recall: float) -> dict:
    """FPR at ``recall`` pooled over all worlds and per world, with counts and mean distances."""
    pooled = [_cat([d for s in per_world for d in per_world[s][i]]) for i in (0, 1)]

    def stats(match: np.ndarray, other: np.ndarray) -> dict:
        if match.size == 0:
            return {'fpr': None, 'matching': 0, 'mean_matching': None, 'mean_non_matching': None}
        return {
            'fpr': fpr_at_recall(match, other, recall),
            'matching': int(match.size),
            'mean_matching': float(match.mean()),
            'mean_non_matching': float(other.mean()),
        }

    out = stats(*pooled)
    out['per_world'] = {s: stats(_cat(per_world[s][0]), _cat(per_world[s][1])) for s in per_world}
    return out


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0)


def _fail(name: str, value, allowed: str) -> None:
    raise DescriptorEvalError(f'DescriptorEvalConfig.{name}={value!r}: must be {allowed}')


if __name__ == '__main__':
    raise SystemExit(main())
