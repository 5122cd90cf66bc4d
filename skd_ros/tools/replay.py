"""skd_replay: evaluate detectors x K on any recorded input with ground truth, offline.

    skd_replay INPUT [--topic T] [--pairs FILE | --gt-topic T | --poses FILE]
        [--pair-mode consecutive|within:M|every:N|distance:MIN:MAX] [--max-pairs N] [--random-yaw]
        [--detectors skd_fast,skd,featnet,random] [--num-keypoints 128,256,512,1024]
        [--device cpu|cuda]
        [--workers N] [--out DIR] [--write-bag OUT.mcap] [--resume RUN_DIR] [--strict]

INPUT: a rosbag2 (folder, .mcap, .db3), a ROS1 .bag, a KITTI-style folder, a 3DFeat-Net folder
of .bin, or a folder of scans with a pairs file. Runs the node's Pipeline for every detector and
K, plus the classical reference (default iss+fpfh: Open3D ISS keypoints, Open3D FPFH, the same
RANSAC) and, with --reference kiss-matcher, KISS-Matcher on the same pairs (registration and
time only: it has no keypoints + descriptors of ours to score). Writes OUT/<timestamp>/
(results.json, summary.md, plots, config.yaml, rows.jsonl) and links OUT/latest to it. An
interrupted run continues with --resume OUT/<timestamp>.
Bad input is one line on stderr and exit code 2. A damaged bag (cut, corrupt chunks) is replayed
from its intact scans with a warning saying how many were read; --strict refuses it (exit 2).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import warnings
from dataclasses import asdict
from pathlib import Path

from skd_ros.datasets import DamagedDataWarning, DatasetError
from skd_ros.detectors import UnknownDetectorError
from skd_ros.evaluation import (
    EvaluationConfig,
    add_pipeline_arguments,
    evaluate_pairs,
    pipeline_from,
)
from skd_ros.kiss import KISS_MATCHER, evaluate_kiss_matcher
from skd_ros.pipeline import ConfigError, PipelineConfig
from skd_ros.registration import PRODUCT_MUTUAL, RansacConfig
from skd_ros.replay_run import (
    FIELD_REFERENCES,
    Loaded,
    ReplayConfig,
    ReplayError,
    RowLog,
    build_pairs,
    link_latest,
    load_config,
    load_rows,
    machine,
    new_run_dir,
    save_config,
    write_keypoint_bag,
)
from skd_ros.report import write_report

EXIT_BAD_INPUT = 2
PROG = 'skd_replay'


def parser() -> argparse.ArgumentParser:
    """Build the command line (see the module docstring)."""
    p = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument('input', nargs='?', help='bag, KITTI/3DFeat-Net folder, or folder of scans')
    p.add_argument('--topic', help='PointCloud2 topic of a bag (default: the only one)')
    truth = p.add_mutually_exclusive_group()
    truth.add_argument('--pairs', help='pairs file: i j + row-major 3x4 T_i_j per line')
    truth.add_argument('--gt-topic', help='pose topic of the bag (Odometry, PoseStamped, ...)')
    truth.add_argument('--poses', help='KITTI-format poses file, sensor frame, one per scan')
    p.add_argument(
        '--pair-mode',
        default='consecutive',
        help='consecutive, within:M, every:N, distance:MIN:MAX (metres)',
    )
    p.add_argument('--random-yaw', action='store_true', help='rotate each source by a random yaw')
    p.add_argument(
        '--detectors', default='skd_fast,skd,featnet,random', help='comma list of detectors'
    )
    p.add_argument('--reference', default='iss+fpfh',
                   help="reference row(s), comma list (e.g. iss+fpfh,kiss-matcher), or "
                        "'none'")  # fmt: skip
    p.add_argument('--num-keypoints', default='128,256,512,1024', help='comma list of K')
    p.add_argument('--workers', type=int, default=1, help='threads over pairs')
    p.add_argument('--seed', type=int, default=0, help='pipeline, RANSAC and yaw seed')
    p.add_argument(
        '--mutual',
        action=argparse.BooleanOptionalAction,
        default=PRODUCT_MUTUAL,
        help="the product row's matching: mutual nearest neighbours (skd_registration's "
        "default) or, --no-mutual, the protocol's",
    )
    p.add_argument(
        '--max-pairs',
        type=int,
        default=None,
        help='at most N pairs (distance mode: spread over the distances)',
    )
    p.add_argument('--voxel-size', type=float, default=PipelineConfig.voxel_size)
    add_pipeline_arguments(p)
    p.add_argument('--out', default='results', help='parent folder of the run folders')
    p.add_argument('--write-bag', help='also write OUT.mcap: clouds + keypoint topics')
    p.add_argument('--resume', help='continue the run in this folder (ignores other options)')
    p.add_argument('--no-progress', action='store_true')
    p.add_argument('--strict', action='store_true', help='refuse a damaged bag (exit 2)')
    return p


def config_from_args(args: argparse.Namespace) -> ReplayConfig:
    """Build and validate the run's config from the parsed arguments."""
    if not args.input:
        raise ReplayError('INPUT is required (or --resume RUN_DIR)')
    reference = [] if args.reference == 'none' else _split(args.reference)
    field_tools = tuple(r for r in reference if r in FIELD_REFERENCES)
    reference = [r for r in reference if r not in FIELD_REFERENCES]
    methods = tuple(dict.fromkeys(_split(args.detectors) + reference))
    try:
        num_keypoints = tuple(int(k) for k in _split(args.num_keypoints))
    except ValueError:
        raise ConfigError(f'--num-keypoints {args.num_keypoints!r}: not a comma list of '
                          'integers') from None  # fmt: skip
    evaluation = EvaluationConfig(
        methods=methods,
        num_keypoints=num_keypoints,
        pipeline=pipeline_from(args, voxel_size=args.voxel_size, seed=args.seed),
        ransac=RansacConfig(seed=args.seed),
        mutual=args.mutual,
        workers=args.workers,
    )
    return ReplayConfig(
        input=args.input,
        topic=args.topic,
        pairs_file=args.pairs,
        gt_topic=args.gt_topic,
        poses_file=args.poses,
        pair_mode=args.pair_mode,
        random_yaw=args.random_yaw,
        yaw_seed=args.seed,
        max_pairs=args.max_pairs,
        out=args.out,
        write_bag=args.write_bag,
        references=field_tools,
        evaluation=evaluation,
    ).validate()


