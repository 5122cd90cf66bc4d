"""Offline evaluation per the protocol: detectors x K over ground-truth pairs -> all metrics.

``evaluate_pairs(pairs, config)`` runs over any list of ``EvalPair`` (``skd_replay`` builds them
from bags, KITTI folders and pose files); ``evaluate(config)`` is its kitti00 front end: pairs
from ``load_pairs``, where for each pair ``i j T_i_j`` the target is scan i and the source is
scan j rotated by a random yaw (fixed seed, ground truth updated), so the descriptors must be
rotation invariant about z. Each method
``NAME`` runs the pipeline with detector NAME and 3DFeat-Net descriptors; ``NAME+fpfh`` keeps the
detector's keypoints but describes them with Open3D FPFH (2 m radius) on the preprocessed cloud,
the classical reference row. Metric definitions: ``skd_ros.metrics``.

    python -m skd_ros.evaluation --data ../shared/data/kitti00 --detectors featnet,random \
        --num-keypoints 512
"""

from __future__ import annotations

import argparse
import json
import math
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from tqdm import tqdm

from skd_ros.datasets import read_pairs
from skd_ros.datasets.kitti import read_bin
from skd_ros.formatting import number
from skd_ros.metrics import (
    MATCHING_THRESHOLDS_M,
    accepted_table,
    matching_curve,
    matching_errors,
    matching_score,
    registration_success,
    registration_table,
    repeatability,
)
from skd_ros.nn.featnet import PRECISIONS
from skd_ros.nn.saliency import memoised
from skd_ros.pipeline import ConfigError, Keypoints, Pipeline, PipelineConfig
from skd_ros.registration import (
    PRODUCT_MUTUAL,
    AcceptanceConfig,
    RansacConfig,
    accept,
    pose_errors,
    refine_icp,
    register,
)

FPFH_SUFFIX = '+fpfh'
MIN_POINTS = 3  # a pair whose preprocessed scan has fewer is skipped and counted
TARGET_CACHE = 64  # target scans whose keypoints a worker thread keeps
NUMERIC_COLUMNS = ('repeatability_0.5m', 'rte_m', 'rre_deg', 'rre_euler_deg', 'iterations',
                   'inlier_ratio')  # fmt: skip
ICP_COLUMNS = ('icp_rte_m', 'icp_rre_deg', 'icp_rre_euler_deg')


@dataclass(frozen=True)
class EvaluationConfig:
    """What to evaluate and how; defaults follow the paper's protocol (Tinchev et al., Sec. IV)."""

    data: str = ''  # kitti00-layout folder, for evaluate(); evaluate_pairs() ignores it
    methods: tuple[str, ...] = ('featnet', 'random')
    num_keypoints: tuple[int, ...] = (512,)
    pairs_file: str = 'pairs_refined.txt'
    yaw_seed: int = 0
    max_pairs: int | None = None
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)  # the product's rule
    mutual: bool = PRODUCT_MUTUAL  # the product row's matching (the protocol's: every anchor)
    fpfh_radius: float = 2.0
    fpfh_max_nn: int = 100
    normal_radius: float = 1.0
    icp: bool = False  # also refine each RANSAC pose with point-to-plane ICP (1 m) and report it
    workers: int = 1  # threads over pairs

    def validate(self) -> EvaluationConfig:
        """Raise ``ConfigError`` naming the field and the problem."""
        if self.data and not (Path(self.data) / self.pairs_file).is_file():
            raise ConfigError(f'EvaluationConfig.data={self.data!r}: no {self.pairs_file} there')
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ConfigError(f'EvaluationConfig.workers={self.workers!r}: must be an int >= 1')
        if not self.methods:
            raise ConfigError('EvaluationConfig.methods: empty; give at least one detector')
        for method in self.methods:
            replace(self.pipeline, detector=_detector_of(method)).validate()
        if not self.num_keypoints or min(self.num_keypoints) < 1:
            raise ConfigError(f'EvaluationConfig.num_keypoints={self.num_keypoints}: need >= 1')
        if self.max_pairs is not None and self.max_pairs < 1:
            raise ConfigError(f'EvaluationConfig.max_pairs={self.max_pairs}: must be >= 1')
        self.ransac.validate()
        self.acceptance.validate()
        return self


