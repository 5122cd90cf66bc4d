"""``skd_train``: train the networks.

Sub-commands: ``pairs`` (simulated pairs rendered once, for featnet), ``featnet`` (3DFeat-Net),
``context`` (SKD context pretraining; builds the cached SKD pairs first where missing), ``skd``
(SKD end to end), ``fast`` (the ``skd_fast`` student distilled from SKD) and ``adapt`` (both
networks tuned to one unlabelled recording, ``skd_ros.train.adapt``).

Each option is a field of a config dataclass (its name, type, default and help:
``add_options``); the CLI parses them back into the dataclass (``parsed``) and calls the
training function.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import types
import typing
from dataclasses import fields, replace
from typing import Any

from skd_ros.train.adapt import AdaptConfig, run_adapt
from skd_ros.train.context_loop import ContextTrainConfig, train_context
from skd_ros.train.fast_data import build_fast_cache
from skd_ros.train.fast_loop import FastTrainConfig, train_fast
from skd_ros.train.featnet_loop import FeatNetTrainConfig, train_featnet
from skd_ros.train.pair_cache import PairCacheConfig, build_pair_cache
from skd_ros.train.skd_data import SkdDataConfig, build_cache
from skd_ros.train.skd_loop import SkdTrainConfig, ablation, train_skd

# the cached SKD pairs' options of context, skd and fast (fast: under its FastDataConfig)
SKD_DATA = ('featnet_weights', 'real_root', 'cache', 'num_pairs', 'num_candidates', 'sim_sources')
PAIR_SIZES = ('pair.support_points', 'pair.sample_points', 'pair.num_clusters')


def add_options(
    ap: argparse.ArgumentParser,
    config: Any,
    paths: typing.Iterable[str],
    helps: dict[str, str] | None = None,
) -> None:
    """Add one option per field path of the dataclass ``config`` (``'pair.sample_points'``).

    Flag ``--field-name`` (or the field's ``metadata['flag']``; a positional argument where
    ``metadata['positional']``), type from the annotation (a tuple: that many values, ``...``:
    one or more; a bool: ``--name`` sets it, ``--no-name`` clears one that defaults to True),
    default ``config``'s value, help ``metadata['help']`` (or ``helps[path]`` for a dataclass
    outside ``skd_ros.train``), ``choices`` and ``metavar`` from the metadata. The value lands
    in ``args.<path>``, where ``parsed`` reads it.
    """
    for path in paths:
        owner, name = _owner(config, path)
        spec = next(f for f in fields(owner) if f.name == name)
        meta = spec.metadata
        text = (helps or {}).get(path) or meta.get('help')
        if not text:
            raise TypeError(f'{type(owner).__name__}.{name}: no help in the field metadata')
        kwargs: dict[str, Any] = {'help': text.replace('%', '%%')}
        kwargs.update({key: meta[key] for key in ('choices', 'metavar') if key in meta})
        default = getattr(owner, name)
        if meta.get('positional'):
            ap.add_argument(path, **kwargs)
            continue
        hint = typing.get_type_hints(type(owner))[name]
        flag = meta.get('flag', '--' + name.replace('_', '-'))
        if hint is bool:
            action = 'store_false' if default else 'store_true'
            flag = meta.get('flag', '--no-' + name.replace('_', '-')) if default else flag
            ap.add_argument(flag, dest=path, action=action, default=default, **kwargs)
            continue
        kind, nargs = _value_type(hint)
        if nargs is not None:
            kwargs['nargs'] = nargs
        if 'choices' not in kwargs:  # argparse's own metavar, but from the flag, not the dest
            kwargs.setdefault('metavar', flag.lstrip('-').replace('-', '_').upper())
        ap.add_argument(flag, dest=path, type=kind, default=default, **kwargs)


def parsed(config: Any, args: argparse.Namespace, paths: typing.Iterable[str]) -> Any:
    """Return ``config`` with each field path of ``add_options`` set from ``args``."""
    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for path in paths:
        head, _, rest = path.partition('.')
        value = getattr(args, path)
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            top[head] = tuple(value) if isinstance(value, list) else value
    for head, values in nested.items():
        inner = getattr(config, head)
        top[head] = parsed(inner, argparse.Namespace(**values), values)
    return replace(config, **top)


def _owner(config: Any, path: str) -> tuple[Any, str]:
    """Return the dataclass that holds the field ``path`` names, and the field's name."""
    *heads, name = path.split('.')
    for head in heads:
        config = getattr(config, head)
    return config, name


