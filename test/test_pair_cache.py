"""The simulated-pair cache: rendered once, read back as the sampler's pairs, extended, refused."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import shared_data

from skd_ros.nn.ops import voxel_downsample
from skd_ros.train.data import SIM_SOURCES, DataError, PairConfig, TripletSampler
from skd_ros.train.featnet_loop import FeatNetTrainConfig, TrainError, train_featnet
from skd_ros.train.pair_cache import CachedPairs, PairCacheConfig, build_pair_cache

TINY = PairConfig(support_points=2048, sample_points=1024, num_clusters=64)
WIDE = PairCacheConfig(sources='streets', pairs_per_source=1, positive_max_m=30.0)


@pytest.fixture(scope='module')
def cache(tmp_path_factory):
    return build_pair_cache(tmp_path_factory.mktemp('pairs'), WIDE)


def test_cached_pairs_are_the_samplers_pairs_cropped_and_voxelised(cache):
    pairs = CachedPairs(cache)
    assert len(pairs) == len(SIM_SOURCES['streets'])
    live = SIM_SOURCES['streets'][1].sampler(positive_max_m=30.0).pair(0)
    read = pairs.pair(1)  # files sort by source, then index: source 1's pair 0
    np.testing.assert_array_equal(read.T_target_source, live.T_target_source)
    assert read.distance_m == live.distance_m and read.world_seed == live.world_seed
    near = live.target[np.hypot(live.target[:, 0], live.target[:, 1]) <= WIDE.crop_radius_m]
    np.testing.assert_array_equal(read.target, voxel_downsample(near, WIDE.voxel_m)[0])
    assert pairs.pair(1 + len(pairs)).distance_m == read.distance_m  # indices wrap around


def test_wide_positives_reach_beyond_the_live_samplers_5_m():
    far = [
        SIM_SOURCES['streets'][0].sampler(positive_max_m=30.0).pair(i).distance_m for i in range(6)
    ]
    assert max(far) > 5.0 and max(far) <= 30.0
    forest = next(s for s in SIM_SOURCES['zoo'] if s.world == 'forest')
    assert forest.sampler(positive_max_m=30.0).config.positive_max_m == forest.negative_min_m


def test_a_triplet_from_the_cache_maps_anchor_keypoints_onto_the_other_sweep(cache):
    dense = replace(TINY, support_points=16384, random_yaw=True, sim_fraction=1.0)
    sampler = TripletSampler({}, dense, 4, [CachedPairs(cache)])
    b = sampler.batch(2)
    warped = b['anchor_centers'] @ b['R'].transpose(1, 2) + b['t'].unsqueeze(1)
    nearest = torch.cdist(warped, b['positive_support']).amin(dim=2)
    unwarped = torch.cdist(b['anchor_centers'], b['positive_support']).amin(dim=2)
    assert nearest.median() < 0.2 and unwarped.median() > 2 * nearest.median()


def test_a_larger_cache_extends_and_another_configuration_is_refused(cache, tmp_path):
    before = {p.name: p.stat().st_mtime_ns for p in cache.glob('*.npz')}
    folder = tmp_path / 'copy'
    folder.mkdir()
    for name in before:  # extend a copy: the module's cache stays as the other tests expect
        (folder / name).write_bytes((cache / name).read_bytes())
    (folder / 'cache.json').write_text((cache / 'cache.json').read_text())
    build_pair_cache(folder, replace(WIDE, sources='streets', pairs_per_source=2))
    assert len(CachedPairs(folder)) == 2 * len(before)
    assert json.loads((folder / 'cache.json').read_text())['pairs_per_source'] == 2
    with pytest.raises(DataError, match='another configuration'):
        build_pair_cache(folder, replace(WIDE, positive_max_m=10.0))


def test_missing_empty_and_corrupt_caches_are_refused(cache, tmp_path):
    with pytest.raises(DataError, match='no cache.json'):
        CachedPairs(tmp_path)
    (tmp_path / 'cache.json').write_text((cache / 'cache.json').read_text())
    with pytest.raises(DataError, match='no pairs'):
        CachedPairs(tmp_path)
    (tmp_path / '00_00000.npz').write_bytes(b'not a zip archive')
    with pytest.raises(DataError, match='unreadable cached pair'):
        CachedPairs(tmp_path).pair(0)
    with pytest.raises(DataError, match='pairs_per_source'):
        PairCacheConfig(pairs_per_source=0)


def test_featnet_trains_from_the_cache_and_refuses_a_cache_of_other_sources(cache, tmp_path):
    cfg = FeatNetTrainConfig(
        data_root=str(shared_data('real_scans')),
        out=str(tmp_path / 'run'),
        max_steps=1,
        stage1_steps=0,
        batch_size=1,
        val_triplets=1,
        threads=1,
        sim_sources='streets',
        pair_cache=str(cache),
        precision='bf16',
        pair=replace(TINY, sim_fraction=1.0),
    )
    out = train_featnet(cfg)
    row = json.loads((out / 'log.jsonl').read_text().splitlines()[-1])
    assert np.isfinite(row['loss']) and 0.0 <= row['val_sim_match_1m'] <= 1.0
    with pytest.raises(TrainError, match='holds sim_sources'):
        train_featnet(replace(cfg, sim_sources='zoo', out=str(tmp_path / 'other')))
    with pytest.raises(TrainError, match='precision'):
        replace(cfg, precision='fp8')