@dataclass
class EvalPair:
    """One pair: target scan i, yaw-rotated source scan j, ``T`` mapping source -> target."""

    i: int
    j: int
    yaw_rad: float
    target: np.ndarray
    source: np.ndarray
    T_target_source: np.ndarray  # noqa: N815 (the transform's conventional name)


def yaw_matrix(yaw: float) -> np.ndarray:
    """4x4 rotation about z by ``yaw`` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.eye(4)
    rotation[:2, :2] = [[c, -s], [s, c]]
    return rotation


def load_pairs(
    data: str | Path, pairs_file: str = 'pairs_refined.txt', yaw_seed: int = 0
) -> list[EvalPair]:
    """Read the pairs and their scans; rotate each source by a uniform yaw in [0, 2 pi).

    The yaws come from ``numpy.random.default_rng(yaw_seed)``, one per pair in file order; the
    rotated source is ``Rz p_j`` and the ground truth becomes ``T_i_j Rz^-1``.
    """
    data = Path(data)
    pairs = read_pairs(data / pairs_file)
    yaws = np.random.default_rng(yaw_seed).uniform(0.0, 2.0 * math.pi, len(pairs))
    scans: dict[int, np.ndarray] = {}
    out = []
    for pair, yaw in zip(pairs, yaws, strict=True):
        for index in (pair.i, pair.j):
            if index not in scans:
                scans[index] = read_bin(data / f'{index:06d}.bin', 'kitti')[0]
        out.append(yawed_pair(pair.i, pair.j, scans[pair.i], scans[pair.j], pair.T_i_j, yaw))
    return out


def yawed_pair(
    i: int,
    j: int,
    target: np.ndarray,
    source: np.ndarray,
    T_i_j: np.ndarray,  # noqa: N803 (the transform's conventional name)
    yaw: float,
) -> EvalPair:
    """Build an ``EvalPair`` whose source is ``Rz(yaw) p_j`` and truth ``T_i_j Rz^-1``."""
    rotation = yaw_matrix(float(yaw))
    if yaw:
        source = (source @ rotation[:3, :3].T.astype(np.float32)).astype(np.float32)
    return EvalPair(i, j, float(yaw), target, source, np.asarray(T_i_j) @ rotation.T)


def fpfh_at(
    cloud: np.ndarray, index: np.ndarray, radius: float, max_nn: int, normal_radius: float
) -> np.ndarray:
    """Open3D FPFH (33-D, L2-normalised) of ``cloud`` points ``index``, computed on the cloud."""
    return fpfh_features(cloud, radius, max_nn, normal_radius)[index]


def fpfh_features(
    cloud: np.ndarray, radius: float, max_nn: int, normal_radius: float
) -> np.ndarray:
    """Open3D FPFH (N,33) float32, L2-normalised, of every point of ``cloud`` (N,3).

    Normals point towards the sensor (the origin of the scan frame). Open3D leaves their sign to
    its eigen solver, which does not turn with the cloud: on a KITTI scan and its yawed copy 38 %
    of the FPFH descriptors differed by more than 0.1, none once oriented.
    """
    points = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
    points.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(normal_radius, 30))
    points.orient_normals_towards_camera_location(np.zeros(3))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        points, o3d.geometry.KDTreeSearchParamHybrid(radius, max_nn)
    )
    descriptor = np.asarray(feature.data).T
    norm = np.linalg.norm(descriptor, axis=1, keepdims=True)
    return (descriptor / np.maximum(norm, 1e-12)).astype(np.float32)


def evaluate(config: EvaluationConfig, progress: bool = True) -> dict:
    """Evaluate the kitti00-layout folder ``config.data``: ``load_pairs``, ``evaluate_pairs``."""
    if not config.data:
        raise ConfigError('EvaluationConfig.data: empty; evaluate() needs the pairs folder')
    config.validate()
    pairs = load_pairs(config.data, config.pairs_file, config.yaw_seed)[: config.max_pairs]
    return evaluate_pairs(pairs, config, progress=progress)


def evaluate_pairs(
    pairs: Sequence[EvalPair],
    config: EvaluationConfig,
    progress: bool = True,
    done: Iterable[dict] = (),
    on_row: Callable[[dict], None] | None = None,
) -> dict:
    """Run every method x K over ``pairs``; return the results dict (K as a string key).

    One unit of work is (method, pair), all K at once (each scan is preprocessed once per
    method); ``config.workers`` threads run units in parallel, each with its own pipelines.
    ``done`` are rows of an earlier, interrupted run (as given to ``on_row``): their units are
    not run again. ``on_row`` receives every new per-pair row (JSON-serialisable) as it is made.
    Results depend only on the config and the pairs, not on the order units finish in.
    """
    config.validate()
    rows = {(r['method'], r['k'], r['pair']): r for r in done}
    units = [
        (method, n)
        for method in config.methods
        for n in range(len(pairs))
        if any((method, k, n) not in rows for k in config.num_keypoints)
    ]
    total = len(config.methods) * len(pairs)
    bar = tqdm(total=total, initial=total - len(units), disable=not progress, unit='pair',
               desc='evaluate')  # fmt: skip
    worker = _Worker(config)

    def run(unit: tuple[str, int]) -> list[dict]:
        method, n = unit
        return worker.pair_rows(method, n, pairs[n])

    with memoised(), ThreadPoolExecutor(max_workers=config.workers) as pool:
        for new_rows in pool.map(run, units):
            for row in new_rows:
                rows[(row['method'], row['k'], row['pair'])] = row
                if on_row is not None:
                    on_row(row)
            bar.update()
    bar.close()
    return summarize(list(rows.values()), config, len(pairs))


def summarize(rows: Sequence[dict], config: EvaluationConfig, num_pairs: int) -> dict:
    """Turn per-pair rows into the results dict; skipped pairs are counted, not averaged."""
    by_pair = {(r['method'], r['k'], r['pair']): r for r in rows}
    skipped = sorted({r['pair'] for r in rows if r.get('skipped')})
    results: dict = {
        'pairs': num_pairs - len(skipped),
        'pairs_skipped': len(skipped),
        'skipped': {str(n): _skip_reason(rows, n) for n in skipped},
        'product_matching': 'mutual' if config.mutual else 'nearest',
        'detectors': {},
    }
    for method in config.methods:
        per_k = {}
        for k in config.num_keypoints:
            selected = [by_pair[(method, k, n)] for n in range(num_pairs) if n not in skipped]
            per_k[str(k)] = _summarize_method(selected, config.icp)
        results['detectors'][method] = per_k
    return results


def _skip_reason(rows: Sequence[dict], n: int) -> str:
    return next(r['skipped'] for r in rows if r['pair'] == n and r.get('skipped'))


class _Worker:
    """Per-thread pipelines and target-keypoint caches; makes the rows of one (method, pair)."""

    def __init__(self, config: EvaluationConfig) -> None:
        self.config = config
        self.local = threading.local()

    def pipeline(self, method: str) -> Pipeline:
        pipelines = self.local.__dict__.setdefault('pipelines', {})
        if method not in pipelines:
            pipelines[method] = Pipeline(
                replace(self.config.pipeline, detector=_detector_of(method))
            )
        return pipelines[method]

    def keypoints(self, method: str, points: np.ndarray) -> tuple[dict, np.ndarray]:
        """Keypoints at every K of one scan (preprocessed once), and the preprocessed cloud."""
        pipeline = self.pipeline(method)
        start = time.perf_counter()
        cloud, input_rows = pipeline.preprocess(points)
        preprocess_ms = (time.perf_counter() - start) * 1e3
        found = {}
        if len(cloud) < MIN_POINTS:
            return found, cloud
        features, fpfh_ms = None, 0.0
        if method.endswith(FPFH_SUFFIX):  # FPFH of the whole cloud once, for every K
            start = time.perf_counter()
            c = self.config
            features = fpfh_features(cloud, c.fpfh_radius, c.fpfh_max_nn, c.normal_radius)
            fpfh_ms = (time.perf_counter() - start) * 1e3
            position = np.full(len(points), -1, dtype=np.int64)
            position[input_rows] = np.arange(len(input_rows))
        for k in self.config.num_keypoints:
            kp = pipeline.run_preprocessed(cloud, input_rows, k, preprocess_ms)
            if features is not None:
                kp.descriptor = features[position[kp.index]]
                kp.timings_ms['describe'] = fpfh_ms
            found[k] = kp
        return found, cloud

    def target(self, method: str, pair: EvalPair) -> tuple[dict, np.ndarray]:
        cache = self.local.__dict__.setdefault('targets', {})
        key = (method, pair.i, id(pair.target))
        if key not in cache:
            if len(cache) >= TARGET_CACHE:
                cache.clear()
            cache[key] = self.keypoints(method, pair.target)
        return cache[key]

    def pair_rows(self, method: str, n: int, pair: EvalPair) -> list[dict]:
        """One row per K: the pair's metrics, or a skip reason when a cloud is too small."""
        base = {'method': method, 'pair': n, 'i': pair.i, 'j': pair.j,
                'yaw_deg': math.degrees(pair.yaw_rad)}  # fmt: skip
        targets, target_cloud = self.target(method, pair)
        sources, source_cloud = self.keypoints(method, pair.source)
        for name, cloud in (('target', target_cloud), ('source', source_cloud)):
            if len(cloud) < MIN_POINTS:
                reason = f'{name} scan has {len(cloud)} points after preprocessing'
                return [base | {'k': k, 'skipped': reason} for k in self.config.num_keypoints]
        return [
            base
            | {'k': k}
            | self.metrics(targets[k], sources[k], source_cloud, target_cloud, pair)
            for k in self.config.num_keypoints
        ]

    def metrics(
        self,
        target: Keypoints,
        source: Keypoints,
        source_cloud: np.ndarray,
        target_cloud: np.ndarray,
        pair: EvalPair,
    ) -> dict:
        config, transform = self.config, pair.T_target_source
        errors = matching_errors(
            target.xyz, target.descriptor, source.xyz, source.descriptor, source_cloud, transform
        )
        solve = partial(register, source.xyz, source.descriptor, target.xyz, target.descriptor,
                        config.ransac)  # fmt: skip
        reg = solve(mutual=False)  # the protocol's row
        pose = pose_errors(reg.transform, transform)
        product = solve(mutual=True) if config.mutual else reg  # what skd_registration does
        product_pose = pose_errors(product.transform, transform)
        accepted, _ = accept(
            product, source.xyz, target.xyz, config.acceptance, source_cloud, target_cloud
        )
        row = {
            'keypoints': [len(target), len(source)],
            'matching_score_1m': matching_score(errors),
            'anchors_in_overlap': int(errors.size),
            'repeatability_0.5m': repeatability(target.xyz, source.xyz, transform),
            'rte_m': float(pose.rte_m),
            'rre_deg': float(pose.rre_deg),
            'rre_euler_deg': float(pose.rre_euler_deg),
            'iterations': int(reg.iterations),
            'inlier_ratio': float(reg.inlier_ratio),
            'product_rte_m': float(product_pose.rte_m),
            'product_rre_deg': float(product_pose.rre_deg),
            'accepted': accepted,
            'time_ms': {
                'preprocess': source.timings_ms['preprocess'],
                'detect': source.timings_ms['detect'],
                'describe': source.timings_ms['describe'],
                'ransac': reg.time_ms,
            },
            'matching_errors': errors.tolist(),
        }
        if config.icp:
            icp = refine_icp(source_cloud, target_cloud, reg.transform, max_distance=1.0)
            refined = pose_errors(icp.transform, transform)
            row['time_ms']['icp'] = icp.time_ms
            row |= {
                'icp_rte_m': float(refined.rte_m),
                'icp_rre_deg': float(refined.rre_deg),
                'icp_rre_euler_deg': float(refined.rre_euler_deg),
            }
        return row


