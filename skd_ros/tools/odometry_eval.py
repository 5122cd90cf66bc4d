"""skd_odometry_eval: skd_registration's odometry and KISS-ICP on one sequence, against truth.

    skd_odometry_eval INPUT [--topic T] [--gt-topic T | --poses FILE | --pairs FILE]
        [--max-scans N] [--detector skd] [--num-keypoints 512] [--solvers ransac,kiss_matcher]
        [--icp-refine] [--loop-closure] [--no-kiss-icp] [--kiss-deskew] [--out DIR]

INPUT: anything skd_replay reads (rosbag2, ROS1 bag, KITTI-style folder, folder of scans).
Ground truth: the dataset's own poses (KITTI poses.txt), a bag's pose topic (--gt-topic), a
KITTI-format poses file (--poses) or a pairs file's ``0 j`` rows (--pairs, e.g. kitti00's
pairs_refined.txt). Writes OUT/<timestamp>/ (results.json, summary.md, trajectory.png,
config.yaml) with ATE, RPE and KITTI drift per method; with --loop-closure also each chain
with the keypoint map's loops closed (``skd_ros.mapping``), with loop precision and recall.
KISS-ICP runs with deskewing off unless --kiss-deskew (which needs per-point times in the
input). Bad input: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import sys

from skd_ros.datasets import DatasetError
from skd_ros.detectors import UnknownDetectorError
from skd_ros.evaluation import add_pipeline_arguments, pipeline_from
from skd_ros.kiss import KissError, KissIcpConfig
from skd_ros.nodes.odometry import OdometryConfig
from skd_ros.odometry_evaluation import OdometryEvalConfig, run
from skd_ros.pipeline import ConfigError, PipelineConfig
from skd_ros.registration import RansacConfig

EXIT_BAD_INPUT = 2
PROG = 'skd_odometry_eval'


def parser() -> argparse.ArgumentParser:
    """Build the command line (see the module docstring)."""
    p = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument('input', help='bag, KITTI-style folder, or folder of scans')
    p.add_argument('--topic', help='PointCloud2 topic of a bag (default: the only one)')
    truth = p.add_mutually_exclusive_group()
    truth.add_argument('--gt-topic', help='pose topic of the bag (Odometry, PoseStamped, ...)')
    truth.add_argument('--poses', help='KITTI-format poses file, sensor frame, one per scan')
    truth.add_argument('--pairs', help="pairs file: rows '0 j T_0_j' give the poses")
    p.add_argument('--max-scans', type=int, default=None, help='first N scans only')
    p.add_argument('--detector', default=PipelineConfig.detector)
    p.add_argument('--num-keypoints', type=int, default=512)
    p.add_argument('--solvers', default='ransac,kiss_matcher',
                   help="skd_registration solvers, comma list, or 'none'")  # fmt: skip
    p.add_argument('--icp-refine', action='store_true', help='skd_registration icp_refine')
    p.add_argument('--loop-closure', action='store_true',
                   help='also each chain with the keypoint map closing loops')  # fmt: skip
    p.add_argument('--no-kiss-icp', action='store_true', help='do not run KISS-ICP')
    p.add_argument('--kiss-deskew', action='store_true', help='KISS-ICP deskewing (needs times)')
    p.add_argument('--voxel-size', type=float, default=PipelineConfig.voxel_size)
    p.add_argument('--seed', type=int, default=0, help='pipeline and RANSAC seed')
    add_pipeline_arguments(p)
    p.add_argument('--out', default='results_odometry', help='parent folder of the run folders')
    p.add_argument('--no-progress', action='store_true')
    return p


def config_from_args(args: argparse.Namespace) -> OdometryEvalConfig:
    """Build and validate the run's config from the parsed arguments."""
    solvers = () if args.solvers == 'none' else tuple(s.strip() for s in args.solvers.split(','))
    return OdometryEvalConfig(
        input=args.input,
        topic=args.topic,
        gt_topic=args.gt_topic,
        poses_file=args.poses,
        pairs_file=args.pairs,
        max_scans=args.max_scans,
        num_keypoints=args.num_keypoints,
        solvers=tuple(s for s in solvers if s),
        pipeline=pipeline_from(
            args, detector=args.detector, voxel_size=args.voxel_size, seed=args.seed
        ),
        odometry=OdometryConfig(ransac=RansacConfig(seed=args.seed), icp_refine=args.icp_refine),
        kiss_icp=None if args.no_kiss_icp else KissIcpConfig(deskew=args.kiss_deskew),
        loop_closure=args.loop_closure,
        out=args.out,
    ).validate()


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, evaluate, print the summary; exit 2 on bad input."""
    args = parser().parse_args(argv)
    try:
        _, folder = run(config_from_args(args), progress=not args.no_progress)
    except (DatasetError, ConfigError, KissError, UnknownDetectorError, OSError) as err:
        print(f'{PROG}: error: {err}', file=sys.stderr)
        return EXIT_BAD_INPUT
    print((folder / 'summary.md').read_text())
    print(f'{PROG}: results in {folder}/results.json, plot {folder}/trajectory.png')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
