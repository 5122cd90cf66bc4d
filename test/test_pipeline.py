"""Pipeline config, detectors and the end-to-end pipeline (synthetic clouds and a real scan)."""

import numpy as np
import pytest
import torch
from conftest import shared_data

from skd_ros.datasets import read_pairs
from skd_ros.datasets.kitti import read_bin
from skd_ros.detectors import UnknownDetectorError, available_detectors, make_detector
from skd_ros.evaluation import EvaluationConfig, evaluate, format_table, load_pairs
from skd_ros.nn.featnet import DEFAULT_WEIGHTS, FeatNet
from skd_ros.nn.ops import knn
from skd_ros.pipeline import ConfigError, Keypoints, Pipeline, PipelineConfig
from skd_ros.registration import RansacConfig, pose_errors, register, transform_points


@pytest.fixture(scope='module')
def untrained_weights(tmp_path_factory):
    """Save a real FeatNet with seeded random weights: every code path but the training."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp('weights') / 'featnet_untrained.pt'
    FeatNet().eval().save(path)
    return str(path)


def _scene(n: int = 6000, seed: int = 0) -> np.ndarray:
    """Build a floor, two walls and a few poles: a small outdoor-like cloud (N, 3) float32."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-20, 20, (n // 2, 2)), rng.normal(0, 0.02, n // 2)]
    wall = np.c_[rng.uniform(-20, 20, n // 4), np.full(n // 4, 8.0), rng.uniform(0, 3, n // 4)]
    side = np.c_[np.full(n // 8, -12.0), rng.uniform(-20, 20, n // 8), rng.uniform(0, 4, n // 8)]
    poles = np.concatenate(
        [np.c_[rng.normal(x, 0.05, 50), rng.normal(y, 0.05, 50), rng.uniform(0, 3, 50)]
         for x, y in [(3, 2), (-5, -4), (7, -6), (10, 3)]]
    )  # fmt: skip
    return np.concatenate([floor, wall, side, poles]).astype(np.float32)


# -- config ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ('field', 'value'),
    [
        ('detector', 'nope'),
        ('num_keypoints', 0),
        ('num_keypoints', 2.5),
        ('voxel_size', -0.1),
        ('nms_radius', float('inf')),
        ('max_points', 0),
        ('num_candidates', True),
        ('describe_samples', 0),
        ('describe_radii', ()),
        ('describe_radii', (2.0, 2.0)),
        ('describe_radii', (0.0,)),
        ('describe_radii', (2.0, float('nan'))),
        ('describe_radii', (2.0, 4.0, 6.0, 8.0, 10.0)),
        ('describe_radii', [2.0]),
        ('seed', -1),
        ('device', 'tpu'),
        ('precision', 'fp16'),
        ('featnet_weights', '/no/such/file.pt'),
        ('skd_weights', '/no/such/skd.pt'),
    ],
)
def test_validate_names_the_field_and_value(field, value):
    with pytest.raises(ConfigError, match=rf'PipelineConfig\.{field}=.*must be'):
        PipelineConfig(**{field: value}).validate()


def test_validate_range_order():
    with pytest.raises(ConfigError, match='max_range.*min_range'):
        PipelineConfig(min_range=10.0, max_range=5.0).validate()


def test_from_dict_for_yaml_and_ros_parameters():
    config = PipelineConfig.from_dict(
        {'detector': 'random', 'voxel_size': 1, 'featnet_weights': '', 'skd_weights': ''}
    )
    assert config.detector == 'random' and config.voxel_size == 1.0
    assert isinstance(config.voxel_size, float) and config.featnet_weights is None
    assert config.skd_weights is None
    assert PipelineConfig.from_dict({'describe_radii': [2, 4.5]}).describe_radii == (2.0, 4.5)
    with pytest.raises(ConfigError, match='unknown pipeline parameter.*voxel'):
        PipelineConfig.from_dict({'voxel': 0.2})


def test_detector_registry():
    assert {'featnet', 'random'} <= set(available_detectors())
    with pytest.raises(UnknownDetectorError, match="'skd2'.*featnet"):
        make_detector('skd2', PipelineConfig())


# -- detectors ------------------------------------------------------------------------------


def test_featnet_detector_nms_threshold_and_order(untrained_weights):
    model = FeatNet.load(untrained_weights)
    cloud = torch.from_numpy(_scene())
    config = PipelineConfig(num_candidates=3000, precision='fp32')  # exact scores below
    with torch.inference_mode():
        selection = make_detector('featnet', config).select(cloud, model, 64)
        attention = model.detect(cloud[None], cloud[selection.index][None])['attention'][0]
    index, score = selection.index, selection.score
    assert 0 < len(index) <= 64 and len(torch.unique(index)) == len(index)
    assert torch.all(score[:-1] >= score[1:])
    torch.testing.assert_close(score, attention)  # the score is the attention at the keypoint
    # NMS: no kept keypoint lies within 0.5 m of a better one among its 50 nearest neighbours,
    # hence no two keypoints are closer than 0.5 m when 50 neighbours span more than 0.5 m.
    dist, _ = knn(cloud[index][None], cloud[index][None], 2)
    assert dist[0, :, 1].min() > 0.5


def test_random_detector_is_uniform_seeded_and_distinct():
    cloud = torch.zeros(1000, 3)
    a = make_detector('random', PipelineConfig(seed=1)).select(cloud, None, 100)
    b = make_detector('random', PipelineConfig(seed=1)).select(cloud, None, 100)
    c = make_detector('random', PipelineConfig(seed=2)).select(cloud, None, 100)
    assert torch.equal(a.index, b.index) and not torch.equal(a.index, c.index)
    assert len(torch.unique(a.index)) == 100 and torch.all(a.score == 1)
    assert len(make_detector('random', PipelineConfig()).select(cloud[:7], None, 100).index) == 7
    counts = torch.zeros(1000)
    for seed in range(200):  # uniform: every tenth of the cloud is drawn a tenth of the time
        counts[
            make_detector('random', PipelineConfig(seed=seed)).select(cloud, None, 100).index
        ] += 1
    assert torch.all((counts.reshape(10, 100).sum(dim=1) - 2000).abs() < 200)  # ~5 sigma


# -- pipeline -------------------------------------------------------------------------------


@pytest.mark.parametrize('detector', ['featnet', 'random'])
def test_pipeline_outputs_and_index_into_the_input(untrained_weights, detector):
    pipeline = Pipeline(PipelineConfig(detector=detector, featnet_weights=untrained_weights,
                                       num_keypoints=50, num_candidates=2000))  # fmt: skip
    points = _scene()
    points = np.concatenate([points, np.full((5, 3), np.nan, np.float32)])  # dropped
    result = pipeline.run(np.c_[points, np.ones(len(points), np.float32)])  # extra column ok
    assert isinstance(result, Keypoints) and len(result) == 50
    assert result.xyz.dtype == np.float32 and result.xyz.shape == (50, 3)
    assert result.descriptor.shape == (50, 64) and result.descriptor.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(result.descriptor, axis=1), 1.0, atol=1e-5)
    assert result.index.dtype == np.int64 and result.index.max() < len(points) - 5
    # Each keypoint is a 0.2 m voxel average; its input row lies in the same voxel.
    assert np.abs(points[result.index] - result.xyz).max() <= 0.2
    assert set(result.timings_ms) == {'preprocess', 'detect', 'describe'}
    again = pipeline.run(points)
    np.testing.assert_array_equal(again.index, result.index)


def test_pipeline_preprocess_crop_voxel_and_cap(untrained_weights):
    config = PipelineConfig(featnet_weights=untrained_weights, min_range=1.0, max_range=10.0,
                            voxel_size=1.0, max_points=3)  # fmt: skip
    pipeline = Pipeline(config)
    points = np.array(
        [[0.5, 0, 0], [2.1, 0, 0], [2.3, 0, 0], [5.5, 0, 0], [0, 7.5, 0], [0, 0, 9.5],
         [20, 0, 0], [np.inf, 0, 0]], dtype=np.float32)  # fmt: skip
    cloud, rows = pipeline.preprocess(points)
    # Kept by range: rows 1..5; voxels: {1, 2} averaged at x = 2.2, then 3, 4, 5: four -> cap 3.
    assert len(cloud) == 3 and set(rows) <= {1, 2, 3, 4, 5}
    full, full_rows = Pipeline(
        PipelineConfig(
            featnet_weights=untrained_weights, min_range=1.0, max_range=10.0, voxel_size=1.0
        )
    ).preprocess(points)
    assert sorted(full_rows.tolist()) in ([1, 3, 4, 5], [2, 3, 4, 5])
    np.testing.assert_allclose(full[np.isin(full_rows, [1, 2])], [[2.2, 0, 0]], atol=1e-6)


@pytest.mark.parametrize('detector', ['featnet', 'random'])
@pytest.mark.parametrize('count', [0, 1, 4])
def test_pipeline_tiny_or_empty_input_never_raises(untrained_weights, detector, count):
    pipeline = Pipeline(PipelineConfig(detector=detector, featnet_weights=untrained_weights))
    points = np.random.default_rng(0).uniform(-3, 3, (count, 3)).astype(np.float32)
    result = pipeline.run(points)
    assert len(result) <= count
    assert result.descriptor.shape == (len(result), 64) and result.xyz.shape == (len(result), 3)
    assert len(pipeline.run(np.full((3, 3), np.nan, np.float32))) == 0


@pytest.mark.parametrize(
    ('describe_samples', 'describe_radii'), [(64, (2.0,)), (128, (2.0,)), (128, (2.0, 4.0))]
)
@pytest.mark.parametrize('detector', ['random', 'featnet', 'saliency', 'elf', 'skd'])
def test_describe_at_matches_run(untrained_weights, detector, describe_samples, describe_radii):
    """What detectors hand on (orientation, saliency pass) equals a fresh forward.

    At a sample count other than the network's 64, or at other balls than its 2 m, the
    descriptors are computed again, the orientation still from the network's 64 in 2 m.
    """
    pipeline = Pipeline(PipelineConfig(detector=detector, featnet_weights=untrained_weights,
                                       num_keypoints=20, num_candidates=600,
                                       describe_samples=describe_samples,
                                       describe_radii=describe_radii))  # fmt: skip
    points = _scene(40_000)  # > 128 points in most 2 m balls: the sample counts differ
    result = pipeline.run(points)
    np.testing.assert_allclose(pipeline.describe_at(points, result.xyz), result.descriptor,
                               atol=1e-5)  # fmt: skip


def test_each_ball_radius_adds_its_own_part_of_the_descriptor(untrained_weights):
    """(2, 4): the 2 m descriptor and the 4 m one, each unit, side by side, scaled to unit."""
    points = _scene(40_000)
    runs = {
        radii: Pipeline(
            PipelineConfig(detector='random', featnet_weights=untrained_weights,
                           num_keypoints=20, describe_radii=radii)
        ).run(points)
        for radii in ((2.0,), (4.0,), (2.0, 4.0))
    }  # fmt: skip
    both = runs[2.0, 4.0].descriptor
    assert both.shape == (20, 64)
    np.testing.assert_allclose(np.linalg.norm(both, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(runs[2.0,].index, runs[2.0, 4.0].index)
    np.testing.assert_allclose(both[:, :32] * 2**0.5, runs[2.0,].descriptor, atol=1e-5)
    np.testing.assert_allclose(both[:, 32:] * 2**0.5, runs[4.0,].descriptor, atol=1e-5)
    assert np.abs(runs[2.0,].descriptor - runs[4.0,].descriptor).max() > 0.01  # rounding: 1e-6


@pytest.mark.parametrize('detector', ['random', 'featnet', 'skd'])
def test_describe_samples_change_the_descriptors_not_the_keypoints(untrained_weights, detector):
    """Detectors score with the network's trained 64 samples whatever ``describe_samples``."""
    points = _scene(40_000)
    runs = {
        samples: Pipeline(
            PipelineConfig(
                detector=detector,
                featnet_weights=untrained_weights,
                num_keypoints=20,
                num_candidates=600,
                describe_samples=samples,
            )
        ).run(points)
        for samples in (64, 128)
    }
    np.testing.assert_array_equal(runs[64].index, runs[128].index)
    np.testing.assert_array_equal(runs[64].score, runs[128].score)
    assert np.abs(runs[64].descriptor - runs[128].descriptor).max() > 0.01  # rounding: 1e-6


@pytest.mark.parametrize('detector', ['random', 'featnet', 'skd'])
def test_descriptor_weights_describe_while_the_detectors_keep_their_network(
    untrained_weights, tmp_path, detector
):
    """``descriptor_weights`` changes every descriptor and no keypoint or score."""
    torch.manual_seed(1)
    other = str(tmp_path / 'describer.pt')
    FeatNet().eval().save(other)
    points = _scene(20_000)
    common = {'featnet_weights': untrained_weights, 'num_keypoints': 20, 'num_candidates': 600}
    base = Pipeline(PipelineConfig(detector=detector, **common))
    mixed = Pipeline(PipelineConfig(detector=detector, descriptor_weights=other, **common))
    assert base.describer is base.model and mixed.describer is not mixed.model
    before, after = base.run(points), mixed.run(points)
    np.testing.assert_array_equal(before.index, after.index)
    np.testing.assert_array_equal(before.score, after.score)
    alone = Pipeline(PipelineConfig(detector='random', featnet_weights=other))
    np.testing.assert_allclose(alone.describe_at(points, after.xyz), after.descriptor, atol=1e-5)
    assert np.abs(before.descriptor - after.descriptor).max() > 0.01


# -- real data, shipped weights -------------------------------------------------------------


@pytest.fixture(scope='module')
def shipped_pipeline():
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip(f'shipped 3DFeat-Net weights not found at {DEFAULT_WEIGHTS} (not yet trained)')
    return Pipeline(PipelineConfig(detector='featnet', num_keypoints=512))


def test_pipeline_end_to_end_on_a_kitti_scan(shipped_pipeline):
    data = shared_data('kitti00')
    points, _ = read_bin(data / '000000.bin', 'kitti')
    result = shipped_pipeline.run(points)
    assert len(result) == 512
    assert np.all(result.score[:-1] >= result.score[1:]) and result.score[-1] > 0
    np.testing.assert_allclose(np.linalg.norm(result.descriptor, axis=1), 1.0, atol=1e-5)
    assert np.abs(points[result.index] - result.xyz).max() <= 0.2 * np.sqrt(3)


def test_preprocess_crops_and_grid_averages_as_written(untrained_weights):
    # a far point, a non-finite row and three points of one voxel (0.2 m grid)
    points = np.array(
        [[1.01, 1.01, 0.01], [1.09, 1.05, 0.15], [1.05, 1.11, 0.05], [90.0, 0, 0],
         [np.nan, 0, 0], [-3.0, 2.0, 0.5]],
        dtype=np.float32,
    )  # fmt: skip
    pipeline = Pipeline(PipelineConfig(featnet_weights=untrained_weights))
    cloud, rows = pipeline.preprocess(points)
    assert cloud.shape == (2, 3) and rows.tolist() == [5, 2]  # x-major cell order; 2 is nearest
    np.testing.assert_allclose(cloud[1], points[:3].mean(0), atol=1e-6)
    np.testing.assert_allclose(cloud[0], points[5])


def test_shipped_featnet_registers_a_yawed_kitti_pair(shipped_pipeline):
    # Pair (0, 1) with its source turned by 229 deg (yaw seed 0): an untrained network and the
    # orientation-free stage-1 checkpoint both fail here (RTE > 10 m); trained weights must not.
    pair = load_pairs(shared_data('kitti00'), yaw_seed=0)[0]
    assert abs(np.degrees(pair.yaw_rad) - 229) < 1
    target = shipped_pipeline.run(pair.target)
    source = shipped_pipeline.run(pair.source)
    result = register(source.xyz, source.descriptor, target.xyz, target.descriptor,
                      RansacConfig())  # fmt: skip
    errors = pose_errors(result.transform, pair.T_target_source)
    assert errors.rte_m <= 2.0 and errors.rre_deg <= 5.0, errors


# -- evaluation on real pairs ---------------------------------------------------------------


def test_load_pairs_rotates_the_source_and_updates_the_truth():
    data = shared_data('kitti00')
    pair = load_pairs(data, yaw_seed=3)[0]
    original, _ = read_bin(data / f'{pair.j:06d}.bin', 'kitti')
    truth = read_pairs(data / 'pairs_refined.txt')[0].T_i_j
    assert not np.allclose(pair.source[:10], original[:10])
    np.testing.assert_allclose(
        transform_points(pair.source[:100], pair.T_target_source),
        transform_points(original[:100], truth),
        atol=1e-4,
    )


def test_evaluate_returns_the_documented_shape(untrained_weights):
    data = shared_data('kitti00')
    config = EvaluationConfig(
        data=str(data),
        methods=('random', 'random+fpfh'),
        num_keypoints=(64,),
        max_pairs=1,
        pipeline=PipelineConfig(featnet_weights=untrained_weights, voxel_size=0.6),  # fast
    )
    results = evaluate(config, progress=False)
    assert results['pairs'] == 1 and set(results['detectors']) == {'random', 'random+fpfh'}
    entry = results['detectors']['random']['64']
    assert 0 <= entry['matching_score_1m'] <= 1 and 0 <= entry['repeatability_0.5m'] <= 1
    assert len(entry['matching_curve']) == 100 and entry['matching_curve'][1.0] == pytest.approx(
        entry['matching_score_1m']
    )
    assert set(entry['registration']) >= {'success_rate', 'rte_m', 'rre_deg', 'iterations_mean',
                                          'inlier_ratio_mean'}  # fmt: skip
    assert set(entry['time_ms']) == {'detect', 'describe', 'ransac'}
    assert '| random+fpfh | 64 |' in format_table(results)