def _summarize_method(rows: Sequence[dict], icp: bool) -> dict:
    """All metrics of one method at one K from its per-pair rows (in pair order)."""
    pooled = np.concatenate([np.zeros(0)] + [np.asarray(r['matching_errors']) for r in rows])
    column = {key: np.array([r[key] for r in rows], dtype=float) for key in NUMERIC_COLUMNS}
    stages = ('detect', 'describe', 'ransac') + (('icp',) if icp else ())
    summary = {
        'matching_score_1m': matching_score(pooled),
        'matching_curve': matching_curve(pooled, MATCHING_THRESHOLDS_M),
        'repeatability_0.5m': _mean0(column['repeatability_0.5m']),
        'registration': registration_table(
            column['rte_m'],
            column['rre_deg'],
            column['iterations'],
            column['inlier_ratio'],
            rre_euler_deg=column['rre_euler_deg'],
        ),
        'accepted': _product_table(rows),
        'time_ms': {s: _mean0([r['time_ms'][s] for r in rows]) for s in stages},
        'preprocess_ms': _mean0([r['time_ms']['preprocess'] for r in rows]),
        'per_pair': [{k: v for k, v in r.items() if k != 'matching_errors'} for r in rows],
    }
    if icp:
        icp_column = {key: np.array([r[key] for r in rows], dtype=float) for key in ICP_COLUMNS}
        summary['registration_icp'] = registration_table(
            icp_column['icp_rte_m'],
            icp_column['icp_rre_deg'],
            column['iterations'],
            column['inlier_ratio'],
            rre_euler_deg=icp_column['icp_rre_euler_deg'],
        )
    return summary


