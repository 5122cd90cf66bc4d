"""Training: losses, self-supervised triplets, and a 2-step run that checkpoints and resumes."""

import argparse
import json
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from conftest import shared_data

from skd_ros.nn.featnet import FeatNet, FeatNetConfig
from skd_ros.sim import PairSampler, SamplerConfig
from skd_ros.tools.train import main as train_main
from skd_ros.train.checkpoint import load_checkpoint
from skd_ros.train.data import (
    HELD_OUT_SENSORS,
    HELD_OUT_WORLDS,
    SIM_SOURCES,
    DataError,
    PairConfig,
    TripletSampler,
    load_real_scans,
    sim_samplers,
    sim_validation_samplers,
)
from skd_ros.train.featnet_loop import FeatNetTrainConfig, TrainError, freeze_batch_norm
from skd_ros.train.losses import (
    correspondence_nce,
    orientation_equivariance,
    weighted_triplet_loss,
)

TINY = PairConfig(support_points=2048, sample_points=1024, num_clusters=64)


def test_weighted_triplet_loss_by_hand():
    anchor = torch.eye(4).unsqueeze(0)  # 4 keypoints, 4-D unit descriptors
    positive = anchor.clone()
    negative = F.normalize(torch.ones(1, 4, 4), dim=-1)  # squared distance 2 - 2 * 0.5 = 1
    out = weighted_triplet_loss(anchor, positive, negative, None, margin=0.2)
    assert torch.isclose(out['d_pos'], torch.tensor(0.0), atol=1e-6)
    assert torch.isclose(out['d_neg'], torch.tensor(1.0), atol=1e-5)
    assert torch.isclose(out['triplet'], torch.tensor(0.0), atol=1e-6)  # max(0, 0 - 1 + 0.2)
    far = -anchor  # keypoint 0 has its twin (d+ = 0); the others' nearest is e0 (d+ = 2)
    far[0, 0] = anchor[0, 0]
    uniform = weighted_triplet_loss(anchor, far, negative, None, 0.2)['triplet']
    focused = weighted_triplet_loss(anchor, far, negative, torch.tensor([[1e6, 1, 1, 1.0]]), 0.2)
    assert torch.isclose(uniform, torch.tensor(0.7), atol=1e-5)  # 1.5 - 1 + 0.2
    assert torch.isclose(focused['triplet'], torch.tensor(0.0), atol=1e-5)  # attention on 0


def test_correspondence_nce_prefers_matching_rows():
    desc = F.normalize(torch.randn(1, 16, 8, generator=torch.Generator().manual_seed(0)), dim=-1)
    good = correspondence_nce(desc, desc, temperature=0.05)
    bad = correspondence_nce(desc, desc.roll(1, dims=1), temperature=0.05)
    assert good < bad


def test_orientation_equivariance_is_zero_only_for_orientations_that_turn_with_the_yaw():
    theta = torch.rand(2, 16, generator=torch.Generator().manual_seed(0)) * 6.28
    anchor = torch.stack([theta.cos(), theta.sin()], dim=-1)
    yaw = torch.tensor([0.7, -2.0])
    rotation = torch.eye(3).repeat(2, 1, 1)
    rotation[:, 0, 0], rotation[:, 0, 1] = yaw.cos(), -yaw.sin()
    rotation[:, 1, 0], rotation[:, 1, 1] = yaw.sin(), yaw.cos()
    turned = theta + yaw[:, None]
    positive = torch.stack([turned.cos(), turned.sin()], dim=-1)
    assert orientation_equivariance(anchor, positive, rotation) < 1e-6
    assert orientation_equivariance(anchor, anchor, rotation) > 0.1  # does not turn
    against = torch.stack([(theta - yaw[:, None]).cos(), (theta - yaw[:, None]).sin()], -1)
    assert orientation_equivariance(anchor, against, rotation) > 0.1  # turns the wrong way


