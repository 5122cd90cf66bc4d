"""Odometry evaluation: skd_registration's chain and KISS-ICP over one sequence, against truth.

``run(config)`` reads the scans and ground-truth poses, runs KISS-ICP over the raw scans
(``skd_ros.kiss``, in a child process) and, on the same scans, the node's pipeline (keypoints +
descriptors, once per scan) feeding one :class:`~skd_ros.nodes.odometry.OdometryChain` per
solver (the node's logic, without ROS). It writes ``out/<timestamp>/`` (``results.json``,
``summary.md``, ``trajectory.png``, ``config.yaml``; ``out/latest`` links to it) and returns
the results dict. Errors: ``skd_ros.trajectory_errors`` (ATE, RPE, KITTI drift).

Ground truth, one of: the dataset's own poses (a KITTI ``poses.txt``, a bag's pose topic), a
KITTI-format poses file, or a pairs file whose rows ``0 j`` give scan j in scan 0's frame (as
``../shared/data/kitti00/pairs_refined.txt``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from skd_ros.datasets import open_dataset, read_pairs
from skd_ros.datasets.kitti import read_kitti_poses
from skd_ros.kiss import KissIcpConfig, kiss_icp_poses
from skd_ros.mapping.loops import loop_metrics
from skd_ros.mapping.mapper import Mapper, MapperConfig
from skd_ros.nodes.odometry import OdometryChain, OdometryConfig
from skd_ros.pipeline import ConfigError, Pipeline, PipelineConfig
from skd_ros.registration import SOLVERS
from skd_ros.replay_run import machine, new_run_dir
from skd_ros.report import odometry_markdown, plot_trajectories
from skd_ros.trajectory_errors import trajectory_errors

KISS_ICP = 'kiss-icp'


@dataclass(frozen=True)
class OdometryEvalConfig:
    """Input, ground truth, the methods to run and where to write."""

    input: str
    topic: str | None = None
    gt_topic: str | None = None
    poses_file: str | None = None
    pairs_file: str | None = None
    max_scans: int | None = None
    num_keypoints: int = 512
    solvers: tuple[str, ...] = ('ransac', 'kiss_matcher')
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    kiss_icp: KissIcpConfig | None = field(default_factory=KissIcpConfig)  # None: not run
    loop_closure: bool = False  # also each chain with the keypoint map's loops closed
    mapper: MapperConfig = field(default_factory=MapperConfig)
    out: str = 'results_odometry'

    def validate(self) -> OdometryEvalConfig:
        """Raise ``ConfigError`` naming the field and the problem."""
        truth = [x for x in (self.gt_topic, self.poses_file, self.pairs_file) if x is not None]
        if len(truth) > 1:
            raise ConfigError('OdometryEvalConfig: give at most one of gt_topic, poses_file, '
                              'pairs_file')  # fmt: skip
        if self.max_scans is not None and self.max_scans < 2:
            raise ConfigError(f'OdometryEvalConfig.max_scans={self.max_scans}: must be >= 2')
        if self.num_keypoints < 3:
            raise ConfigError(f'OdometryEvalConfig.num_keypoints={self.num_keypoints}: need >= 3')
        bad = [s for s in self.solvers if s not in SOLVERS]
        if bad or not (self.solvers or self.kiss_icp):
            raise ConfigError(f'OdometryEvalConfig.solvers={self.solvers}: each one of {SOLVERS}'
                              ', and at least one method to run')  # fmt: skip
        self.pipeline.validate()
        try:
            self.odometry.validate()
            self.mapper.validate()
        except ValueError as exc:  # OdometryConfigError, the mapper's
            raise ConfigError(str(exc)) from None
        return self


@dataclass
class Scans:
    """Scans (sensor frame), per-point times where the input has them, truth (scan -> scan 0)."""

    scans: list[np.ndarray]
    times: list[np.ndarray] | None
    truth: np.ndarray


def load_scans(config: OdometryEvalConfig) -> Scans:
    """Read the first ``max_scans`` scans and their ground truth (module docstring)."""
    options = {'pose_topic': config.gt_topic} if config.gt_topic else {}
    scans, times = [], []
    with open_dataset(config.input, topic=config.topic, **options) as dataset:
        poses = dataset.poses
        count = min(len(dataset), config.max_scans or len(dataset))
        for n, scan in enumerate(dataset):
            if n == count:
                break
            scans.append(np.asarray(scan.points, dtype=np.float32)[:, :3])
            times.append(scan.fields.get('time'))
    if config.poses_file is not None:
        poses = read_kitti_poses(config.poses_file)
    elif config.pairs_file is not None:
        poses = poses_from_pairs(config.pairs_file, count)
    if poses is None:
        raise ConfigError(f'{config.input}: no ground-truth poses; pass --gt-topic, --poses or '
                          '--pairs')  # fmt: skip
    poses = np.asarray(poses)[:count]
    if len(poses) < count or not np.isfinite(poses).all():
        raise ConfigError(f'{config.input}: ground truth for {len(poses)} of {count} scans, or '
                          'non-finite poses: every scan needs one')  # fmt: skip
    has_times = all(t is not None for t in times)
    return Scans(scans, times if has_times else None, np.linalg.inv(poses[0]) @ poses)


def poses_from_pairs(path: str | Path, count: int) -> np.ndarray:
    """Poses of scans 0..count-1 in scan 0's frame from a pairs file's ``0 j`` rows."""
    poses = {0: np.eye(4)} | {p.j: p.T_i_j for p in read_pairs(path) if p.i == 0}
    missing = [j for j in range(count) if j not in poses]
    if missing:
        raise ConfigError(f'{path}: no row "0 {missing[0]}" (scan {missing[0]} relative to 0)')
    return np.array([poses[j] for j in range(count)])


def run(config: OdometryEvalConfig, progress: bool = True) -> tuple[dict, Path]:
    """Evaluate (module docstring); return the results and the run folder."""
    config.validate()
    started = time.perf_counter(), time.process_time()
    sequence = load_scans(config)
    methods: dict[str, dict] = {}
    if config.kiss_icp is not None:  # first: its child process forks before torch starts threads
        methods[KISS_ICP] = _kiss_icp(sequence, config.kiss_icp)
    if config.solvers:
        methods |= _skd_chains(sequence, config, progress)
    results = {
        'input': config.input,
        'scans': len(sequence.scans),
        'deskew': bool(config.kiss_icp and config.kiss_icp.deskew),
        'methods': methods,
        'run': {
            'elapsed_s': time.perf_counter() - started[0],
            'cpu_s': time.process_time() - started[1],
            **machine(),
        },
    }
    folder = new_run_dir(config.out)
    (folder / 'config.yaml').write_text(yaml.safe_dump(_jsonable(asdict(config)), sort_keys=False))
    (folder / 'results.json').write_text(json.dumps(_jsonable(results), indent=1) + '\n')
    (folder / 'summary.md').write_text(odometry_markdown(results, f'odometry: {config.input}'))
    plot_trajectories(sequence.truth, {r['label']: r['poses'] for r in methods.values()},
                      folder / 'trajectory.png', title=Path(config.input).name)  # fmt: skip
    return results, folder


def _kiss_icp(sequence: Scans, config: KissIcpConfig) -> dict:
    result = kiss_icp_poses(sequence.scans, sequence.times, config)
    return {
        'label': f'KISS-ICP (deskew {"on" if config.deskew else "off"})',
        'poses': result.poses,
        'errors': trajectory_errors(result.poses, sequence.truth),
        'time_per_scan_ms': {'wall': float(np.mean(result.wall_ms)), 'cpu': result.cpu_ms},
        'failed_scans': 0,
    }


def _skd_chains(sequence: Scans, config: OdometryEvalConfig, progress: bool) -> dict:
    """Run the node's pipeline once per scan and one odometry chain per solver on its output."""
    pipeline = Pipeline(config.pipeline)
    chains = {s: OdometryChain(replace(config.odometry, solver=s)) for s in config.solvers}
    poses = {s: [] for s in chains}
    wall_ms = {s: [] for s in chains}
    cpu_ms = {s: [] for s in chains}
    failed = dict.fromkeys(chains, 0)
    maps = {s: _MapRun(Mapper(config.mapper)) for s in chains} if config.loop_closure else {}
    pipeline.run(sequence.scans[0], config.num_keypoints)  # warm-up (weights, allocator): untimed
    for n, points in enumerate(tqdm(sequence.scans, disable=not progress, unit='scan',
                                    desc='skd')):  # fmt: skip
        found, *pipeline_ms = _timed(pipeline.run, points, config.num_keypoints)
        for solver, chain in chains.items():
            step, *step_ms = _timed(chain.step, found.xyz, found.descriptor, points)
            poses[solver].append(step.pose)
            failed[solver] += not step.ok
            wall_ms[solver].append(pipeline_ms[0] + step_ms[0])
            cpu_ms[solver].append(pipeline_ms[1] + step_ms[1])
            if solver in maps:
                maps[solver].add(n, step.pose, found, wall_ms[solver][-1], cpu_ms[solver][-1])
    icp = ' + ICP' if config.odometry.icp_refine else ''
    rows = {
        f'skd_registration ({solver}) + loop closure': maps[solver].row(
            np.array(poses[solver]), sequence.truth, failed[solver],
            f'skd_registration: {config.pipeline.detector}, K={config.num_keypoints}, '
            f'{solver}{icp}, keypoint map with loop closure',
        )
        for solver in maps
    }  # fmt: skip
    return rows | {
        f'skd_registration ({solver})': {
            'label': f'skd_registration: {config.pipeline.detector}, K={config.num_keypoints}, '
            f'{solver}{icp}',
            'poses': np.array(poses[solver]),
            'errors': trajectory_errors(np.array(poses[solver]), sequence.truth),
            'time_per_scan_ms': {
                'wall': float(np.mean(wall_ms[solver])),
                'cpu': float(np.mean(cpu_ms[solver])),
            },
            'failed_scans': failed[solver],
        }
        for solver in chains
    }