def _value_type(hint: Any) -> tuple[type, int | str | None]:
    """Return the argparse ``type`` and ``nargs`` of an annotation (``str | None``: str)."""
    args = typing.get_args(hint)
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        return _value_type(next(arg for arg in args if arg is not type(None)))
    if typing.get_origin(hint) is tuple:
        return args[0], '+' if Ellipsis in args else len(args)
    return hint, None


def _with_run_seed(data: SkdDataConfig, seed: int, threads: int) -> SkdDataConfig:
    """Draw the cached pairs with the training run's seed and CPU threads."""
    return replace(data, seed=seed, threads=threads)


PAIRS = ('sources', 'pairs_per_source', 'positive_max_m', 'crop_radius_m', 'voxel_m')


def _add_pairs(sub: argparse._SubParsersAction) -> None:
    ap = sub.add_parser('pairs', help='render simulated training pairs once, for featnet')
    ap.add_argument('out', help='cache folder (resumable; a larger --pairs-per-source extends it)')
    add_options(ap, PairCacheConfig(), PAIRS)
    ap.set_defaults(run=_run_pairs)


def _run_pairs(args: argparse.Namespace) -> None:
    cfg = parsed(PairCacheConfig(), args, PAIRS)
    print(f'pair cache: {build_pair_cache(args.out, cfg)}')


# help of the model configs' fields (skd_ros.nn: no option metadata there)
MODEL_HELPS = {
    'model.num_samples': "points sampled from each 2 m ball (3DFeat-Net's 64)",
    'student.scales': 'feature scales, m',
    'student.hidden': 'MLP width',
    'student.relative_count': "log point counts less the scan's median (density-invariant)",
    'student.density_cell': 'each point weighs 1 / its points in a cell of this edge (m; 0: 1)',
}

FEATNET = ('data_root', 'out', 'seed', 'device', 'threads', 'batch_size', 'lr', 'stage1_steps',
           'max_steps', 'max_minutes', 'checkpoint_minutes', 'val_every', 'val_triplets',
           'margin', 'corr_weight', 'orient_weight', *PAIR_SIZES, 'pair.sim_fraction',
           'sim_sources', 'init_weights', 'pair_cache', 'precision', 'freeze_bn',
           'model.num_samples', 'describe_samples', 'positive_jitter_m')  # fmt: skip


def _add_featnet(sub: argparse._SubParsersAction) -> None:
    ap = sub.add_parser('featnet', help='train 3DFeat-Net (two stages, weighted triplet loss)')
    ap.add_argument('--resume', default=None, help='run folder or checkpoint.pt to continue')
    add_options(ap, FeatNetTrainConfig(), FEATNET, MODEL_HELPS)
    ap.set_defaults(run=_run_featnet)


def _run_featnet(args: argparse.Namespace) -> None:
    cfg = parsed(FeatNetTrainConfig(), args, FEATNET)
    print(f'run folder: {train_featnet(cfg, resume=args.resume)}')


CONTEXT = (*(f'data.{name}' for name in SKD_DATA), 'seed', 'threads', 'max_minutes', 'out', 'lr',
           'max_steps', 'variance')  # fmt: skip


def _add_context(sub: argparse._SubParsersAction) -> None:
    ap = sub.add_parser('context', help='SKD context network pretraining (and the PCA)')
    ap.add_argument('--resume', action='store_true', help='continue from <out>/checkpoint.pt')
    add_options(ap, ContextTrainConfig(), CONTEXT)
    ap.set_defaults(run=_run_context)


def _run_context(args: argparse.Namespace) -> None:
    cfg = parsed(ContextTrainConfig(), args, CONTEXT)
    cfg = replace(cfg, data=_with_run_seed(cfg.data, cfg.seed, cfg.threads))
    build_cache(cfg.data)
    print(f'run folder: {train_context(cfg, resume=args.resume)}')


