"""Offline evaluation per the protocol: detectors x K over ground-truth pairs -> all metrics.

``evaluate(config)`` is the one entry point (the replay CLI and the nodes call it too). For each
pair ``i j T_i_j`` the target is scan i and the source is scan j rotated by a random yaw (fixed
seed, ground truth updated), so the descriptors must be rotation invariant about z. Each method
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
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from skd_ros.datasets import read_pairs
from skd_ros.datasets.kitti import read_bin
from skd_ros.metrics import (
    MATCHING_THRESHOLDS_M,
    matching_curve,
    matching_errors,
    matching_score,
    registration_table,
    repeatability,
)
from skd_ros.pipeline import ConfigError, Keypoints, Pipeline, PipelineConfig
from skd_ros.registration import RansacConfig, pose_errors, refine_icp, register

FPFH_SUFFIX = '+fpfh'


@dataclass(frozen=True)
class EvaluationConfig:
    """What to evaluate and how; defaults follow the protocol (METHOD.md)."""

    data: str
    methods: tuple[str, ...] = ('featnet', 'random')
    num_keypoints: tuple[int, ...] = (512,)
    pairs_file: str = 'pairs_refined.txt'
    yaw_seed: int = 0
    max_pairs: int | None = None
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    fpfh_radius: float = 2.0
    fpfh_max_nn: int = 100
    normal_radius: float = 1.0
    icp: bool = False  # also refine each RANSAC pose with point-to-plane ICP (1 m) and report it

    def validate(self) -> EvaluationConfig:
        """Raise ``ConfigError`` naming the field and the problem."""
        pairs = Path(self.data) / self.pairs_file
        if not pairs.is_file():
            raise ConfigError(f'EvaluationConfig.data={self.data!r}: no {self.pairs_file} there')
        if not self.methods:
            raise ConfigError('EvaluationConfig.methods: empty; give at least one detector')
        for method in self.methods:
            replace(self.pipeline, detector=_detector_of(method)).validate()
        if not self.num_keypoints or min(self.num_keypoints) < 1:
            raise ConfigError(f'EvaluationConfig.num_keypoints={self.num_keypoints}: need >= 1')
        if self.max_pairs is not None and self.max_pairs < 1:
            raise ConfigError(f'EvaluationConfig.max_pairs={self.max_pairs}: must be >= 1')
        self.ransac.validate()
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
        rotation = yaw_matrix(float(yaw))
        source = (scans[pair.j] @ rotation[:3, :3].T.astype(np.float32)).astype(np.float32)
        transform = pair.T_i_j @ rotation.T
        out.append(EvalPair(pair.i, pair.j, float(yaw), scans[pair.i], source, transform))
    return out


def fpfh_at(
    cloud: np.ndarray, index: np.ndarray, radius: float, max_nn: int, normal_radius: float
) -> np.ndarray:
    """Open3D FPFH (33-D, L2-normalised) of ``cloud`` points ``index``, computed on the cloud."""
    points = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
    points.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(normal_radius, 30))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        points, o3d.geometry.KDTreeSearchParamHybrid(radius, max_nn)
    )
    descriptor = np.asarray(feature.data).T[index]
    norm = np.linalg.norm(descriptor, axis=1, keepdims=True)
    return (descriptor / np.maximum(norm, 1e-12)).astype(np.float32)


def evaluate(config: EvaluationConfig, progress: bool = True) -> dict:
    """Run every method x K over the pairs; return the results dict (K as a string key)."""
    config.validate()
    pairs = load_pairs(config.data, config.pairs_file, config.yaw_seed)[: config.max_pairs]
    results: dict = {'pairs': len(pairs), 'detectors': {}}
    total = len(config.methods) * len(config.num_keypoints) * len(pairs)
    bar = tqdm(total=total, disable=not progress, unit='pair', desc='evaluate')
    for method in config.methods:
        pipeline = Pipeline(replace(config.pipeline, detector=_detector_of(method)))
        per_k = {}
        for k in config.num_keypoints:
            bar.set_postfix_str(f'{method} K={k}')
            per_k[str(k)] = _evaluate_method(config, pipeline, method, k, pairs, bar)
        results['detectors'][method] = per_k
    bar.close()
    return results


def _evaluate_method(
    config: EvaluationConfig,
    pipeline: Pipeline,
    method: str,
    k: int,
    pairs: list[EvalPair],
    bar: tqdm,
) -> dict:
    """All metrics of one method at one K."""
    target_cache: dict[int, tuple[Keypoints, np.ndarray]] = {}
    stage_ms: dict[str, list[float]] = {'detect': [], 'describe': [], 'ransac': []}
    if config.icp:
        stage_ms['icp'] = []
    errors, rows = [], []

    def keypoints(points: np.ndarray) -> tuple[Keypoints, np.ndarray]:
        start = time.perf_counter()
        cloud, input_rows = pipeline.preprocess(points)
        preprocess_ms = (time.perf_counter() - start) * 1e3
        found = pipeline.run_preprocessed(cloud, input_rows, k, preprocess_ms)
        if method.endswith(FPFH_SUFFIX):
            start = time.perf_counter()
            position = np.full(len(points), -1, dtype=np.int64)
            position[input_rows] = np.arange(len(input_rows))
            found.descriptor = fpfh_at(
                cloud,
                position[found.index],
                config.fpfh_radius,
                config.fpfh_max_nn,
                config.normal_radius,
            )
            found.timings_ms['describe'] = (time.perf_counter() - start) * 1e3
        stage_ms['detect'].append(found.timings_ms['detect'])
        stage_ms['describe'].append(found.timings_ms['describe'])
        return found, cloud

    for pair in pairs:
        if pair.i not in target_cache:
            target_cache[pair.i] = keypoints(pair.target)
        target, target_cloud = target_cache[pair.i]
        source, source_cloud = keypoints(pair.source)
        transform = pair.T_target_source
        pair_errors = matching_errors(
            target.xyz, target.descriptor, source.xyz, source.descriptor, source_cloud, transform
        )
        errors.append(pair_errors)
        reg = register(source.xyz, source.descriptor, target.xyz, target.descriptor, config.ransac)
        stage_ms['ransac'].append(reg.time_ms)
        pose = pose_errors(reg.transform, transform)
        row = {
            'i': pair.i,
            'j': pair.j,
            'yaw_deg': math.degrees(pair.yaw_rad),
            'keypoints': [len(target), len(source)],
            'matching_score_1m': matching_score(pair_errors),
            'anchors_in_overlap': int(pair_errors.size),
            'repeatability_0.5m': repeatability(target.xyz, source.xyz, transform),
            'rte_m': pose.rte_m,
            'rre_deg': pose.rre_deg,
            'rre_euler_deg': pose.rre_euler_deg,
            'iterations': reg.iterations,
            'inlier_ratio': reg.inlier_ratio,
        }
        if config.icp:
            icp = refine_icp(source_cloud, target_cloud, reg.transform, max_distance=1.0)
            stage_ms['icp'].append(icp.time_ms)
            refined = pose_errors(icp.transform, transform)
            row |= {
                'icp_rte_m': refined.rte_m,
                'icp_rre_deg': refined.rre_deg,
                'icp_rre_euler_deg': refined.rre_euler_deg,
            }
        rows.append(row)
        bar.update()

    pooled = np.concatenate(errors) if errors else np.zeros(0)
    column = {key: np.array([row[key] for row in rows]) for key in rows[0]} if rows else {}
    summary = {
        'matching_score_1m': matching_score(pooled),
        'matching_curve': matching_curve(pooled, MATCHING_THRESHOLDS_M),
        'repeatability_0.5m': float(np.mean(column['repeatability_0.5m'])) if rows else 0.0,
        'registration': registration_table(
            column.get('rte_m', []),
            column.get('rre_deg', []),
            column.get('iterations', []),
            column.get('inlier_ratio', []),
            rre_euler_deg=column.get('rre_euler_deg', []),
        ),
        'time_ms': {stage: float(np.mean(v)) if v else 0.0 for stage, v in stage_ms.items()},
        'per_pair': rows,
    }
    if config.icp and rows:
        summary['registration_icp'] = registration_table(
            column['icp_rte_m'],
            column['icp_rre_deg'],
            column['iterations'],
            column['inlier_ratio'],
            rre_euler_deg=column['icp_rre_euler_deg'],
        )
    return summary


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
                f'({_pm(reg["rre_euler_deg"], 2)}) | {_num(reg["iterations_mean"], 0)} | '
                f'{_num(reg["inlier_ratio_mean"], 3)} | {t["detect"]:.0f} | '
                f'{t["describe"]:.0f} | {t["ransac"]:.0f} |'
            )
    return '\n'.join(lines)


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
        default='featnet,random',
        help='comma list of detector names, each optionally +fpfh',
    )
    parser.add_argument('--num-keypoints', default='512', help='comma list of K')
    parser.add_argument('--yaw-seed', type=int, default=0)
    parser.add_argument('--max-pairs', type=int, default=None)
    parser.add_argument('--device', default='cpu')
    parser.add_argument('--weights', default=None, help='3DFeat-Net weights (default: shipped)')
    parser.add_argument('--num-candidates', type=int, default=PipelineConfig.num_candidates)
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
        pipeline=PipelineConfig(
            device=args.device,
            featnet_weights=args.weights,
            num_candidates=args.num_candidates,
            seed=args.seed,
        ),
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


def _num(value: float | None, digits: int) -> str:
    return '-' if value is None else f'{value:.{digits}f}'


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


if __name__ == '__main__':
    raise SystemExit(main())
