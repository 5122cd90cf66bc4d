"""RANSAC, Kabsch, matching and pose errors on synthetic data with known answers."""

import math

import numpy as np
import pytest

from skd_ros.nn import kernels
from skd_ros.registration import (
    AcceptanceConfig,
    RansacConfig,
    _sample_triples,
    accept,
    cloud_overlap,
    kabsch,
    keypoint_overlap,
    match_descriptors,
    nearest_neighbors,
    pose_errors,
    ransac,
    ransac_trials_needed,
    refine_icp,
    register,
    to_matrix,
    transform_points,
)


def _rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    cz, sz, cy, sy, cx, sx = (f(a) for a in (yaw, pitch, roll) for f in (math.cos, math.sin))
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


TRUE_T = to_matrix(_rotation(1.1, 0.05, -0.03), np.array([3.0, -1.5, 0.4]))


def _correspondences(n: int, outlier_fraction: float, seed: int = 1):
    rng = np.random.default_rng(seed)
    source = rng.uniform(-30, 30, (n, 3))
    target = transform_points(source, TRUE_T) + rng.normal(0, 0.05, (n, 3))
    outliers = rng.permutation(n)[: int(round(outlier_fraction * n))]
    target[outliers] = rng.uniform(-30, 30, (len(outliers), 3))
    return source, target, outliers


def test_kabsch_exact_data_recovers_transform():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(20, 3))
    rotation, translation = kabsch(source, transform_points(source, TRUE_T))
    np.testing.assert_allclose(to_matrix(rotation, translation), TRUE_T, atol=1e-10)


def test_kabsch_batched_and_never_a_reflection():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(5, 4, 3))
    mirrored = source * np.array([1.0, 1.0, -1.0])  # best orthogonal fit is a reflection
    rotation, _ = kabsch(source, mirrored)
    assert rotation.shape == (5, 3, 3)
    np.testing.assert_allclose(np.linalg.det(rotation), 1.0, atol=1e-10)


def test_ransac_hypotheses_kernel_matches_kabsch_and_counts():
    source, target, _ = _correspondences(300, 0.5)
    triples = _sample_triples(np.random.default_rng(1), 300, 400)
    counts, rotation, translation = kernels.ransac_hypotheses(source, target, triples, 1.0)
    ref_rotation, ref_translation = kabsch(source[triples], target[triples])
    np.testing.assert_allclose(rotation, ref_rotation, atol=1e-9)
    np.testing.assert_allclose(translation, ref_translation, atol=1e-8)
    moved = source @ np.swapaxes(ref_rotation, 1, 2) + ref_translation[:, None]
    ref_counts = (np.square(moved - target).sum(axis=2) < 1.0).sum(axis=1)
    assert np.array_equal(counts, ref_counts) and counts.max() > 100  # the true model was drawn


def test_ransac_without_the_kernel_gives_the_same_pose(monkeypatch):
    source, target, _ = _correspondences(300, 0.6)
    compiled = ransac(source, target, RansacConfig(seed=5))
    monkeypatch.setattr(kernels, 'AVAILABLE', False)  # as where numba is not installed
    numpy_only = ransac(source, target, RansacConfig(seed=5))
    assert numpy_only.iterations == compiled.iterations
    assert np.array_equal(numpy_only.inliers, compiled.inliers)
    np.testing.assert_allclose(numpy_only.transform, compiled.transform, atol=1e-9)


def test_ransac_recovers_transform_with_70_percent_outliers():
    source, target, outliers = _correspondences(400, 0.7)
    result = ransac(source, target, RansacConfig(seed=3))
    errors = pose_errors(result.transform, TRUE_T)
    assert result.success
    assert errors.rte_m < 0.05 and errors.rre_deg < 0.2
    expected = np.ones(400, bool)
    expected[outliers] = False
    # A random outlier may fall within 1 m of its warped source by chance; allow a handful.
    assert np.sum(result.inliers != expected) <= 3
    assert result.inlier_ratio == pytest.approx(result.num_inliers / 400)


def test_adaptive_iterations_follow_the_formula():
    source, target, _ = _correspondences(400, 0.7)
    result = ransac(source, target, RansacConfig(seed=3))
    # Once the true model is found, the loop stops at ceil(N(w)) for the best w.
    needed = math.log(1 - 0.99) / math.log(1 - result.inlier_ratio**3)
    assert result.iterations == math.ceil(needed)
    assert ransac_trials_needed(0.3) == pytest.approx(math.log(0.01) / math.log(1 - 0.027))


def test_iteration_bounds_10_and_10000():
    assert ransac_trials_needed(1.0) == 10
    assert ransac_trials_needed(0.0) == 10_000
    clean_source, clean_target, _ = _correspondences(50, 0.0)
    assert ransac(clean_source, clean_target).iterations == 10
    rng = np.random.default_rng(5)
    noise_source, noise_target = rng.uniform(-50, 50, (2, 60, 3))
    assert ransac(noise_source, noise_target, RansacConfig(inlier_threshold=1e-6)).iterations == (
        10_000
    )


def test_ransac_is_seeded_and_batch_size_independent():
    source, target, _ = _correspondences(300, 0.8, seed=7)
    a = ransac(source, target, RansacConfig(seed=11, batch_size=64))
    b = ransac(source, target, RansacConfig(seed=11, batch_size=1000))
    assert a.iterations == b.iterations
    np.testing.assert_array_equal(a.inliers, b.inliers)
    np.testing.assert_allclose(a.transform, b.transform)


def test_ransac_tiny_inputs():
    assert not ransac(np.zeros((2, 3)), np.zeros((2, 3))).success
    source = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    three = ransac(source, transform_points(source, TRUE_T))
    assert three.success and three.iterations == 0
    np.testing.assert_allclose(three.transform, TRUE_T, atol=1e-9)


