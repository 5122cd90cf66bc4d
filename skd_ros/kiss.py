"""The tools a user would pick instead of skd_ros, run on our data: KISS-Matcher and KISS-ICP.

- KISS-Matcher (PyPI ``kiss-matcher``, global registration: voxel grid, Faster-PFH, graph
  pruning, GNC-TLS) on a whole scan pair: :func:`kiss_matcher_pair` and, over evaluation pairs,
  :func:`evaluate_kiss_matcher` (the replay's ``kiss-matcher`` reference row). It has no keypoint
  detector + descriptor of ours to score, so matching score and repeatability are not defined.
- KISS-ICP (PyPI ``kiss-icp``, scan-to-map odometry): :func:`kiss_icp_poses`. Its C++ core
  aborts the whole process on some inputs (with deskewing on and every per-point time equal it
  hits NaN in ``SO3::exp`` and an assertion). So inputs are checked first, and it runs in a
  child process: a crash there is reported as ``KissError`` with its exit signal instead of
  ending ours without a word.
"""

from __future__ import annotations

import multiprocessing
import signal
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skd_ros.evaluation import EvalPair
from skd_ros.metrics import registration_table
from skd_ros.registration import KISS_MATCHER_VOXEL_M, pose_errors, to_matrix

KISS_MATCHER = 'kiss-matcher'


class KissError(RuntimeError):
    """KISS-Matcher or KISS-ICP refused the input or died; the message says which and why."""


@dataclass(frozen=True)
class PairResult:
    """One KISS-Matcher registration: source -> target transform, wall and CPU time (ms)."""

    transform: np.ndarray
    valid: bool
    wall_ms: float
    cpu_ms: float
    stages_ms: dict[str, float]
    inliers: int = 0  # its final correspondences


def kiss_matcher_pair(
    target: np.ndarray, source: np.ndarray, voxel_size: float = KISS_MATCHER_VOXEL_M
) -> PairResult:
    """Register raw scan ``source`` onto ``target`` (both (N, 3)) with KISS-Matcher's estimate.

    ``stages_ms`` are KISS-Matcher's own timers (voxel grid, Faster-PFH, matching, pruning +
    solving), for a per-stage split of the measured wall time.
    """
    from kiss_matcher import KISSMatcher, KISSMatcherConfig

    source = _finite_xyz(source, 'source')
    target = _finite_xyz(target, 'target')
    wall, cpu = time.perf_counter(), time.process_time()
    matcher = KISSMatcher(KISSMatcherConfig(voxel_size))
    solution = matcher.estimate(source, target)
    wall_ms = (time.perf_counter() - wall) * 1e3
    cpu_ms = (time.process_time() - cpu) * 1e3
    stages = {
        'preprocess': matcher.get_processing_time(),
        'describe': matcher.get_extraction_time(),
        'match': matcher.get_matching_time(),
        'ransac': matcher.get_rejection_time() + matcher.get_solver_time(),
    }
    transform = to_matrix(np.asarray(solution.rotation), np.asarray(solution.translation))
    return PairResult(
        transform,
        bool(solution.valid),
        wall_ms,
        cpu_ms,
        {name: seconds * 1e3 for name, seconds in stages.items()},
        int(matcher.get_num_final_inliers()),
    )


def evaluate_kiss_matcher(
    pairs: Sequence[EvalPair], voxel_size: float = KISS_MATCHER_VOXEL_M
) -> dict:
    """KISS-Matcher over the evaluation pairs (same scans, same yaw, same success rule).

    Returns the protocol's registration table (iterations and inlier ratio are not defined for
    it: None), the mean wall / CPU time per pair and the per-pair rows.
    """
    rows = []
    for n, pair in enumerate(pairs):
        result = kiss_matcher_pair(pair.target, pair.source, voxel_size)
        errors = pose_errors(result.transform, pair.T_target_source)
        rows.append({
            'pair': n, 'i': pair.i, 'j': pair.j, 'valid': result.valid,
            'rte_m': errors.rte_m, 'rre_deg': errors.rre_deg,
            'rre_euler_deg': errors.rre_euler_deg,
            'wall_ms': result.wall_ms, 'cpu_ms': result.cpu_ms,
        })  # fmt: skip
    column = {key: np.array([r[key] for r in rows], dtype=float)
              for key in ('rte_m', 'rre_deg', 'rre_euler_deg')}  # fmt: skip
    undefined = np.full(len(rows), np.nan)
    table = registration_table(column['rte_m'], column['rre_deg'], undefined, undefined,
                               rre_euler_deg=column['rre_euler_deg'])  # fmt: skip
    table['iterations_mean'] = table['inlier_ratio_mean'] = None
    return {
        'voxel_size': voxel_size,
        'registration': table,
        'time_per_pair_ms': {
            'wall': _mean([r['wall_ms'] for r in rows]),
            'cpu': _mean([r['cpu_ms'] for r in rows]),
        },
        'matching_score_1m': None,  # not defined: no keypoints + descriptors of ours to score
        'repeatability_0.5m': None,
        'per_pair': rows,
    }


