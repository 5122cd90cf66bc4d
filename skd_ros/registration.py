"""Descriptor matching, RANSAC (per the evaluation protocol), ICP refinement and pose errors.

Two solvers turn descriptor matches into a transform (``register(..., solver=...)``):
``'ransac'``, the protocol's (below), and ``'kiss_matcher'``, KISS-Matcher's graph pruning and
GNC-TLS solver (``kiss_matcher.KISSMatcher.prune_and_solve``, PyPI ``kiss-matcher``) on the same
matches, with KISS-Matcher's default 0.3 m noise scale (not tuned here).

Matching (``match_descriptors``): each target keypoint's nearest source descriptor, as the
protocol does; the product (``PRODUCT_MUTUAL``, the default of ``register`` and of
``skd_registration``'s ``mutual``) keeps only the pairs that are each other's nearest
neighbour: on the wide-baseline validation sets they register more pairs with fewer wrong
poses accepted, and close pairs lose none (``docs/benchmarks.md``).

Acceptance (``AcceptanceConfig``, ``accept``): whether a solved pose counts as found, the rule
``skd_registration`` and the product row of ``skd_replay`` apply (the protocol's table counts
every pose and judges it against the ground truth only). A pose needs enough distinct inliers, a
high enough inlier ratio and a keypoint overlap: the share of the source keypoints that land
within 0.5 m of a target keypoint under it, which no descriptor enters. On wide baselines a
wrong pose gathers 10-30 inliers from repeated structure, yet moves few keypoints onto keypoints.
Where the clouds are at hand, a cloud overlap too: the share of the source cloud's 0.5 m voxels
that land within 0.3 m of the target cloud (a turned pose on a symmetric scene can pass the
keypoint test, rarely this one).

Convention: a transform ``T`` (4x4) maps points of the *source* cloud into the *target* frame,
``x_target = R x_source + t``, as in ``pairs_refined.txt`` where ``T_i_j`` maps scan j into scan i.

RANSAC follows the reference scripts (Kovesi's ``ransac.m`` with ``ransacfitRt.m``, used by
3DFeat-Net and USIP): 3-point Kabsch hypotheses, inlier if the residual is strictly below the
threshold, the best model is the last one with the most inliers (``>=``), the adaptive trial count
``N = log(1 - p) / log(1 - w^3)`` is recomputed from the best inlier fraction ``w`` after every
trial, clamped to ``[min_iterations, max_iterations]``, and a final least-squares fit on the best
model's inliers. Hypotheses are drawn up front and evaluated in batches (a compiled kernel,
``skd_ros.nn.kernels.ransac_hypotheses``), so the result does not depend on the batch size;
``iterations`` is exactly the trial at which the sequential loop stops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from skd_ros.nn import kernels

SAMPLE_SIZE = 3
SOLVERS = ('ransac', 'kiss_matcher')
PRODUCT_MUTUAL = True  # the product's matching; the protocol's evaluation matches every anchor
KEYPOINT_OVERLAP_RADIUS_M = 0.5
CLOUD_OVERLAP_VOXEL_M = 0.5
CLOUD_OVERLAP_RADIUS_M = 0.3
KISS_MATCHER_VOXEL_M = 0.3  # KISSMatcherConfig's default: its noise bounds scale with it


@dataclass(frozen=True)
class RansacConfig:
    """RANSAC knobs; defaults are the protocol's numbers."""

    inlier_threshold: float = 1.0
    confidence: float = 0.99
    min_iterations: int = 10
    max_iterations: int = 10_000
    batch_size: int = 500
    seed: int = 0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field out of range."""
        if not self.inlier_threshold > 0:
            raise ValueError(f'RansacConfig.inlier_threshold={self.inlier_threshold}: must be > 0')
        if not 0 < self.confidence < 1:
            raise ValueError(f'RansacConfig.confidence={self.confidence}: must be in (0, 1)')
        if not 1 <= self.min_iterations <= self.max_iterations:
            raise ValueError(
                f'RansacConfig.min_iterations={self.min_iterations}, max_iterations='
                f'{self.max_iterations}: need 1 <= min_iterations <= max_iterations'
            )
        if self.batch_size < 1:
            raise ValueError(f'RansacConfig.batch_size={self.batch_size}: must be >= 1')


@dataclass(frozen=True)
class AcceptanceConfig:
    """When a solved pose counts as found (module docstring); the product's defaults."""

    # chosen on validation (the six wide sets at 3 seeds, mutual matches; docs/benchmarks.md):
    # 14 / 0.2 accept 167 poses, none turned; 10 / 0.15 accepted 210, 11 of them turned
    min_inliers: int = 14  # distinct source points among the inliers
    min_inlier_ratio: float = 0.02
    min_keypoint_overlap: float = 0.2  # share of source keypoints within 0.5 m of a target one
    min_cloud_overlap: float = 0.1  # share of source cloud voxels within 0.3 m (clouds given)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field out of range."""
        if not self.min_inliers >= SAMPLE_SIZE:
            raise ValueError(f'min_inliers={self.min_inliers}: must be >= {SAMPLE_SIZE} (a rigid '
                             'transform needs 3)')  # fmt: skip
        for name in ('min_inlier_ratio', 'min_keypoint_overlap', 'min_cloud_overlap'):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f'{name}={getattr(self, name)}: must be in [0, 1]')


