"""Trajectory errors of an odometry against ground truth: ATE, RPE and KITTI drift.

Poses are (N, 4, 4) sensor -> world of the same N scans. Every measure first expresses both
trajectories relative to their first pose (odometry starts at the first scan, as the ground
truth does after that change), and aligns nothing else:

- ATE: RMSE of the position error over all scans (m).
- RPE: RMSE of the error of the motion between consecutive scans, translation (m) and rotation
  (deg, geodesic).
- KITTI drift (the KITTI odometry devkit's measure): for segments of 100, 200, ..., 800 m of
  ground-truth path starting every 10th scan, the error of the segment's end pose relative to its
  start, divided by the segment length; mean translational error in % and rotational in
  deg / 100 m. Only segment lengths that fit into the sequence count; shorter than 100 m: None.
"""

from __future__ import annotations

import numpy as np

KITTI_LENGTHS_M = (100, 200, 300, 400, 500, 600, 700, 800)
KITTI_STEP = 10  # the devkit's step between segment starts (scans)


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """``P_0^-1 P_i`` for every pose (the first becomes the identity)."""
    poses = np.asarray(poses, dtype=np.float64)
    return np.linalg.inv(poses[0]) @ poses


def path_length(poses: np.ndarray) -> np.ndarray:
    """Cumulative distance travelled (m) at every scan, 0 at the first."""
    steps = np.linalg.norm(np.diff(np.asarray(poses)[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def ate(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Absolute trajectory error: RMSE of the positions (m), both relative to their first pose."""
    estimate, truth = _pair(estimate, truth)
    error = np.linalg.norm(estimate[:, :3, 3] - truth[:, :3, 3], axis=1)
    return float(np.sqrt(np.mean(error**2)))


def rpe(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Relative pose error between consecutive scans: RMSE translation (m), rotation (deg)."""
    estimate, truth = _pair(estimate, truth)
    delta_estimate = np.linalg.inv(estimate[:-1]) @ estimate[1:]
    delta_truth = np.linalg.inv(truth[:-1]) @ truth[1:]
    error = np.linalg.inv(delta_truth) @ delta_estimate
    translation = np.linalg.norm(error[:, :3, 3], axis=1)
    rotation = _angle_deg(error)
    return float(np.sqrt(np.mean(translation**2))), float(np.sqrt(np.mean(rotation**2)))


def kitti_drift(estimate: np.ndarray, truth: np.ndarray) -> dict | None:
    """KITTI devkit drift (module docstring); None when the path is shorter than 100 m."""
    estimate, truth = _pair(estimate, truth)
    distance = path_length(truth)
    translation, rotation, lengths = [], [], []
    for first in range(0, len(truth), KITTI_STEP):
        for length in KITTI_LENGTHS_M:
            beyond = np.flatnonzero(distance > distance[first] + length)
            if not len(beyond):
                continue
            last = beyond[0]
            delta_truth = np.linalg.inv(truth[first]) @ truth[last]
            delta_estimate = np.linalg.inv(estimate[first]) @ estimate[last]
            error = np.linalg.inv(delta_estimate) @ delta_truth
            translation.append(np.linalg.norm(error[:3, 3]) / length)
            rotation.append(_angle_deg(error[None])[0] / length)
            lengths.append(length)
    if not translation:
        return None
    return {
        'translation_pct': float(100 * np.mean(translation)),
        'rotation_deg_per_100m': float(100 * np.mean(rotation)),
        'segments': len(translation),
        'lengths_m': sorted(set(lengths)),
    }


def trajectory_errors(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """Every measure of the module for one trajectory, JSON-serialisable."""
    rpe_m, rpe_deg = rpe(estimate, truth)
    estimate_0, truth_0 = _pair(estimate, truth)
    final = np.linalg.norm(estimate_0[-1, :3, 3] - truth_0[-1, :3, 3])
    return {
        'ate_m': ate(estimate, truth),
        'rpe_m': rpe_m,
        'rpe_deg': rpe_deg,
        'final_error_m': float(final),
        'path_length_m': float(path_length(truth_0)[-1]),
        'kitti_drift': kitti_drift(estimate, truth),
    }


def _pair(estimate: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if np.shape(estimate) != np.shape(truth) or len(truth) < 2:
        raise ValueError(f'trajectories of shapes {np.shape(estimate)} and {np.shape(truth)}: '
                         'need the same N >= 2 poses')  # fmt: skip
    return relative_to_first(estimate), relative_to_first(truth)


def _angle_deg(transforms: np.ndarray) -> np.ndarray:
    trace = np.trace(transforms[:, :3, :3], axis1=1, axis2=2)
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))
