import numpy as np
import pytest

from skd_ros.train.descriptor_eval import (
    CONDITIONS,
    METHODS,
    DescriptorEvalConfig,
    DescriptorEvalError,
    evaluate,
    fpr_at_recall,
    select_clusters,
)


def test_fpr_at_recall_hand_made_distances():
    matching = np.array([0.9, 0.1, 0.5, 0.3, 0.7, 0.2, 1.0, 0.4, 0.6, 0.8])
    non_matching = np.array([2.0, 0.5, 1.5, 1.0, 0.85])
    # 95 % of 10 -> the 10th smallest (1.0) accepts: 0.5, 1.0 and 0.85 fall at or below it
    assert fpr_at_recall(matching, non_matching, 0.95) == pytest.approx(3 / 5)
    # 80 % -> the 8th smallest (0.8): only 0.5
    assert fpr_at_recall(matching, non_matching, 0.8) == pytest.approx(1 / 5)
    # 10 % -> the smallest (0.1): none
    assert fpr_at_recall(matching, non_matching, 0.1) == 0.0
    with pytest.raises(ValueError, match='at least one'):
        fpr_at_recall(matching, np.zeros(0))


def test_select_clusters_counterparts_overlap_and_far_negatives():
    rng = np.random.default_rng(0)
    axis = np.arange(-20.0, 20.0)  # a 1 m grid: no point has a false counterpart within 0.3 m
    grid = np.meshgrid(axis, axis, np.arange(3.0), indexing='ij')
    source = np.stack(grid, axis=-1).reshape(-1, 3).astype(np.float32)
    transform = np.eye(4)
    transform[:3, 3] = [1.0, 0.0, 0.0]
    target = source + np.float32([1.0, 0.0, 0.0])
    target = target[target[:, 0] > 0.0]  # half of the source has no counterpart
    config = DescriptorEvalConfig(clusters=64)
    centre, counterpart, partner, keep = select_clusters(source, target, transform, config, rng)
    assert centre.size == 64 and counterpart.size == partner.size == keep.size == 64
    assert keep.all()  # centres spread over 40 m: every one has a partner > 5 m away
    assert (source[centre, 0] > -1.0).all()  # only centres in the overlap
    np.testing.assert_allclose(target[counterpart], source[centre] + [1.0, 0.0, 0.0], atol=1e-5)
    gap = np.linalg.norm(target[counterpart[partner]] - target[counterpart], axis=1)
    assert (gap > config.negative_min_m).all()


def test_config_errors_name_the_field():
    with pytest.raises(DescriptorEvalError, match='clusters'):
        DescriptorEvalConfig(clusters=0).validate()
    with pytest.raises(DescriptorEvalError, match='recall'):
        DescriptorEvalConfig(recall=1.5).validate()


def test_end_to_end_tiny_pair_in_range_and_deterministic():
    config = DescriptorEvalConfig(
        pairs=1, clusters=16, seed=1000, n_worlds=1, azimuth_steps=256, max_points=3000
    )
    first = evaluate(config, progress=False)
    again = evaluate(config, progress=False)
    assert first['pairs'][0]['clusters_yaw'] > 0
    for condition in CONDITIONS:
        for method in METHODS:
            r = first['results'][condition][method]
            assert 0.0 <= r['fpr'] <= 1.0
            assert r['matching'] == first['pairs'][0][f'clusters_{condition}']
            assert r == again['results'][condition][method]