def _product_table(rows: Sequence[dict]) -> dict:
    """Count the product's poses registered, and those its acceptance rule keeps.

    Rows written before the product matched on its own carry the protocol's pose for both.
    """
    rte = np.array([r.get('product_rte_m', r['rte_m']) for r in rows], dtype=float)
    rre = np.array([r.get('product_rre_deg', r['rre_deg']) for r in rows], dtype=float)
    accepted = [r.get('accepted', True) for r in rows]
    registered = int(registration_success(rte, rre).sum())
    return accepted_table(rte, rre, accepted) | {'registered': registered}


def _mean0(values: Sequence[float] | np.ndarray) -> float:
    """Mean, 0.0 of nothing (a method whose every pair was skipped)."""
    return float(np.mean(values)) if len(values) else 0.0


def format_table(results: dict) -> str:
    """Render the headline numbers as a Markdown table."""
    lines = [
        f'{results["pairs"]} pairs. MS = matching score @1 m (pooled), Rep = repeatability '
        '@0.5 m, RRE geodesic (Euler-sum in brackets), means +- std over successes.',
        '',
        '| method | K | MS@1m | Rep | success | RTE m | RRE deg | iters | inliers | '
        'detect ms | describe ms | RANSAC ms |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|',
    ]
    for method, per_k in results['detectors'].items():
        for k, r in per_k.items():
            reg, t = r['registration'], r['time_ms']
            lines.append(
                f'| {method} | {k} | {r["matching_score_1m"]:.3f} | '
                f'{r["repeatability_0.5m"]:.3f} | {reg["successes"]}/{reg["pairs"]} | '
                f'{_pm(reg["rte_m"], 3)} | {_pm(reg["rre_deg"], 2)} '
                f'({_pm(reg["rre_euler_deg"], 2)}) | {number(reg["iterations_mean"], 0)} | '
                f'{number(reg["inlier_ratio_mean"], 3)} | {t["detect"]:.0f} | '
                f'{t["describe"]:.0f} | {t["ransac"]:.0f} |'
            )
    return '\n'.join(lines)


