"""The evaluation protocol's metrics: matching score, relative repeatability, registration table.

Pure functions, numpy in and out. Per pair, the *anchor* cloud is the target (scan i of a pair
``i j T_i_j``) and the *other* cloud is the source j, warped into the anchor frame by ``T_i_j``,
as in 3DFeat-Net's ``fig4_step1.m`` and USIP's ``eval_rep.m``.

- Matching score: an anchor keypoint counts only if a warped point of the other *cloud* (its
  preprocessed points, not only its keypoints; the reference uses the whole test model) lies within
  0.75 m; its match is the nearest descriptor among the other cloud's keypoints; its error is the
  distance between the anchor and the warped match. The curve is pooled over all pairs (the
  reference concatenates the errors of every pair): fraction of errors ``< d``.
- Relative repeatability (USIP): per pair, the fraction of anchor keypoints whose nearest warped
  keypoint of the other cloud is ``< 0.5`` m (no overlap mask); the mean over pairs.
- Change of a pooled score between two methods on the same pairs (``pooled_change``): the
  relative change and a paired bootstrap interval over the pairs.
- Accepted poses (``accepted_table``): of the poses the product's acceptance rule keeps
  (``skd_ros.registration.accept``), how many are right, wrong, and flipped (geodesic RRE over
  90 deg): what a user of ``skd_registration`` would be handed.
- Registration table: success is ``RTE <= 2 m`` and geodesic ``RRE <= 5 deg``; RTE/RRE mean and
  std (``ddof=1`` as MATLAB's ``std``) over successes; iterations and inlier ratio averaged over
  successes (as USIP's ``evaluate_kitti.m``); ``None`` where there is nothing to average.
"""

from __future__ import annotations

import numpy as np

from skd_ros.registration import (
    keypoint_overlap,
    match_descriptors,
    nearest_neighbors,
    transform_points,
)

OVERLAP_RADIUS_M = 0.75
REPEATABILITY_RADIUS_M = 0.5
MATCHING_THRESHOLDS_M = np.round(np.arange(1, 101) * 0.1, 1)
SUCCESS_RTE_M = 2.0
SUCCESS_RRE_DEG = 5.0
FLIP_RRE_DEG = 90.0
BOOTSTRAP_DRAWS = 2000


def overlap_mask(
    anchor_xyz: np.ndarray,
    other_cloud: np.ndarray,
    transform: np.ndarray,
    radius: float = OVERLAP_RADIUS_M,
) -> np.ndarray:
    """Mask of anchors with a point of ``other_cloud`` (warped) strictly within ``radius``."""
    dist, _ = nearest_neighbors(anchor_xyz, transform_points(other_cloud, transform))
    return dist < radius


def matching_errors(
    anchor_xyz: np.ndarray,
    anchor_descriptor: np.ndarray,
    other_xyz: np.ndarray,
    other_descriptor: np.ndarray,
    other_cloud: np.ndarray,
    transform: np.ndarray,
    overlap_radius: float = OVERLAP_RADIUS_M,
) -> np.ndarray:
    """Match error (m) of each anchor inside the overlap; ``transform`` maps other -> anchor."""
    anchor_xyz = np.asarray(anchor_xyz, dtype=np.float64).reshape(-1, 3)
    if len(anchor_xyz) == 0 or len(other_xyz) == 0:
        return np.zeros(0)
    inside = overlap_mask(anchor_xyz, other_cloud, transform, overlap_radius)
    matches = match_descriptors(anchor_descriptor, other_descriptor)
    warped = transform_points(np.asarray(other_xyz)[matches[:, 1]], transform)
    errors = np.linalg.norm(anchor_xyz[matches[:, 0]] - warped, axis=1)
    return errors[inside[matches[:, 0]]]


def matching_curve(
    errors: np.ndarray, thresholds: np.ndarray = MATCHING_THRESHOLDS_M
) -> dict[float, float]:
    """Fraction of errors strictly below each threshold; 0.0 everywhere when there are none."""
    errors = np.asarray(errors, dtype=np.float64).ravel()
    if errors.size == 0:
        return {float(d): 0.0 for d in thresholds}
    return {float(d): float(np.mean(errors < d)) for d in thresholds}


def matching_score(errors: np.ndarray, threshold: float = 1.0) -> float:
    """Return the headline score: the fraction of (pooled) match errors below ``threshold``."""
    return matching_curve(errors, np.array([threshold]))[float(threshold)]