# -- KISS-ICP -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class KissIcpConfig:
    """The KISS-ICP settings we pass; the rest are its defaults (``KISSConfig``)."""

    deskew: bool = False  # needs real per-point times; off for KITTI .bin and simulated scans
    max_range: float = 100.0
    min_range: float = 0.0
    voxel_size: float | None = None  # None: KISS-ICP's max_range / 100

    def kiss_config(self) -> object:
        """Return the ``kiss_icp`` config object (its own defaults for everything else)."""
        from kiss_icp.config import KISSConfig

        config = KISSConfig()
        config.data.deskew = self.deskew
        config.data.max_range = self.max_range
        config.data.min_range = self.min_range
        config.mapping.voxel_size = self.voxel_size or self.max_range / 100.0
        return config


@dataclass
class KissIcpRun:
    """KISS-ICP's poses (N, 4, 4: scan -> first scan) and its wall / CPU time per scan (ms)."""

    poses: np.ndarray
    wall_ms: np.ndarray
    cpu_ms: float


def check_kiss_icp_input(
    scans: Sequence[np.ndarray], times: Sequence[np.ndarray] | None, config: KissIcpConfig
) -> None:
    """Raise ``KissError`` for input KISS-ICP would crash on (rather than let it abort us)."""
    if len(scans) < 2:
        raise KissError(f'KISS-ICP: need at least 2 scans, got {len(scans)}')
    for n, scan in enumerate(scans):
        _finite_xyz(scan, f'scan {n}')
    if not config.deskew:
        return
    if times is None or len(times) != len(scans):
        raise KissError('KISS-ICP deskew: needs per-point times for every scan; turn deskew off')
    for n, (scan, stamps) in enumerate(zip(scans, times, strict=True)):
        stamps = np.asarray(stamps, dtype=np.float64)
        if stamps.shape != (len(scan),) or not np.isfinite(stamps).all():
            raise KissError(f'KISS-ICP deskew: scan {n} needs one finite time per point')
        if not np.ptp(stamps) > 0:
            raise KissError(
                f'KISS-ICP deskew: every point of scan {n} has the same time (it would divide by '
                'the zero time span and abort); give real per-point times or turn deskew off'
            )


def kiss_icp_poses(
    scans: Sequence[np.ndarray],
    times: Sequence[np.ndarray] | None = None,
    config: KissIcpConfig | None = None,
) -> KissIcpRun:
    """Run KISS-ICP over ``scans`` (sensor frame, in order) in a child process; see the module."""
    config = config or KissIcpConfig()
    check_kiss_icp_input(scans, times, config)
    result = run_isolated(_kiss_icp, scans, times, config, what='KISS-ICP')
    return KissIcpRun(result['poses'], result['wall_ms'], float(result['cpu_ms']))


def run_isolated(fn: Callable[..., dict], *args: Any, what: str) -> dict[str, np.ndarray]:
    """Run ``fn(*args)`` (returning a dict of arrays) in a forked child process.

    A C++ abort or segfault there ends only the child: it is raised here as ``KissError``
    naming ``what`` and the signal. Forked, so the arguments are not copied; the result comes
    back through a temporary ``.npz`` file.
    """
    with tempfile.TemporaryDirectory(prefix='skd_isolated_') as folder:
        out = Path(folder) / 'result.npz'
        child = multiprocessing.get_context('fork').Process(
            target=_child, args=(fn, args, out), name=what
        )
        child.start()
        child.join()
        if child.exitcode != 0 or not out.is_file():
            raise KissError(f'{what} died ({_exit_reason(child.exitcode)}); its own message, '
                            'if any, is above on stderr')  # fmt: skip
        with np.load(out) as result:
            return dict(result)


def _child(fn: Callable[..., dict], args: tuple, out: Path) -> None:
    np.savez(out, **fn(*args))


def _kiss_icp(
    scans: Sequence[np.ndarray], times: Sequence[np.ndarray] | None, config: KissIcpConfig
) -> dict:
    from kiss_icp.kiss_icp import KissICP

    odometry = KissICP(config.kiss_config())
    poses, wall_ms = [], []
    cpu = time.process_time()
    for n, scan in enumerate(scans):
        stamps = np.zeros(len(scan)) if times is None else np.asarray(times[n], np.float64)
        start = time.perf_counter()
        odometry.register_frame(np.asarray(scan, dtype=np.float64), stamps)
        wall_ms.append((time.perf_counter() - start) * 1e3)
        poses.append(odometry.last_pose.copy())
    cpu_ms = (time.process_time() - cpu) * 1e3 / len(scans)
    return {'poses': np.array(poses), 'wall_ms': np.array(wall_ms), 'cpu_ms': np.array(cpu_ms)}


def _exit_reason(code: int | None) -> str:
    if code is not None and code < 0:
        return f'killed by {signal.Signals(-code).name}'
    return f'exit code {code}'


def _finite_xyz(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3 or len(points) < 100:
        raise KissError(f'{name}: expected (N >= 100, 3) points, got shape {points.shape}')
    points = points[:, :3]
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points)).any(axis=1).sum())
        raise KissError(f'{name}: {bad} non-finite points')
    return np.ascontiguousarray(points)


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None