def test_ransac_config_validation_names_the_field():
    with pytest.raises(ValueError, match='confidence'):
        RansacConfig(confidence=1.0).validate()


def test_nearest_neighbors_and_mutual_matching():
    points = np.array([[0.0, 0], [10, 0], [0, 10]])
    dist, index = nearest_neighbors(np.array([[9.0, 1], [0.5, 0]]), points)
    np.testing.assert_array_equal(index, [1, 0])
    np.testing.assert_allclose(dist, [math.sqrt(2), 0.5])
    query = np.array([[1.0, 0], [0.9, 0.1], [0, 1]])
    reference = np.array([[1.0, 0], [0, 1]])
    np.testing.assert_array_equal(match_descriptors(query, reference), [[0, 0], [1, 0], [2, 1]])
    np.testing.assert_array_equal(
        match_descriptors(query, reference, mutual=True), [[0, 0], [2, 1]]
    )


def test_register_matches_descriptors_then_recovers_pose():
    rng = np.random.default_rng(2)
    source = rng.uniform(-20, 20, (100, 3))
    descriptor = rng.normal(size=(100, 32))
    descriptor /= np.linalg.norm(descriptor, axis=1, keepdims=True)
    order = rng.permutation(100)
    result = register(
        source, descriptor, transform_points(source, TRUE_T)[order], descriptor[order]
    )
    assert result.num_inliers == 100
    np.testing.assert_allclose(result.transform, TRUE_T, atol=1e-9)


def test_pose_errors_geodesic_and_euler_sum():
    estimate = to_matrix(_rotation(math.radians(3), math.radians(2)), np.array([1.0, 2, 2]))
    errors = pose_errors(estimate, np.eye(4))
    assert errors.rte_m == pytest.approx(3.0)
    assert errors.rre_euler_deg == pytest.approx(5.0)
    # The geodesic angle of Rz(3) Ry(2) is below the Euler sum and above the largest angle.
    assert 3.0 < errors.rre_deg < 5.0
    pure_yaw = pose_errors(to_matrix(_rotation(math.radians(4)), np.zeros(3)), np.eye(4))
    assert pure_yaw.rre_deg == pytest.approx(4.0) and pure_yaw.rre_euler_deg == pytest.approx(4.0)


def test_refine_icp_fixes_a_small_offset():
    rng = np.random.default_rng(4)
    grid = np.stack(np.meshgrid(np.arange(-10, 10, 0.5), np.arange(-10, 10, 0.5)), -1)
    floor = np.concatenate([grid.reshape(-1, 2), np.zeros((1600, 1))], axis=1)
    wall = floor[:, [0, 2, 1]] + np.array([0.0, 5.0, 5.0])
    side = floor[:, [2, 0, 1]] + np.array([7.0, 0.0, 5.0])
    target = np.concatenate([floor, wall, side]) + rng.normal(0, 0.005, (4800, 3))
    offset = to_matrix(_rotation(0.02), np.array([0.3, -0.2, 0.1]))
    source = transform_points(target, np.linalg.inv(offset))
    for method in ('point_to_point', 'point_to_plane'):
        result = refine_icp(source, target, np.eye(4), max_distance=1.0, method=method)
        assert pose_errors(result.transform, offset).rte_m < 0.02, method


def test_keypoint_overlap_and_the_acceptance_rule():
    rng = np.random.default_rng(4)
    target = rng.uniform(-20, 20, (200, 3))
    shift = to_matrix(np.eye(3), np.array([3.0, 0.0, 0.0]))
    source = transform_points(target, np.linalg.inv(shift))  # the target, seen 3 m away
    source[100:] += 50.0  # half of the source keypoints have no counterpart
    assert keypoint_overlap(source, target, shift) == pytest.approx(0.5)
    assert keypoint_overlap(source, target, np.eye(4)) < 0.05
    descriptors = rng.normal(size=(200, 8))
    result = register(source, descriptors, target, descriptors)
    assert accept(result, source, target) == (True, 'registered')
    ok, reason = accept(result, source, target, AcceptanceConfig(min_keypoint_overlap=0.6))
    assert not ok and reason == 'keypoint overlap 0.500 < min_keypoint_overlap 0.6'
    with pytest.raises(ValueError, match='min_keypoint_overlap'):
        AcceptanceConfig(min_keypoint_overlap=2.0).validate()


def test_cloud_overlap_refuses_a_pose_the_keypoints_alone_accept():
    """Keypoints on a symmetric layout agree under a 180 deg turn; the clouds around do not."""
    rng = np.random.default_rng(5)
    keypoints = np.array([[x, y, 0.0] for x in (-10, -5, 5, 10) for y in (-10, -5, 5, 10)])
    cloud = np.r_[keypoints, rng.uniform([-20, -20, 0], [20, 0, 3], (4000, 3))]  # one side
    turn = to_matrix(_rotation(math.pi), np.zeros(3))
    assert keypoint_overlap(keypoints, keypoints, turn) == 1.0
    assert cloud_overlap(cloud, cloud, np.eye(4)) > 0.99  # voxel averages: a few off
    assert cloud_overlap(cloud, cloud, turn) < 0.1
    result = register(keypoints, np.eye(16), keypoints, np.eye(16))
    result.transform = turn  # the turned pose, which the keypoints cannot tell apart
    result.distinct_inliers, result.inlier_ratio, result.success = 16, 1.0, True
    assert accept(result, keypoints, keypoints) == (True, 'registered')
    ok, reason = accept(result, keypoints, keypoints, None, cloud, cloud)
    assert not ok and reason.startswith('cloud overlap') and 'min_cloud_overlap 0.1' in reason