def test_triplet_sampler_pose_maps_anchor_onto_positive():
    scans = load_real_scans(shared_data('real_scans'))
    sampler = TripletSampler(scans, replace(TINY, random_yaw=True), seed=3)
    b = sampler.batch(2)
    assert b['anchor_support'].shape == (2, 2048, 3) and b['anchor_centers'].shape == (2, 64, 3)
    warped = b['anchor_centers'] @ b['R'].transpose(1, 2) + b['t'].unsqueeze(1)
    nearest = torch.cdist(warped, b['positive_support']).amin(dim=2)
    negative = torch.cdist(b['anchor_centers'], b['negative_support']).amin(dim=2)
    assert nearest.median() < 0.5 and nearest.median() < negative.median()


def test_simulated_triplets_pose_maps_anchor_keypoints_into_the_other_sweep():
    sim = PairSampler(SamplerConfig(seed=5, n_worlds=1, azimuth_steps=1024))
    sampler = TripletSampler({}, replace(TINY, random_yaw=True, sim_fraction=1.0), 4, [sim])
    b = sampler.batch(2)
    assert b['positive_support'].shape == (2, 2048, 3) and b['R'].shape == (2, 3, 3)
    warped = b['anchor_centers'] @ b['R'].transpose(1, 2) + b['t'].unsqueeze(1)
    nearest = torch.cdist(warped, b['positive_support']).amin(dim=2)
    unwarped = torch.cdist(b['anchor_centers'], b['positive_support']).amin(dim=2)
    # Two different sweeps (<= 5 m apart, random yaw): the exact pose puts the keypoints on
    # the other sweep's surfaces; a wrong one (here: none) leaves them metres away.
    assert nearest.median() < 0.5 and unwarped.median() > 2 * nearest.median()
    with pytest.raises(DataError, match='simulated'):
        TripletSampler({}, replace(TINY, sim_fraction=0.5), 0)


def test_training_streams_never_use_the_held_out_sensors_or_worlds():
    for name, sources in SIM_SOURCES.items():
        used = {(s.sensor, s.world) for s in sources}
        assert not {sensor for sensor, _ in used} & set(HELD_OUT_SENSORS), name
        assert not {world for _, world in used} & set(HELD_OUT_WORLDS), name
    zoo = SIM_SOURCES['zoo']
    assert len({s.sensor for s in zoo}) >= 5 and len({s.rig for s in zoo}) == 3
    train_seeds = {s.config.seed for s in sim_samplers('zoo')}
    assert not train_seeds & {s.config.seed for s in sim_validation_samplers('zoo')}
    with pytest.raises(DataError, match='unknown simulated sources'):
        sim_samplers('everything')


def test_sparse_simulated_sensor_gives_full_size_triplets():
    # a rosette sensor has fewer voxels in the crop than sample_points: drawn with replacement
    livox = next(s for s in SIM_SOURCES['zoo'] if s.sensor == 'livox')
    config = replace(TINY, sample_points=8192, support_points=8192, sim_fraction=1.0)
    batch = TripletSampler({}, config, 1, [livox.sampler()]).batch(1)
    assert batch['anchor_support'].shape == (1, 8192, 3)
    assert batch['anchor_centers'].shape == (1, 64, 3)
    # a cloud below num_clusters is drawn again; a stream that never gives one is an error
    never = replace(config, num_clusters=200_000, sample_points=200_000, support_points=200_000)
    with pytest.raises(DataError, match='too sparse'):
        TripletSampler({}, never, 1, [livox.sampler()]).sample()


def test_config_validation():
    with pytest.raises(TrainError, match='device'):
        FeatNetTrainConfig(device='tpu')
    with pytest.raises(TrainError, match='batch_size'):
        FeatNetTrainConfig(batch_size=0)
    with pytest.raises(ValueError, match='keep_fraction'):
        PairConfig(keep_fraction=0.0)
    with pytest.raises(ValueError, match='sim_fraction'):
        PairConfig(sim_fraction=1.5)
    with pytest.raises(TrainError, match='sim_sources'):
        FeatNetTrainConfig(sim_sources='mars')
    with pytest.raises(TrainError, match='describe_samples'):
        FeatNetTrainConfig(describe_samples=32)
    with pytest.raises(TrainError, match='positive_jitter_m'):
        FeatNetTrainConfig(positive_jitter_m=-0.1)