SKD = (*(f'data.{name}' for name in SKD_DATA), 'seed', 'threads', 'max_minutes', 'context', 'out',
       'layer', 'mutual', 'lr', 'context_lr', 'max_steps', 'val_every')  # fmt: skip


def _add_skd(sub: argparse._SubParsersAction) -> None:
    ap = sub.add_parser('skd', help='train SKD (Phi + context) end to end on the cached pairs')
    ap.add_argument('--resume', action='store_true', help='continue from <out>/checkpoint.pt')
    ap.add_argument('--inputs', default='sdc', help='ablation: letters of s(aliency) d c')
    add_options(ap, SkdTrainConfig(), SKD)
    ap.set_defaults(run=_run_skd)


def _run_skd(args: argparse.Namespace) -> None:
    cfg = parsed(SkdTrainConfig(), args, SKD)
    cfg = replace(cfg, data=_with_run_seed(cfg.data, cfg.seed, cfg.threads))
    print(f'run folder: {train_skd(ablation(cfg, args.inputs), resume=args.resume)}')


FAST = (*(f'data.pairs.{name}' for name in SKD_DATA if name != 'cache'), 'data.cache', 'seed',
        'threads', 'max_minutes', 'data.skd_weights', 'out', 'lr', 'batch', 'label_weight',
        'sparse_copies', 'max_steps', 'val_every', 'student.scales', 'student.hidden',
        'student.relative_count', 'student.density_cell')  # fmt: skip


def _add_fast(sub: argparse._SubParsersAction) -> None:
    ap = sub.add_parser(
        'fast', help='distil the skd_fast student from SKD (builds its cached pairs first)'
    )
    ap.add_argument('--resume', action='store_true', help='continue from <out>/checkpoint.pt')
    add_options(ap, FastTrainConfig(), FAST, MODEL_HELPS)
    ap.set_defaults(run=_run_fast)


def fast_config(args: argparse.Namespace) -> FastTrainConfig:
    """Return the run's config: ``--seed`` draws the student's weights and batches only.

    The cache is SKD's pairs at their own seed (its folder names the teacher and that seed),
    so runs of other seeds share it and see the same pairs.
    """
    cfg = parsed(FastTrainConfig(), args, FAST)
    pairs = replace(cfg.data.pairs, threads=cfg.threads)
    return replace(cfg, data=replace(cfg.data, pairs=pairs))


def _run_fast(args: argparse.Namespace) -> None:
    cfg = fast_config(args)
    build_fast_cache(cfg.data)
    print(f'run folder: {train_fast(cfg, resume=args.resume)}')


ADAPT = ('input', 'topic', 'poses', 'out', 'max_minutes', 'device', 'resume', 'force', 'seed',
         'threads', 'checkpoint_minutes', 'min_scans', 'pair_distance_m', 'max_eval_pairs',
         'val_fraction', 'featnet_steps', 'skd_steps', 'rehearsal', 'skd_angular_deg',
         'fast_steps', 'guard_pairs', 'forget_tolerance', 'refine', 'num_candidates',
         'num_keypoints', *PAIR_SIZES)  # fmt: skip


def _add_adapt(sub: argparse._SubParsersAction) -> None:
    ap = sub.add_parser(
        'adapt',
        help='tune 3DFeat-Net and SKD to your sensor from one unlabelled recording',
        description='Estimate the poses with KISS-ICP (or take them from --poses), fine-tune the '
        'shipped 3DFeat-Net on scan pairs 1-10 m apart, retrain SKD for it and report shipped vs '
        'adapted weights on the held-out last 20 % of the recording (those poses as the '
        'reference), all within --max-minutes.',
    )
    add_options(ap, AdaptConfig(input=''), ADAPT)
    ap.set_defaults(run=_run_adapt)


def _run_adapt(args: argparse.Namespace) -> None:
    cfg = parsed(AdaptConfig(input=''), args, ADAPT)
    cfg = replace(cfg, command=shlex.join(['skd_train', *args.argv]))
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
    parser = argparse.ArgumentParser(prog='skd_train', description=__doc__.split('\n\n')[0])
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
