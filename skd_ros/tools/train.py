"""``skd_train``: train the networks. Sub-commands: ``featnet`` (3DFeat-Net).

The CLI only parses arguments into a config dataclass and calls the training function.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from skd_ros.train.data import PairConfig
from skd_ros.train.featnet_loop import FeatNetTrainConfig, train_featnet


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
    ap.add_argument('--support-points', type=int, default=p.support_points)
    ap.add_argument('--sample-points', type=int, default=p.sample_points)
    ap.add_argument('--num-clusters', type=int, default=p.num_clusters)
    ap.set_defaults(run=_run_featnet)


def _run_featnet(args: argparse.Namespace) -> None:
    pair = replace(
        PairConfig(),
        support_points=args.support_points,
        sample_points=args.sample_points,
        num_clusters=args.num_clusters,
    )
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
        pair=pair,
    )
    out = train_featnet(cfg, resume=args.resume)
    print(f'run folder: {out}')


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``skd_train``."""
    parser = argparse.ArgumentParser(prog='skd_train', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True)
    _add_featnet(sub)
    args = parser.parse_args(argv)
    args.run(args)


if __name__ == '__main__':
    main()