@dataclass
class RegistrationResult:
    """Outcome of RANSAC on putative correspondences.

    ``inliers`` is the inlier mask of the best hypothesis (as the reference reports it);
    ``transform`` is the least-squares refit on those inliers. ``success`` means a model with at
    least three inliers was found, not that the pose is right (see ``pose_errors``).
    ``distinct_inliers`` (set by ``register``): the source points among the inliers, each
    counted once; several target keypoints matched to one source point support a pose no more
    than one does (the odometry's failure policy reads this count).
    """

    transform: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    inlier_ratio: float
    iterations: int
    time_ms: float
    success: bool
    distinct_inliers: int | None = None


@dataclass
class IcpResult:
    """Outcome of ICP refinement (Open3D)."""

    transform: np.ndarray
    fitness: float
    inlier_rmse: float
    time_ms: float


@dataclass(frozen=True)
class PoseErrors:
    """Errors of an estimated transform against the ground truth.

    ``rte_m``: ``||t_est - t_gt||``. ``rre_deg``: geodesic angle of ``R_gt^T R_est``.
    ``rre_euler_deg``: the reference scripts' measure, the sum of the absolute ZYX Euler angles
    of ``R_gt^T R_est`` (MATLAB ``rotm2eul``), in degrees.
    """

    rte_m: float
    rre_deg: float
    rre_euler_deg: float