def replay(
    config: ReplayConfig,
    run: Path,
    loaded: Loaded,
    started: tuple[float, float],
    progress: bool = True,
) -> dict:
    """Evaluate ``loaded`` into the run folder ``run`` (continuing its rows); return results.

    ``started``: (``perf_counter``, ``process_time``) when reading the input began.
    """
    start, cpu_start = started
    log = RowLog(run)
    try:
        results = evaluate_pairs(
            loaded.pairs,
            config.evaluation,
            progress=progress,
            done=load_rows(run, loaded.pairs),
            on_row=log,
        )
    finally:
        log.close()
    if KISS_MATCHER in config.references:
        results['references'] = {KISS_MATCHER: evaluate_kiss_matcher(loaded.pairs)}
    elapsed = time.perf_counter() - start
    scans = len({p.i for p in loaded.pairs} | {p.j for p in loaded.pairs})
    results |= {
        'input': config.input,
        'dataset': Path(config.input).name,
        'scans': loaded.num_scans,
        'scans_without_pose': loaded.scans_without_pose,
        'run': {
            'elapsed_s': elapsed,
            'cpu_s': time.process_time() - cpu_start,
            'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            'scans_per_s': scans * len(config.evaluation.methods) / elapsed,
            **machine(),
        },
        'config': json.loads(json.dumps(asdict(config))),
    }
    (run / 'results.json').write_text(json.dumps(results, indent=1) + '\n')
    write_report(results, run, f'skd_replay: {config.input}')
    if config.write_bag:
        count = write_keypoint_bag(config, config.write_bag)
        print(f'{PROG}: wrote {count} scans with keypoints to {config.write_bag}')
    return results


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, replay, print where the results are; exit 2 on bad input."""
    args = parser().parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter('error' if args.strict else 'always', DamagedDataWarning)
        warnings.showwarning = _print_warning
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    run = None
    started = (time.perf_counter(), time.process_time())
    try:
        if args.resume:
            run = Path(args.resume)
            config = load_config(run)
            loaded = build_pairs(config)
            link_latest(run.resolve())
        else:
            config = config_from_args(args)
            loaded = build_pairs(config)  # bad input fails here, before any folder is made
            run = new_run_dir(config.out)
            save_config(config, run)
        results = replay(config, run, loaded, started, progress=not args.no_progress)
    except (
        DatasetError,
        ConfigError,
        ReplayError,
        UnknownDetectorError,
        OSError,
        DamagedDataWarning,
    ) as err:
        print(f'{PROG}: error: {err}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        where = f'; continue with --resume {run}' if run else ''
        print(f'{PROG}: interrupted{where}', file=sys.stderr)
        return 130
    rate = results['run']['scans_per_s']
    print(f'{PROG}: {results["pairs"]} pairs ({results["pairs_skipped"]} skipped), '
          f'{rate:.2f} scans/s; results in {run}/results.json')  # fmt: skip
    print(f'{PROG}: summary in {run}/summary.md')
    return 0


def _print_warning(message: Warning | str, *_: object) -> None:
    """Show a warning (a damaged bag) as one line on stderr."""
    print(f'{PROG}: warning: {message}', file=sys.stderr)


def _split(text: str) -> list[str]:
    return [part.strip() for part in text.split(',') if part.strip()]


if __name__ == '__main__':
    raise SystemExit(main())