def test_frozen_batch_norm_keeps_its_statistics_while_the_weights_learn():
    net = FeatNet()
    net.train()
    pts = torch.rand(1, 300, 3) * 10
    with torch.no_grad():
        net(pts, pts[:, :32])  # statistics other than the initial ones
    before = {k: v.clone() for k, v in net.state_dict().items()}
    freeze_batch_norm(net)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    net(pts, pts[:, :32])['descriptor'].sum().backward()
    opt.step()
    after = net.state_dict()
    stats = [k for k in before if 'running' in k or 'num_batches' in k]
    assert stats and all(torch.equal(before[k], after[k]) for k in stats)
    assert not torch.equal(before['desc_out.bn.weight'], after['desc_out.bn.weight'])
    with pytest.raises(TrainError, match='init-weights'):
        FeatNetTrainConfig(freeze_bn=True)


def test_two_step_training_writes_a_resumable_checkpoint(tmp_path):
    root = shared_data('real_scans')
    out = tmp_path / 'run'
    args = [
        'featnet',
        '--data-root',
        str(root),
        '--out',
        str(out),
        '--max-steps',
        '2',
        '--stage1-steps',
        '1',
        '--batch-size',
        '1',
        '--val-every',
        '2',
        '--val-triplets',
        '1',
        '--support-points',
        '2048',
        '--sample-points',
        '1024',
        '--num-clusters',
        '64',
        '--threads',
        '1',
        '--corr-weight',
        '1.0',
    ]
    train_main(args)
    rows = [json.loads(line) for line in (out / 'log.jsonl').read_text().splitlines()]
    assert [r['step'] for r in rows] == [1, 2] and [r['stage'] for r in rows] == [1, 2]
    assert all(torch.isfinite(torch.tensor(r['loss'])) for r in rows)
    assert 0.0 <= rows[-1]['val_match_1m'] <= 1.0
    assert load_checkpoint(out / 'checkpoint.pt')['step'] == 2  # plain data: weights_only
    FeatNet.load(out / 'featnet.pt')
    assert FeatNet.load(out / 'featnet_best.pt').training is False  # the validated step's weights
    train_main([*args[:6], '3', *args[7:], '--resume', str(out)])
    rows = [json.loads(line) for line in (out / 'log.jsonl').read_text().splitlines()]
    assert [r['step'] for r in rows] == [1, 2, 3]
    assert load_checkpoint(out / 'checkpoint.pt')['step'] == 3


def test_self_consistency_of_a_scan_with_itself_is_perfect_and_a_yaw_costs(tmp_path):
    from skd_ros.pipeline import Pipeline, PipelineConfig
    from skd_ros.sim.config import SequenceConfig
    from skd_ros.sim.sequence import Sequence
    from skd_ros.train.validate import self_consistency

    torch.manual_seed(0)
    FeatNet().save(tmp_path / 'untrained.pt')
    config = PipelineConfig(
        detector='featnet',
        num_keypoints=64,
        num_candidates=1024,
        featnet_weights=str(tmp_path / 'untrained.pt'),
    )
    pipeline = Pipeline(config)
    points = next(iter(Sequence(SequenceConfig(seed=0, n_scans=1, azimuth_steps=512)))).scan.xyz
    assert self_consistency(pipeline, points, 0.0, (0.0, 0.0, 0.0)) == (1.0, 1.0)
    rep, ms = self_consistency(pipeline, points, 1.1, (0.0, 0.0, 0.0))
    assert 0.0 < rep < 1.0 and 0.0 <= ms < 1.0  # untrained: neither invariant nor useless