def add_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the pipeline options every evaluation command line shares (see ``pipeline_from``)."""
    parser.add_argument('--device', default='cpu', help="'cpu' or 'cuda'")
    parser.add_argument(
        '--weights',
        default=None,
        help="3DFeat-Net weights the detectors score with, and the descriptors' unless "
        '--descriptor-weights (default: shipped)',
    )
    parser.add_argument(
        '--descriptor-weights',
        default=None,
        help="3DFeat-Net weights of the output descriptors (default: the detectors')",
    )
    parser.add_argument('--skd-weights', default=None, help='SKD weights (default: shipped)')
    parser.add_argument(
        '--skd-fast-weights', default=None, help='skd_fast student weights (default: shipped)'
    )
    parser.add_argument(
        '--num-candidates',
        type=int,
        default=PipelineConfig.num_candidates,
        help='points scored per scan by the featnet/saliency/skd detectors',
    )
    parser.add_argument(
        '--describe-samples',
        type=int,
        default=PipelineConfig.describe_samples,
        help='points per ball of each descriptor (the 3DFeat-Net was trained with 64)',
    )
    parser.add_argument(
        '--describe-radii',
        type=float,
        nargs='+',
        default=list(PipelineConfig.describe_radii),
        metavar='M',
        help='ball radii of the descriptor, metres: one 32-D part per radius, concatenated '
        '(the 3DFeat-Net was trained at 2)',
    )
    parser.add_argument(
        '--nms-cell',
        type=float,
        default=PipelineConfig.nms_cell,
        help='skd_fast: at most one keypoint per grid cell of this size, metres (0: off)',
    )
    parser.add_argument(
        '--min-vertical-share',
        type=float,
        default=PipelineConfig.min_vertical_share,
        help='skd_fast: points whose 1 m neighbourhood spreads less than this share '
        'vertically come last (0: off)',
    )
    parser.add_argument(
        '--precision',
        default=PipelineConfig.precision,
        choices=PRECISIONS,
        help='3DFeat-Net inference precision (auto: bf16 where the hardware has it)',
    )


def pipeline_from(args: argparse.Namespace, **fields: Any) -> PipelineConfig:
    """Build the ``PipelineConfig`` of ``add_pipeline_arguments``' options, plus ``fields``."""
    return PipelineConfig(
        device=args.device,
        featnet_weights=args.weights,
        descriptor_weights=args.descriptor_weights,
        skd_weights=args.skd_weights,
        skd_fast_weights=args.skd_fast_weights,
        num_candidates=args.num_candidates,
        describe_samples=args.describe_samples,
        describe_radii=tuple(args.describe_radii),
        nms_cell=args.nms_cell,
        min_vertical_share=args.min_vertical_share,
        precision=args.precision,
        **fields,
    )


