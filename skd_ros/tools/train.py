"""``skd_train``: train the networks.

Sub-commands: ``featnet`` (3DFeat-Net), ``context`` (SKD context pretraining; builds the cached
SKD pairs first where missing), ``skd`` (SKD end to end), ``fast`` (the ``skd_fast`` student
distilled from SKD) and ``adapt`` (both networks tuned to one unlabelled recording,
``skd_ros.train.adapt``). The CLI only parses arguments into a config
dataclass and calls the training function.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from skd_ros.nn.featnet import PRECISIONS
from skd_ros.nn.skd_fast import FastConfig
from skd_ros.train.adapt import AdaptConfig, run_adapt
from skd_ros.train.context_loop import ContextTrainConfig, train_context
from skd_ros.train.data import SIM_SOURCES, PairConfig
from skd_ros.train.fast_data import FastDataConfig, build_fast_cache
from skd_ros.train.fast_loop import FastTrainConfig, train_fast
from skd_ros.train.featnet_loop import FeatNetTrainConfig, train_featnet
from skd_ros.train.pair_cache import PairCacheConfig, build_pair_cache
from skd_ros.train.skd_data import SkdDataConfig, build_cache
from skd_ros.train.skd_loop import SkdTrainConfig, ablation, train_skd


def _add_pair_args(ap: argparse.ArgumentParser, defaults: PairConfig) -> None:
    """Add the triplet cloud sizes (``PairConfig``) that ``featnet`` and ``adapt`` share."""
    ap.add_argument('--support-points', type=int, default=defaults.support_points)
    ap.add_argument('--sample-points', type=int, default=defaults.sample_points)
    ap.add_argument('--num-clusters', type=int, default=defaults.num_clusters)


def _pair_config(args: argparse.Namespace, sim_fraction: float) -> PairConfig:
    """Return the ``PairConfig`` of the ``_add_pair_args`` options."""
    return PairConfig(
        support_points=args.support_points,
        sample_points=args.sample_points,
        num_clusters=args.num_clusters,
        sim_fraction=sim_fraction,
    )


def _add_pairs(sub: argparse._SubParsersAction) -> None:
    d = PairCacheConfig()
    ap = sub.add_parser('pairs', help='render simulated training pairs once, for featnet')
    ap.add_argument('out', help='cache folder (resumable; a larger --pairs-per-source extends it)')
    ap.add_argument('--sources', choices=sorted(SIM_SOURCES), default=d.sources)
    ap.add_argument('--pairs-per-source', type=int, default=d.pairs_per_source)
    ap.add_argument('--positive-max-m', type=float, default=d.positive_max_m)
    ap.add_argument('--crop-radius-m', type=float, default=d.crop_radius_m)
    ap.add_argument('--voxel-m', type=float, default=d.voxel_m)
    ap.set_defaults(run=_run_pairs)


def _run_pairs(args: argparse.Namespace) -> None:
    cfg = PairCacheConfig(
        sources=args.sources,
        pairs_per_source=args.pairs_per_source,
        positive_max_m=args.positive_max_m,
        crop_radius_m=args.crop_radius_m,
        voxel_m=args.voxel_m,
    )
    print(f'pair cache: {build_pair_cache(args.out, cfg)}')


def _add_featnet(sub: argparse._SubParsersAction) -> None:
    d, p = FeatNetTrainConfig(), PairConfig()
    ap = sub.add_parser('featnet', help='train 3DFeat-Net (two stages, weighted triplet loss)')
    ap.add_argument('--data-root', default=d.data_root, help='folder with manifest.tsv')
    ap.add_argument('--out', default=d.out, help='run folder (default runs/featnet/<time>)')
    ap.add_argument('--resume', default=None, help='run folder or checkpoint.pt to continue')
    ap.add_argument('--seed', type=int, default=d.seed)
    ap.add_argument('--device', choices=('cpu', 'cuda'), default=d.device)
    ap.add_argument('--threads', type=int, default=d.threads, help='torch CPU threads')
    ap.add_argument('--batch-size', type=int, default=d.batch_size)
    ap.add_argument('--lr', type=float, default=d.lr)
    ap.add_argument('--stage1-steps', type=int, default=d.stage1_steps)
    ap.add_argument('--max-steps', type=int, default=d.max_steps)
    ap.add_argument('--max-minutes', type=float, default=d.max_minutes)
    ap.add_argument('--checkpoint-minutes', type=float, default=d.checkpoint_minutes)
    ap.add_argument('--val-every', type=int, default=d.val_every)
    ap.add_argument('--val-triplets', type=int, default=d.val_triplets)
    ap.add_argument('--margin', type=float, default=d.margin)
    ap.add_argument(
        '--corr-weight',
        type=float,
        default=d.corr_weight,
        help='weight of the InfoNCE term on known correspondences (0: paper loss)',
    )
    ap.add_argument(
        '--orient-weight',
        type=float,
        default=d.orient_weight,
        help='weight of the orientation-equivariance term (stage 2; 0: paper loss)',
    )
    _add_pair_args(ap, p)
    ap.add_argument(
        '--sim-fraction',
        type=float,
        default=p.sim_fraction,
        help='share of triplets from simulated pairs (skd_ros.sim), the rest from real scans',
    )
    ap.add_argument(
        '--sim-sources',
        choices=sorted(SIM_SOURCES),
        default=d.sim_sources,
        help='simulated sensors/rigs/worlds to train on (skd_ros.train.data.SIM_SOURCES)',
    )
    ap.add_argument(
        '--init-weights', default=d.init_weights, help='featnet.pt to fine-tune from (new run)'
    )
    ap.add_argument(
        '--pair-cache', default=d.pair_cache, help='simulated pairs from `skd_train pairs` DIR'
    )
    ap.add_argument(
        '--precision',
        choices=PRECISIONS,
        default=d.precision,
        help='autocast of forward/backward (auto: bf16 where the CPU multiplies it natively)',
    )
    ap.set_defaults(run=_run_featnet)


def _run_featnet(args: argparse.Namespace) -> None:
    pair = _pair_config(args, args.sim_fraction)
    cfg = FeatNetTrainConfig(
        data_root=args.data_root,
        out=args.out,
        seed=args.seed,
        device=args.device,
        threads=args.threads,
        batch_size=args.batch_size,
        lr=args.lr,
        stage1_steps=args.stage1_steps,
        max_steps=args.max_steps,
        max_minutes=args.max_minutes,
        checkpoint_minutes=args.checkpoint_minutes,
        val_every=args.val_every,
        val_triplets=args.val_triplets,
        margin=args.margin,
        corr_weight=args.corr_weight,
        orient_weight=args.orient_weight,
        init_weights=args.init_weights,
        sim_sources=args.sim_sources,
        pair_cache=args.pair_cache,
        precision=args.precision,
        pair=pair,
    )
    out = train_featnet(cfg, resume=args.resume)
    print(f'run folder: {out}')


def _add_skd_data(ap: argparse.ArgumentParser) -> None:
    d = SkdDataConfig()
    ap.add_argument('--featnet', default=d.featnet_weights, help='3DFeat-Net weights to use')
    ap.add_argument('--real-root', default=d.real_root, help='folder with manifest.tsv')
    ap.add_argument('--cache', default=d.cache, help='cached pairs root')
    ap.add_argument('--num-pairs', type=int, default=d.num_pairs)
    ap.add_argument('--num-candidates', type=int, default=d.num_candidates)
    ap.add_argument(
        '--sim-sources',
        choices=sorted(SIM_SOURCES),
        default=d.sim_sources,
        help='simulated streams of the odd pairs (skd_ros.train.data.SIM_SOURCES)',
    )
    ap.add_argument('--seed', type=int, default=d.seed)
    ap.add_argument('--threads', type=int, default=d.threads, help='torch CPU threads')
    ap.add_argument('--max-minutes', type=float, default=None)
    ap.add_argument('--resume', action='store_true', help='continue from <out>/checkpoint.pt')


def _data_config(args: argparse.Namespace) -> SkdDataConfig:
    return SkdDataConfig(
        featnet_weights=args.featnet,
        real_root=args.real_root,
        cache=args.cache,
        num_pairs=args.num_pairs,
        num_candidates=args.num_candidates,
        sim_sources=args.sim_sources,
        seed=args.seed,
        threads=args.threads,
    )


def _add_context(sub: argparse._SubParsersAction) -> None:
    d = ContextTrainConfig()
    ap = sub.add_parser('context', help='SKD context network pretraining (and the PCA)')
    _add_skd_data(ap)
    ap.add_argument('--out', default=d.out, help='run folder (context.pt is written there)')
    ap.add_argument('--lr', type=float, default=d.lr)
    ap.add_argument('--max-steps', type=int, default=d.max_steps)
    ap.add_argument('--variance', type=float, default=d.variance, help='PCA variance kept')
    ap.set_defaults(run=_run_context)


def _run_context(args: argparse.Namespace) -> None:
    data = _data_config(args)
    build_cache(data)
    d = ContextTrainConfig()
    cfg = ContextTrainConfig(
        out=args.out,
        data=data,
        variance=args.variance,
        lr=args.lr,
        max_steps=args.max_steps,
        max_minutes=d.max_minutes if args.max_minutes is None else args.max_minutes,
        seed=args.seed,
        threads=args.threads,
    )
    print(f'run folder: {train_context(cfg, resume=args.resume)}')


def _add_skd(sub: argparse._SubParsersAction) -> None:
    d = SkdTrainConfig()
    ap = sub.add_parser('skd', help='train SKD (Phi + context) end to end on the cached pairs')
    _add_skd_data(ap)
    ap.add_argument('--context', default=d.context, help='context.pt of skd_train context')
    ap.add_argument('--out', default=d.out, help='run folder (skd.pt is written there)')
    ap.add_argument('--layer', type=int, default=d.layer, help='saliency layer, 0: auto')
    ap.add_argument('--inputs', default='sdc', help='ablation: letters of s(aliency) d c')
    ap.add_argument('--no-mutual', action='store_true', help='labels without the mutual check')
    ap.add_argument('--lr', type=float, default=d.lr)
    ap.add_argument('--context-lr', type=float, default=d.context_lr)
    ap.add_argument('--max-steps', type=int, default=d.max_steps)
    ap.add_argument('--val-every', type=int, default=d.val_every)
    ap.set_defaults(run=_run_skd)


def _run_skd(args: argparse.Namespace) -> None:
    d = SkdTrainConfig()
    cfg = SkdTrainConfig(
        context=args.context,
        out=args.out,
        data=_data_config(args),
        layer=args.layer,
        mutual=not args.no_mutual,
        lr=args.lr,
        context_lr=args.context_lr,
        max_steps=args.max_steps,
        max_minutes=d.max_minutes if args.max_minutes is None else args.max_minutes,
        val_every=args.val_every,
        seed=args.seed,
        threads=args.threads,
    )
    print(f'run folder: {train_skd(ablation(cfg, args.inputs), resume=args.resume)}')


def _add_fast(sub: argparse._SubParsersAction) -> None:
    d = FastTrainConfig()
    ap = sub.add_parser(
        'fast', help='distil the skd_fast student from SKD (builds its cached pairs first)'
    )
    _add_skd_data(ap)
    pairs = d.data.pairs
    ap.set_defaults(cache=d.data.cache, sim_sources=pairs.sim_sources, num_pairs=pairs.num_pairs)
    ap.add_argument('--skd-weights', default=d.data.skd_weights, help='the teacher SKD weights')
    ap.add_argument('--out', default=d.out, help='run folder (skd_fast.pt is written there)')
    ap.add_argument('--lr', type=float, default=d.lr)
    ap.add_argument('--batch', type=int, default=d.batch, help='candidates per step')
    ap.add_argument(
        '--label-weight', type=float, default=d.label_weight, help="weight of SKD's own labels"
    )
    ap.add_argument('--max-steps', type=int, default=d.max_steps)
    ap.add_argument('--val-every', type=int, default=d.val_every)
    ap.add_argument(
        '--scales', type=float, nargs='+', default=d.student.scales, help='feature scales, m'
    )
    ap.add_argument('--hidden', type=int, default=d.student.hidden, help='MLP width')
    ap.set_defaults(run=_run_fast)


def _run_fast(args: argparse.Namespace) -> None:
    d = FastTrainConfig()
    data = FastDataConfig(skd_weights=args.skd_weights, pairs=_data_config(args), cache=args.cache)
    build_fast_cache(data)
    cfg = FastTrainConfig(
        out=args.out,
        data=data,
        lr=args.lr,
        batch=args.batch,
        label_weight=args.label_weight,
        max_steps=args.max_steps,
        max_minutes=d.max_minutes if args.max_minutes is None else args.max_minutes,
        val_every=args.val_every,
        student=FastConfig(scales=tuple(args.scales), hidden=args.hidden),
        seed=args.seed,
        threads=args.threads,
    )
    print(f'run folder: {train_fast(cfg, resume=args.resume)}')


def _add_adapt(sub: argparse._SubParsersAction) -> None:
    d = AdaptConfig(input='')
    p = d.pair
    ap = sub.add_parser(
        'adapt',
        help='tune 3DFeat-Net and SKD to your sensor from one unlabelled recording',
        description='Estimate the poses with KISS-ICP (or take them from --poses), fine-tune the '
        'shipped 3DFeat-Net on scan pairs 1-10 m apart, retrain SKD for it and report shipped vs '
        'adapted weights on the held-out last 20 % of the recording (those poses as the '
        'reference).',
    )
    ap.add_argument('input', help='rosbag2 folder, .mcap, .db3, ROS 1 .bag or KITTI-style folder')
    ap.add_argument('--topic', default=None, help='PointCloud2 topic (default: the only one)')
    ap.add_argument(
        '--poses',
        default=d.poses,
        metavar='FILE',
        help='use these poses instead of KISS-ICP (KITTI format, sensor frame, one row-major 3x4 '
        'per scan of INPUT, e.g. the poses.txt of skd_simulate --format kitti), to see what the '
        'odometry costs; the same pose check drops scans',
    )
    ap.add_argument('--out', default=d.out, help='output folder (default runs/adapt/<input>)')
    ap.add_argument(
        '--max-minutes',
        type=float,
        default=d.max_minutes,
        help='training budget, split between the stages',
    )
    ap.add_argument('--device', choices=('cpu', 'cuda'), default=d.device)
    ap.add_argument('--resume', action='store_true', help='continue an interrupted run')
    ap.add_argument('--force', action='store_true', help='replace an existing output folder')
    ap.add_argument('--seed', type=int, default=d.seed)
    ap.add_argument('--threads', type=int, default=d.threads, help='torch CPU threads')
    ap.add_argument('--checkpoint-minutes', type=float, default=d.checkpoint_minutes)
    ap.add_argument('--min-scans', type=int, default=d.min_scans)
    ap.add_argument(
        '--pair-distance',
        type=float,
        nargs=2,
        default=d.pair_distance_m,
        metavar=('MIN_M', 'MAX_M'),
        help='distance of the scans of a pair',
    )
    ap.add_argument('--max-eval-pairs', type=int, default=d.max_eval_pairs)
    ap.add_argument(
        '--val-fraction',
        type=float,
        default=d.val_fraction,
        help='share of the time just before the held-out tail that validates (never trained on)',
    )
    ap.add_argument('--featnet-steps', type=int, default=d.featnet_steps, help='step cap')
    ap.add_argument('--skd-steps', type=int, default=d.skd_steps, help='step cap')
    ap.add_argument(
        '--rehearsal',
        type=float,
        default=d.rehearsal,
        help="share of training draws from the shipped weights' simulated streams (forgetting)",
    )
    ap.add_argument(
        '--skd-angular-deg',
        type=float,
        default=d.skd_angular_deg,
        help="SKD's targets: a match also within range x tan(this) of its place (0: 1 m only)",
    )
    ap.add_argument('--fast-steps', type=int, default=d.fast_steps, help='step cap (skd_fast)')
    ap.add_argument(
        '--guard-pairs',
        type=int,
        default=d.guard_pairs,
        help='simulated pairs (never trained on) a tuned model must not score worse on',
    )
    ap.add_argument(
        '--forget-tolerance',
        type=float,
        default=d.forget_tolerance,
        help='the most a tuned model may lose on the guard pairs vs the shipped (0.05: 5%%)',
    )
    ap.add_argument(
        '--no-refine',
        dest='refine',
        action='store_false',
        help="take the pairs' transforms from the poses as they are, no ICP (exact poses)",
    )
    ap.add_argument('--num-candidates', type=int, default=d.num_candidates)
    ap.add_argument('--num-keypoints', type=int, default=d.num_keypoints, help='K of the report')
    _add_pair_args(ap, p)
    ap.set_defaults(run=_run_adapt)


def _run_adapt(args: argparse.Namespace) -> None:
    pair = _pair_config(args, sim_fraction=1.0)
    cfg = AdaptConfig(
        input=args.input,
        topic=args.topic,
        poses=args.poses,
        out=args.out,
        max_minutes=args.max_minutes,
        device=args.device,
        resume=args.resume,
        force=args.force,
        seed=args.seed,
        threads=args.threads,
        checkpoint_minutes=args.checkpoint_minutes,
        min_scans=args.min_scans,
        pair_distance_m=tuple(args.pair_distance),
        max_eval_pairs=args.max_eval_pairs,
        val_fraction=args.val_fraction,
        featnet_steps=args.featnet_steps,
        skd_steps=args.skd_steps,
        skd_angular_deg=args.skd_angular_deg,
        fast_steps=args.fast_steps,
        rehearsal=args.rehearsal,
        guard_pairs=args.guard_pairs,
        forget_tolerance=args.forget_tolerance,
        refine=args.refine,
        num_candidates=args.num_candidates,
        num_keypoints=args.num_keypoints,
        pair=pair,
        command=shlex.join(['skd_train', *args.argv]),
    )
    try:
        out = run_adapt(cfg)
    except KeyboardInterrupt:
        sys.exit(
            f'skd_train adapt: interrupted; the checkpoints in {cfg.work_dir} are kept, '
            'continue with --resume'
        )
    except (ValueError, OSError) as exc:  # AdaptError, DatasetError, TrainError, disk full
        sys.exit(f'skd_train adapt: error: {exc}')
    print(f'adapted weights, report and model card: {out}')


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``skd_train``."""
    parser = argparse.ArgumentParser(prog='skd_train', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True)
    _add_pairs(sub)
    _add_featnet(sub)
    _add_context(sub)
    _add_skd(sub)
    _add_fast(sub)
    _add_adapt(sub)
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv)
    args.argv = argv
    args.run(args)


if __name__ == '__main__':
    main()