def test_each_option_is_a_config_field_read_back_into_the_config():
    """skd_train's options come from the config dataclasses: none given, the defaults come back.

    Given, each lands in its field, nested ones (``pair.sample_points``) and tuples included; a
    bool that defaults to True is cleared by ``--no-<name>``.
    """
    from skd_ros.tools import train
    from skd_ros.train.adapt import AdaptConfig
    from skd_ros.train.context_loop import ContextTrainConfig
    from skd_ros.train.fast_loop import FastTrainConfig
    from skd_ros.train.pair_cache import PairCacheConfig
    from skd_ros.train.skd_loop import SkdTrainConfig

    for config, paths in ((PairCacheConfig(), train.PAIRS),
                          (FeatNetTrainConfig(), train.FEATNET),
                          (ContextTrainConfig(), train.CONTEXT), (SkdTrainConfig(), train.SKD),
                          (FastTrainConfig(), train.FAST)):  # fmt: skip
        parser = argparse.ArgumentParser()
        train.add_options(parser, config, paths, train.MODEL_HELPS)
        assert all(action.help for action in parser._actions), type(config).__name__
        assert train.parsed(config, parser.parse_args([]), paths) == config
    default = AdaptConfig(input='')
    parser = argparse.ArgumentParser()
    train.add_options(parser, default, train.ADAPT)
    argv = ['walk', '--pair-distance', '0.5', '8', '--no-refine', '--sample-points', '512',
            '--poses', 'p.txt', '--max-minutes', '2', '--resume']  # fmt: skip
    got = train.parsed(default, parser.parse_args(argv), train.ADAPT)
    assert got == replace(default, input='walk', pair_distance_m=(0.5, 8.0), refine=False,
                          pair=replace(default.pair, sample_points=512), poses='p.txt',
                          max_minutes=2.0, resume=True)  # fmt: skip
    parser = argparse.ArgumentParser()
    train.add_options(parser, FeatNetTrainConfig(), train.FEATNET, train.MODEL_HELPS)
    got = train.parsed(
        FeatNetTrainConfig(), parser.parse_args(['--num-samples', '128']), train.FEATNET
    )
    assert got.model == replace(FeatNetConfig(), num_samples=128)
    argv = ['--describe-samples', '128', '--positive-jitter-m', '0.2']
    got = train.parsed(FeatNetTrainConfig(), parser.parse_args(argv), train.FEATNET)
    assert (got.describe_samples, got.positive_jitter_m, got.model) == (128, 0.2, FeatNetConfig())
    fast = FastTrainConfig()
    parser = argparse.ArgumentParser()
    train.add_options(parser, fast, train.FAST, train.MODEL_HELPS)
    args = parser.parse_args(['--scales', '1', '2', '--num-pairs', '9'])
    got = train.parsed(fast, args, train.FAST)
    assert got.student.scales == (1.0, 2.0) and got.data.pairs.num_pairs == 9
    assert replace(got, student=fast.student, data=fast.data) == fast
    seeded = train.fast_config(parser.parse_args(['--seed', '3', '--threads', '1']))
    assert seeded.seed == 3 and seeded.data.pairs.threads == 1
    assert seeded.data.pairs.seed == fast.data.pairs.seed, 'every seed distils on the same pairs'


def test_cached_pairs_of_another_seed_go_to_another_folder():
    """The seed draws the cached pairs: a cache of one seed is never read by a run of another."""
    from skd_ros.train.fast_data import FastDataConfig, fast_cache_dir
    from skd_ros.train.skd_data import SkdDataConfig, cache_dir

    assert cache_dir(SkdDataConfig(seed=0)) != cache_dir(SkdDataConfig(seed=1))
    fast = FastDataConfig()
    other = replace(fast, pairs=replace(fast.pairs, seed=1))
    assert fast_cache_dir(fast) != fast_cache_dir(other)