def main(argv: list[str] | None = None) -> int:
    """Command line: parse, evaluate, print the table, optionally write JSON."""
    parser = argparse.ArgumentParser(
        prog='python -m skd_ros.evaluation',
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument('--data', required=True, help='folder with NNNNNN.bin and pairs file')
    parser.add_argument('--pairs-file', default='pairs_refined.txt')
    parser.add_argument(
        '--detectors',
        default='skd,featnet,random',
        help='comma list of detector names, each optionally +fpfh',
    )
    parser.add_argument('--num-keypoints', default='512', help='comma list of K')
    parser.add_argument('--yaw-seed', type=int, default=0)
    parser.add_argument('--max-pairs', type=int, default=None)
    add_pipeline_arguments(parser)
    parser.add_argument('--seed', type=int, default=0, help='pipeline and RANSAC seed')
    parser.add_argument('--icp', action='store_true', help='also report ICP-refined poses')
    parser.add_argument('--output', default=None, help='write the results JSON here')
    parser.add_argument('--no-progress', action='store_true')
    args = parser.parse_args(argv)
    config = EvaluationConfig(
        data=args.data,
        methods=tuple(m.strip() for m in args.detectors.split(',') if m.strip()),
        num_keypoints=tuple(int(k) for k in args.num_keypoints.split(',')),
        pairs_file=args.pairs_file,
        yaw_seed=args.yaw_seed,
        max_pairs=args.max_pairs,
        pipeline=pipeline_from(args, seed=args.seed),
        ransac=RansacConfig(seed=args.seed),
        icp=args.icp,
    )
    results = evaluate(config, progress=not args.no_progress)
    print(format_table(results))
    if args.output:
        output = Path(args.output)
        output.parent.mkdir(parents=True, exist_ok=True)
        payload = {'config': _jsonable(asdict(config)), **results}
        output.write_text(json.dumps(payload, indent=1) + '\n')
        print(f'wrote {output}')
    return 0


def _detector_of(method: str) -> str:
    return method[: -len(FPFH_SUFFIX)] if method.endswith(FPFH_SUFFIX) else method


def _pm(stats: dict, digits: int) -> str:
    if stats['mean'] is None:
        return '-'
    std = '-' if stats['std'] is None else f'{stats["std"]:.{digits}f}'
    return f'{stats["mean"]:.{digits}f} +- {std}'


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


if __name__ == '__main__':
    raise SystemExit(main())