def nearest_neighbors(
    queries: np.ndarray, points: np.ndarray, chunk: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """Exact Euclidean nearest neighbour of each query row among ``points`` rows (any dimension).

    Returns ``(distance (Q,), index (Q,) int64)``; empty ``points`` gives ``inf`` and ``-1``.
    Brute force in float64 chunks of queries, so memory stays at ``chunk x P``.
    """
    queries = np.asarray(queries, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    num_queries = queries.shape[0]
    if points.shape[0] == 0 or num_queries == 0:
        return np.full(num_queries, np.inf), np.full(num_queries, -1, dtype=np.int64)
    point_sq = np.einsum('ij,ij->i', points, points)
    dist = np.empty(num_queries)
    index = np.empty(num_queries, dtype=np.int64)
    for start in range(0, num_queries, chunk):
        q = queries[start : start + chunk]
        d2 = np.einsum('ij,ij->i', q, q)[:, None] + point_sq[None, :] - 2.0 * q @ points.T
        best = np.argmin(d2, axis=1)
        index[start : start + chunk] = best
        # Recompute the winning distance exactly (the expansion loses precision at large norms).
        dist[start : start + chunk] = np.linalg.norm(q - points[best], axis=1)
    return dist, index


def match_descriptors(
    query: np.ndarray, reference: np.ndarray, mutual: bool = False
) -> np.ndarray:
    """Nearest-neighbour descriptor matches ``(M, 2)`` int64: ``[query index, reference index]``.

    Every query row gets its nearest reference row; with ``mutual`` only pairs that are each
    other's nearest neighbour are kept.
    """
    _, forward = nearest_neighbors(query, reference)
    matches = np.stack([np.arange(len(forward), dtype=np.int64), forward], axis=1)
    matches = matches[forward >= 0]
    if mutual and len(matches):
        _, backward = nearest_neighbors(reference, query)
        matches = matches[backward[matches[:, 1]] == matches[:, 0]]
    return matches


def kabsch(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform with ``target ~ R source + t`` (batched over leading dims).

    ``source``, ``target``: ``(..., n, 3)``; ``weights``: ``(..., n)`` or None (0/1 masks work).
    Returns ``R (..., 3, 3)`` (a proper rotation, det +1) and ``t (..., 3)``.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if weights is None:
        weights = np.ones(source.shape[:-1])
    w = np.asarray(weights, dtype=np.float64)[..., None]
    w_sum = np.maximum(w.sum(axis=-2, keepdims=True), 1e-12)
    source_mean = (w * source).sum(axis=-2, keepdims=True) / w_sum
    target_mean = (w * target).sum(axis=-2, keepdims=True) / w_sum
    cov = np.swapaxes(w * (source - source_mean), -1, -2) @ (target - target_mean)
    u, _, vt = np.linalg.svd(cov)
    det = np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2))
    fix = np.ones(u.shape[:-2] + (3,))
    fix[..., 2] = np.sign(det) + (det == 0)
    rotation = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
    translation = target_mean[..., 0, :] - np.einsum(
        '...ij,...j->...i', rotation, source_mean[..., 0, :]
    )
    return rotation, translation


def ransac_trials_needed(
    inlier_fraction: np.ndarray | float,
    confidence: float = 0.99,
    min_iterations: int = 10,
    max_iterations: int = 10_000,
) -> np.ndarray:
    """Adaptive trial count ``log(1 - p) / log(1 - w^3)`` clamped to the bounds (float result).

    The probability term is clamped to ``[eps, 1 - eps]`` as in the reference, so ``w = 0`` gives
    the cap and ``w = 1`` gives the floor.
    """
    eps = np.finfo(np.float64).eps
    w = np.asarray(inlier_fraction, dtype=np.float64)
    p_no_outliers = np.clip(1.0 - w**SAMPLE_SIZE, eps, 1.0 - eps)
    trials = np.log(1.0 - confidence) / np.log(p_no_outliers)
    return np.clip(trials, min_iterations, max_iterations)


def to_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Pack ``R (3,3)`` and ``t (3,)`` into a 4x4 homogeneous matrix."""
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = translation
    return transform


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to ``(N, 3)`` points."""
    points = np.asarray(points, dtype=np.float64)
    return points @ transform[:3, :3].T + transform[:3, 3]


def _sample_triples(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """Draw ``count`` uniform triples of distinct indices in ``[0, n)``: ``(count, 3)``."""
    a = rng.integers(0, n, count)
    b = rng.integers(0, n - 1, count)
    b += b >= a
    c = rng.integers(0, n - 2, count)
    low, high = np.minimum(a, b), np.maximum(a, b)
    c += c >= low
    c += c >= high
    return np.stack([a, b, c], axis=1)


def _hypotheses(
    source: np.ndarray, target: np.ndarray, triples: np.ndarray, threshold_sq: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inlier counts (T,), rotations (T,3,3), translations (T,3) of 3-point hypotheses (T,3).

    The compiled kernel where numba is installed, else the same in numpy (batched Kabsch).
    """
    if kernels.AVAILABLE:
        return kernels.ransac_hypotheses(source, target, triples, threshold_sq)
    rotation, translation = kabsch(source[triples], target[triples])
    moved = source @ np.swapaxes(rotation, 1, 2) + translation[:, None]
    counts = (np.square(moved - target).sum(axis=2) < threshold_sq).sum(axis=1)
    return counts, rotation, translation


def ransac(
    source: np.ndarray, target: np.ndarray, config: RansacConfig | None = None
) -> RegistrationResult:
    """Robust rigid transform from putative correspondences ``source[m] <-> target[m]``."""
    config = config or RansacConfig()
    config.validate()
    start = time.perf_counter()
    source = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    target = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    n = len(source)
    if n < SAMPLE_SIZE:
        return RegistrationResult(
            np.eye(4), np.zeros(n, bool), 0, 0.0, 0, _ms_since(start), success=False
        )
    if n == SAMPLE_SIZE:
        rotation, translation = kabsch(source, target)
        return RegistrationResult(
            to_matrix(rotation, translation), np.ones(n, bool), n, 1.0, 0, _ms_since(start), True
        )

    rng = np.random.default_rng(config.seed)
    triples = _sample_triples(rng, n, config.max_iterations)
    threshold_sq = config.inlier_threshold**2
    best_count, best_rt, stop = -1, None, config.max_iterations
    for first in range(0, config.max_iterations, config.batch_size):
        idx = triples[first : first + config.batch_size]
        counts, rotation, translation = _hypotheses(source, target, idx, threshold_sq)
        # Sequential emulation: running best -> trial count needed after each trial.
        running_best = np.maximum.accumulate(np.maximum(counts, best_count))
        needed = ransac_trials_needed(
            running_best / n, config.confidence, config.min_iterations, config.max_iterations
        )
        trial_number = first + 1 + np.arange(len(idx))
        done = np.flatnonzero(needed <= trial_number)
        last = done[0] if len(done) else len(idx) - 1
        window = counts[: last + 1]
        if window.max() >= best_count:
            winner = last - int(np.argmax(window[::-1]))  # latest trial among ties (>=)
            best_count = int(window[winner])
            best_rt = (rotation[winner], translation[winner])
        if len(done):
            stop = int(trial_number[last])
            break

    rotation, translation = best_rt
    residual_sq = np.square(source @ rotation.T + translation - target).sum(axis=1)
    inliers = residual_sq < threshold_sq
    num_inliers = int(inliers.sum())
    if num_inliers < SAMPLE_SIZE:
        return RegistrationResult(
            np.eye(4), np.zeros(n, bool), 0, 0.0, stop, _ms_since(start), success=False
        )
    rotation, translation = kabsch(source[inliers], target[inliers])
    return RegistrationResult(
        transform=to_matrix(rotation, translation),
        inliers=inliers,
        num_inliers=num_inliers,
        inlier_ratio=num_inliers / n,
        iterations=stop,
        time_ms=_ms_since(start),
        success=True,
    )


def kiss_matcher_solve(
    source: np.ndarray, target: np.ndarray, inlier_threshold: float = 1.0
) -> RegistrationResult:
    """Rigid transform from putative correspondences by KISS-Matcher's pruning + GNC-TLS solver.

    ``inliers`` are the correspondences within ``inlier_threshold`` of the solution (the same
    rule as RANSAC's, so the failure policy reads both alike); ``iterations`` is 0 (no trials).
    """
    from kiss_matcher import KISSMatcher, KISSMatcherConfig  # a C++ wheel: load it on first use

    start = time.perf_counter()
    source = np.asarray(source, dtype=np.float32).reshape(-1, 3)
    target = np.asarray(target, dtype=np.float32).reshape(-1, 3)
    n = len(source)
    if n < SAMPLE_SIZE:
        return RegistrationResult(
            np.eye(4), np.zeros(n, bool), 0, 0.0, 0, _ms_since(start), success=False
        )
    matcher = KISSMatcher(KISSMatcherConfig(KISS_MATCHER_VOXEL_M))
    solution = matcher.prune_and_solve(list(source[:, :, None]), list(target[:, :, None]))
    transform = to_matrix(np.asarray(solution.rotation), np.asarray(solution.translation))
    residual_sq = np.square(transform_points(source, transform) - target).sum(axis=1)
    inliers = residual_sq < inlier_threshold**2
    num_inliers = int(inliers.sum())
    success = bool(solution.valid) and num_inliers >= SAMPLE_SIZE
    return RegistrationResult(
        transform=transform if success else np.eye(4),
        inliers=inliers if success else np.zeros(n, bool),
        num_inliers=num_inliers if success else 0,
        inlier_ratio=num_inliers / n if success else 0.0,
        iterations=0,
        time_ms=_ms_since(start),
        success=success,
    )


def register(
    source_xyz: np.ndarray,
    source_descriptor: np.ndarray,
    target_xyz: np.ndarray,
    target_descriptor: np.ndarray,
    config: RansacConfig | None = None,
    mutual: bool = PRODUCT_MUTUAL,
    solver: str = 'ransac',
) -> RegistrationResult:
    """Match target keypoints to their nearest source descriptor, then solve source -> target.

    The anchors are the target's keypoints, as in the reference scripts (cloud 1 matched into
    cloud 2); ``result.inliers`` indexes those matches in target order. ``mutual``: only mutual
    nearest neighbours (the product's default; the protocol passes False). ``solver``: one of
    ``SOLVERS`` (module docstring); ``kiss_matcher`` uses only ``config.inlier_threshold``.
    """
    if solver not in SOLVERS:
        raise ValueError(f'register solver={solver!r}: must be one of {SOLVERS}')
    config = config or RansacConfig()
    start = time.perf_counter()
    matches = match_descriptors(target_descriptor, source_descriptor, mutual=mutual)
    source = np.asarray(source_xyz)[matches[:, 1]]
    target = np.asarray(target_xyz)[matches[:, 0]]
    if solver == 'kiss_matcher':
        result = kiss_matcher_solve(source, target, config.inlier_threshold)
    else:
        result = ransac(source, target, config)
    result.distinct_inliers = int(np.unique(matches[result.inliers, 1]).size)
    result.time_ms = _ms_since(start)
    return result


def keypoint_overlap(
    source_xyz: np.ndarray,
    target_xyz: np.ndarray,
    transform: np.ndarray,
    radius: float = KEYPOINT_OVERLAP_RADIUS_M,
) -> float:
    """Share of the source keypoints within ``radius`` of a target keypoint under ``transform``."""
    if len(source_xyz) == 0:
        return 0.0
    distance, _ = nearest_neighbors(transform_points(source_xyz, transform), target_xyz)
    return float(np.mean(distance < radius))


def cloud_overlap(
    source_cloud: np.ndarray,
    target_cloud: np.ndarray,
    transform: np.ndarray,
    voxel: float = CLOUD_OVERLAP_VOXEL_M,
    radius: float = CLOUD_OVERLAP_RADIUS_M,
) -> float:
    """Share of the source cloud's ``voxel`` cells within ``radius`` of the target cloud."""
    source = _o3d_cloud(source_cloud).voxel_down_sample(voxel).transform(transform)
    if len(source.points) == 0 or len(target_cloud) == 0:
        return 0.0
    distance = np.asarray(source.compute_point_cloud_distance(_o3d_cloud(target_cloud)))
    return float(np.mean(distance < radius))


def accept(
    result: RegistrationResult,
    source_xyz: np.ndarray,
    target_xyz: np.ndarray,
    config: AcceptanceConfig | None = None,
    source_cloud: np.ndarray | None = None,
    target_cloud: np.ndarray | None = None,
) -> tuple[bool, str]:
    """Judge a ``register`` result by ``config`` (module docstring): (accepted, the reason).

    The cloud overlap is checked only when both clouds are given.
    """
    config = config or AcceptanceConfig()
    distinct = result.distinct_inliers or 0
    if not result.success or distinct < config.min_inliers:
        return False, f'{distinct} distinct inliers < min_inliers {config.min_inliers}'
    if result.inlier_ratio < config.min_inlier_ratio:
        return False, (
            f'inlier ratio {result.inlier_ratio:.3f} < min_inlier_ratio {config.min_inlier_ratio}'
        )
    overlap = keypoint_overlap(source_xyz, target_xyz, result.transform)
    if overlap < config.min_keypoint_overlap:
        return False, (
            f'keypoint overlap {overlap:.3f} < min_keypoint_overlap {config.min_keypoint_overlap}'
        )
    if source_cloud is not None and target_cloud is not None and config.min_cloud_overlap > 0:
        dense = cloud_overlap(source_cloud, target_cloud, result.transform)
        if dense < config.min_cloud_overlap:
            return (
                False,
                f'cloud overlap {dense:.3f} < min_cloud_overlap {config.min_cloud_overlap}',
            )
    return True, 'registered'


def refine_icp(
    source_points: np.ndarray,
    target_points: np.ndarray,
    initial: np.ndarray,
    max_distance: float = 1.0,
    method: str = 'point_to_plane',
    max_iterations: int = 30,
    normal_radius: float = 1.0,
) -> IcpResult:
    """Refine ``initial`` (source -> target) with Open3D ICP on the full clouds.

    ``method`` is ``'point_to_point'`` or ``'point_to_plane'`` (target normals are estimated
    with a hybrid radius/30-neighbour search).
    """
    if method not in ('point_to_point', 'point_to_plane'):
        raise ValueError(f"refine_icp method={method!r}: use 'point_to_point' or 'point_to_plane'")
    start = time.perf_counter()
    source = _o3d_cloud(source_points)
    target = _o3d_cloud(target_points)
    if method == 'point_to_plane':
        target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(normal_radius, 30))
        estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    else:
        estimation = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    result = o3d.pipelines.registration.registration_icp(
        source,
        target,
        max_distance,
        np.asarray(initial, dtype=np.float64),
        estimation,
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=max_iterations),
    )
    return IcpResult(
        np.asarray(result.transformation).copy(),
        float(result.fitness),
        float(result.inlier_rmse),
        _ms_since(start),
    )


def rotation_to_euler_zyx(rotation: np.ndarray) -> np.ndarray:
    """ZYX Euler angles ``[yaw, pitch, roll]`` (rad), ``R = Rz Ry Rx``, like ``rotm2eul``."""
    pitch = np.arcsin(np.clip(-rotation[2, 0], -1.0, 1.0))
    yaw = np.arctan2(rotation[1, 0], rotation[0, 0])
    roll = np.arctan2(rotation[2, 1], rotation[2, 2])
    return np.array([yaw, pitch, roll])


def pose_errors(estimate: np.ndarray, ground_truth: np.ndarray) -> PoseErrors:
    """RTE (m), geodesic RRE (deg) and the reference's Euler-sum RRE (deg) of 4x4 poses."""
    delta = ground_truth[:3, :3].T @ estimate[:3, :3]
    cos_angle = np.clip((np.trace(delta) - 1.0) / 2.0, -1.0, 1.0)
    return PoseErrors(
        rte_m=float(np.linalg.norm(estimate[:3, 3] - ground_truth[:3, 3])),
        rre_deg=float(np.degrees(np.arccos(cos_angle))),
        rre_euler_deg=float(np.degrees(np.abs(rotation_to_euler_zyx(delta)).sum())),
    )


def _o3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)[:, :3])
    return cloud


def _ms_since(start: float) -> float:
    return (time.perf_counter() - start) * 1e3