def pooled_change(
    before: tuple[np.ndarray, np.ndarray],
    after: tuple[np.ndarray, np.ndarray],
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, float] | None:
    """Relative change of a pooled rate, sum(hits) / sum(counts), and its bootstrap interval.

    ``before`` and ``after``: per-pair ``(hits, counts)`` of the same pairs, in the same order.
    The pairs are drawn with replacement, the same draws for both, so the ``level`` interval
    says how much the change rests on which pairs were held out (on 40 pairs, a few places can
    move a matching score by several per cent). None when ``before`` has no hits.
    """
    (hits0, n0), (hits1, n1) = (
        (np.asarray(h, dtype=np.float64), np.asarray(n, dtype=np.float64))
        for h, n in (before, after)
    )
    if not n0.shape == n1.shape == hits0.shape == hits1.shape:
        raise ValueError(f'pooled_change: per-pair shapes differ: {hits0.shape}, {n0.shape}, '
                         f'{hits1.shape}, {n1.shape}')  # fmt: skip
    if hits0.sum() == 0:
        return None
    draws = np.random.default_rng(seed).integers(0, len(n0), size=(BOOTSTRAP_DRAWS, len(n0)))
    with np.errstate(divide='ignore', invalid='ignore'):
        rate0 = hits0[draws].sum(axis=1) / n0[draws].sum(axis=1)
        rate1 = hits1[draws].sum(axis=1) / n1[draws].sum(axis=1)
        changes = rate1 / rate0 - 1.0
    low, high = np.nanquantile(changes, [(1.0 - level) / 2, (1.0 + level) / 2])
    change = (hits1.sum() / max(n1.sum(), 1.0)) / (hits0.sum() / n0.sum()) - 1.0
    return {'relative': float(change), 'low': float(low), 'high': float(high), 'level': level}


def repeatability(
    anchor_xyz: np.ndarray,
    other_xyz: np.ndarray,
    transform: np.ndarray,
    radius: float = REPEATABILITY_RADIUS_M,
) -> float:
    """USIP relative repeatability of one pair (0.0 when the anchor cloud has no keypoints).

    The share of anchor keypoints near a warped keypoint of the other cloud: the registration's
    keypoint overlap with the anchor in the source's place.
    """
    anchor_xyz = np.asarray(anchor_xyz, dtype=np.float64).reshape(-1, 3)
    return keypoint_overlap(anchor_xyz, transform_points(other_xyz, transform), np.eye(4), radius)


def registration_success(
    rte_m: np.ndarray | float,
    rre_deg: np.ndarray | float,
    max_rte_m: float = SUCCESS_RTE_M,
    max_rre_deg: float = SUCCESS_RRE_DEG,
) -> np.ndarray:
    """Whether each registration succeeded: RTE and geodesic RRE within the protocol's bounds."""
    return (np.asarray(rte_m) <= max_rte_m) & (np.asarray(rre_deg) <= max_rre_deg)


def registration_table(
    rte_m: np.ndarray,
    rre_deg: np.ndarray,
    iterations: np.ndarray,
    inlier_ratio: np.ndarray,
    rre_euler_deg: np.ndarray | None = None,
    max_rte_m: float = SUCCESS_RTE_M,
    max_rre_deg: float = SUCCESS_RRE_DEG,
) -> dict:
    """Summarise per-pair registration results into the protocol's table (fractions in [0, 1])."""
    rte_m = np.asarray(rte_m, dtype=np.float64)
    rre_deg = np.asarray(rre_deg, dtype=np.float64)
    success = registration_success(rte_m, rre_deg, max_rte_m, max_rre_deg)
    table = {
        'pairs': int(success.size),
        'successes': int(success.sum()),
        'success_rate': float(success.mean()) if success.size else 0.0,
        'rte_m': _mean_std(rte_m[success]),
        'rre_deg': _mean_std(rre_deg[success]),
        'iterations_mean': _mean(np.asarray(iterations, dtype=np.float64)[success]),
        'inlier_ratio_mean': _mean(np.asarray(inlier_ratio, dtype=np.float64)[success]),
    }
    if rre_euler_deg is not None:
        table['rre_euler_deg'] = _mean_std(np.asarray(rre_euler_deg, dtype=np.float64)[success])
    return table


def accepted_table(
    rte_m: np.ndarray, rre_deg: np.ndarray, accepted: np.ndarray | list[bool]
) -> dict[str, int]:
    """Count the accepted poses that are right (the protocol's bounds), wrong, and flipped."""
    accepted = np.asarray(accepted, dtype=bool)
    success = registration_success(rte_m, rre_deg)
    flipped = np.asarray(rre_deg, dtype=np.float64) > FLIP_RRE_DEG
    return {
        'pairs': int(accepted.size),
        'accepted': int(accepted.sum()),
        'right': int((accepted & success).sum()),
        'wrong': int((accepted & ~success).sum()),
        'flipped': int((accepted & flipped).sum()),
    }


def _mean(values: np.ndarray) -> float | None:
    return float(values.mean()) if values.size else None


def _mean_std(values: np.ndarray) -> dict[str, float | None]:
    std = float(values.std(ddof=1)) if values.size > 1 else None
    return {'mean': _mean(values), 'std': std}
