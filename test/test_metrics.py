"""The protocol's metrics on tiny clouds whose answers are computed by hand."""

import numpy as np
import pytest

from skd_ros.metrics import (
    MATCHING_THRESHOLDS_M,
    accepted_table,
    matching_curve,
    matching_errors,
    matching_score,
    overlap_mask,
    pooled_change,
    registration_table,
    repeatability,
)

SHIFT = np.eye(4)
SHIFT[:3, 3] = [10.0, 0.0, 0.0]  # other -> anchor: x + 10

ANCHOR_XYZ = np.array([[10.0, 0, 0], [11, 0, 0], [12, 0, 0], [50, 0, 0]])
ANCHOR_DESC = np.eye(4)
# Other keypoints in the other frame: warped they sit at x = 10.25, 13, 12, 40.
OTHER_XYZ = np.array([[0.25, 0, 0], [3, 0, 0], [2, 0, 0], [30, 0, 0]])
# Anchor 0 -> other 0 (err 0.25), anchor 1 -> other 1 (err 2), anchor 2 -> other 2 (err 0),
# anchor 3 -> other 3 but it lies outside the overlap (no other point near x = 50).
OTHER_DESC = np.eye(4)
OTHER_CLOUD = np.array([[0.0, 0, 0], [1.5, 0, 0], [2.0, 0.5, 0], [30, 0, 0]])


def test_overlap_mask_uses_the_other_clouds_points():
    # Nearest warped cloud points: 10 (0 m), 11.5 (0.5 m), (12, .5) (0.5 m), 40 (10 m).
    np.testing.assert_array_equal(
        overlap_mask(ANCHOR_XYZ, OTHER_CLOUD, SHIFT), [True, True, True, False]
    )


def test_matching_errors_by_hand():
    errors = matching_errors(ANCHOR_XYZ, ANCHOR_DESC, OTHER_XYZ, OTHER_DESC, OTHER_CLOUD, SHIFT)
    np.testing.assert_allclose(errors, [0.25, 2.0, 0.0], atol=1e-12)
    assert matching_score(errors) == pytest.approx(2 / 3)
    curve = matching_curve(errors)
    assert list(curve) == [float(d) for d in MATCHING_THRESHOLDS_M]
    assert curve[0.1] == pytest.approx(1 / 3)  # only the 0 m error is < 0.1
    assert curve[0.2] == pytest.approx(1 / 3)
    assert curve[0.3] == pytest.approx(2 / 3)
    assert curve[2.0] == pytest.approx(2 / 3)  # strict: an error of exactly 2 is not < 2
    assert curve[2.1] == pytest.approx(1.0)


def test_matching_uses_descriptors_not_positions():
    # Anchor 0 -> other 2 (x = 12): 2 m; anchor 2 -> other 0 (x = 10.25): 1.75 m.
    swapped = OTHER_DESC[[2, 1, 0, 3]]
    errors = matching_errors(ANCHOR_XYZ, ANCHOR_DESC, OTHER_XYZ, swapped, OTHER_CLOUD, SHIFT)
    np.testing.assert_allclose(errors, [2.0, 2.0, 1.75])


def test_matching_empty_inputs():
    assert matching_errors(ANCHOR_XYZ, ANCHOR_DESC, np.zeros((0, 3)), np.zeros((0, 4)),
                           OTHER_CLOUD, SHIFT).size == 0  # fmt: skip
    assert matching_score(np.zeros(0)) == 0.0


def test_repeatability_by_hand():
    # Warped other keypoints: 10.25, 13, 12, 40; anchor 0 (0.25 m) and anchor 2 (0 m) repeat,
    # anchor 1 is 0.75 m from 10.25, anchor 3 is 10 m from 40: 2 / 4.
    assert repeatability(ANCHOR_XYZ, OTHER_XYZ, SHIFT) == pytest.approx(0.5)
    assert repeatability(ANCHOR_XYZ, OTHER_XYZ, SHIFT, radius=1.01) == pytest.approx(0.75)
    assert repeatability(np.zeros((0, 3)), OTHER_XYZ, SHIFT) == 0.0


def test_registration_table_by_hand():
    table = registration_table(
        rte_m=[0.1, 0.3, 2.5, 1.0],
        rre_deg=[1.0, 3.0, 1.0, 6.0],
        iterations=[100, 300, 10_000, 10_000],
        inlier_ratio=[0.2, 0.4, 0.01, 0.02],
        rre_euler_deg=[1.5, 3.5, 1.0, 7.0],
    )
    assert table['pairs'] == 4 and table['successes'] == 2
    assert table['success_rate'] == 0.5
    assert table['rte_m']['mean'] == pytest.approx(0.2)
    assert table['rte_m']['std'] == pytest.approx(np.std([0.1, 0.3], ddof=1))
    assert table['rre_deg'] == pytest.approx({'mean': 2.0, 'std': np.sqrt(2.0)})
    assert table['rre_euler_deg']['mean'] == pytest.approx(2.5)
    assert table['iterations_mean'] == pytest.approx(200)
    assert table['inlier_ratio_mean'] == pytest.approx(0.3)


def test_registration_table_thresholds_are_inclusive_and_empty_is_none():
    table = registration_table([2.0], [5.0], [10], [0.5])
    assert table['success_rate'] == 1.0 and table['rte_m']['std'] is None
    none = registration_table([2.01], [1.0], [10], [0.5])
    assert none['success_rate'] == 0.0 and none['rte_m']['mean'] is None


def test_pooled_change_interval_says_whether_the_pairs_agree():
    """A gain every pair shares has a tight interval; one carried by a single pair spans 0."""
    counts = np.full(20, 250.0)
    before = (np.full(20, 40.0), counts)
    everywhere = pooled_change(before, (np.full(20, 48.0), counts))
    assert everywhere['relative'] == pytest.approx(0.2)
    assert everywhere['low'] == pytest.approx(0.2) and everywhere['high'] == pytest.approx(0.2)
    one_place = np.full(20, 40.0)
    one_place[7] = 200.0  # the same +160 hits (+20 % pooled), all in one pair
    alone = pooled_change(before, (one_place, counts))
    assert alone['relative'] == pytest.approx(0.2)
    assert alone['low'] == pytest.approx(0.0) and alone['high'] > 0.4
    noisy = np.where(np.arange(20) % 2 == 0, 30.0, 50.0)  # pairs up and down, no change pooled
    mixed = pooled_change(before, (noisy, counts))
    assert mixed['relative'] == pytest.approx(0.0) and mixed['low'] < -0.05 < 0.05 < mixed['high']
    assert mixed == pooled_change(before, (noisy, counts)), 'seeded'
    assert pooled_change((np.zeros(20), counts), before) is None, 'nothing matched before'
    with pytest.raises(ValueError, match='shapes differ'):
        pooled_change(before, (np.full(19, 48.0), counts[:19]))


def test_accepted_table_counts_right_wrong_and_flipped_among_the_accepted():
    rte = np.array([0.1, 0.2, 5.0, 0.3, 9.0])
    rre = np.array([0.5, 1.0, 170.0, 0.4, 120.0])
    accepted = [True, True, True, False, False]  # a right one refused, a flip refused
    table = accepted_table(rte, rre, accepted)
    assert table == {'pairs': 5, 'accepted': 3, 'right': 2, 'wrong': 1, 'flipped': 1}