class _MapRun:
    """One chain's keypoint map (``skd_ros.mapping.Mapper``) fed as the scans come."""

    def __init__(self, mapper: Mapper) -> None:
        self.mapper = mapper
        self.keyframe_scans: list[int] = []
        self.keyframe_of_scan: list[int] = []
        self.wall_ms: list[float] = []
        self.cpu_ms: list[float] = []

    def add(self, n: int, pose: np.ndarray, found: Any, wall_ms: float, cpu_ms: float) -> None:
        """Add scan ``n`` (its chain's pose, pipeline output, and time so far) to the map."""
        update, *map_ms = _timed(
            self.mapper.add, n, 'sensor', pose, found.xyz, found.score, found.descriptor
        )
        if update.keyframe is not None:
            self.keyframe_scans.append(n)
        self.keyframe_of_scan.append(len(self.mapper.map) - 1)
        self.wall_ms.append(wall_ms + map_ms[0])
        self.cpu_ms.append(cpu_ms + map_ms[1])

    def row(self, odometry: np.ndarray, truth: np.ndarray, failed: int, label: str) -> dict:
        """Return the method's entry: corrected poses, errors, loop precision and recall."""
        poses = self.mapper.corrected(odometry, np.array(self.keyframe_of_scan))
        loops = loop_metrics(self.mapper.loops, truth[self.keyframe_scans],
                             self.mapper.config.loop.min_gap_keyframes)  # fmt: skip
        return {
            'label': label,
            'poses': poses,
            'errors': trajectory_errors(poses, truth),
            'time_per_scan_ms': {
                'wall': float(np.mean(self.wall_ms)),
                'cpu': float(np.mean(self.cpu_ms)),
            },
            'failed_scans': failed,
            'keyframes': len(self.mapper.map),
            'loop_closure': loops,
        }


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    value = fn(*args)
    return value, (time.perf_counter() - wall) * 1e3, (time.process_time() - cpu) * 1e3


def _jsonable(value: object) -> object:
    """Arrays and tuples as lists, for JSON and YAML."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value
