"""skd_map: keypoint maps offline: build one from a recording, print one, localise in one.

    skd_map build INPUT --out MAP.mcap [--poses FILE | --gt-topic TOPIC] [--topic T]
    skd_map info MAP.mcap
    skd_map localise MAP.mcap INPUT --out DIR [--poses FILE | --gt-topic TOPIC] [--kidnap-at N]
        [--kiss-matcher MAP_INPUT]

INPUT: a rosbag2 folder or file, a ROS1 bag or a KITTI-style folder. build: keyframe poses from
--poses / --gt-topic (or the folder's own poses.txt with --use-poses); without them from the
product's odometry, loops closed as they come. localise: every scan placed in the map with no
initial guess; with ground truth in the map's frame DIR/results.json gets scans, localised
(within 0.3 m / 1 deg), first_fix and the per-scan errors, and DIR/localisation.png the plot.
Bad input: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from skd_ros.datasets import DatasetError
from skd_ros.detectors import UnknownDetectorError
from skd_ros.evaluation import add_pipeline_arguments, pipeline_from
from skd_ros.mapping.keyframes import MapError
from skd_ros.mapping.map_file import check_map_path, load_map, save_map
from skd_ros.mapping.mapper import MapperConfig
from skd_ros.mapping.offline import (
    BuildConfig,
    LocaliseRunConfig,
    Recording,
    build_map,
    describe_map,
    keyframe_clouds,
    localise_recording,
)
from skd_ros.pipeline import ConfigError, PipelineConfig

PROG = 'skd_map'
EXIT_BAD_INPUT = 2


def _add_input(p: argparse.ArgumentParser) -> None:
    p.add_argument('input', help='bag, KITTI-style folder, or folder of scans')
    p.add_argument('--topic', help='PointCloud2 topic of a bag (default: the only one)')
    truth = p.add_mutually_exclusive_group()
    truth.add_argument('--poses', help='KITTI-format poses file, one per scan')
    truth.add_argument('--gt-topic', help='pose topic of the bag (Odometry, PoseStamped, ...)')
    p.add_argument('--max-scans', type=int, help='first N scans only')
    p.add_argument('--detector', default=PipelineConfig.detector)
    p.add_argument('--num-keypoints', type=int, default=512)
    add_pipeline_arguments(p)
    p.add_argument('--no-progress', action='store_true')


def parser() -> argparse.ArgumentParser:
    """Build the command line (see the module docstring)."""
    p = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest='command', required=True)
    build = sub.add_parser('build', help='build a map from a recording')
    _add_input(build)
    build.add_argument('--out', required=True, help='the map file to write (.mcap)')
    build.add_argument(
        '--use-poses', action='store_true', help="poses from the input's own (e.g. poses.txt)"
    )
    build.add_argument('--keyframe-distance', type=float, default=MapperConfig.keyframe_distance_m)
    build.add_argument('--keyframe-angle', type=float, default=MapperConfig.keyframe_angle_deg)
    build.add_argument('--no-loops', action='store_true', help='odometry only, no loop closure')
    build.add_argument('--map-frame', default='map')
    info = sub.add_parser('info', help='print what a map holds')
    info.add_argument('map', help='a map file (.mcap)')
    localise = sub.add_parser('localise', help='localise every scan of a recording in a map')
    localise.add_argument('map', help='a map file (.mcap)')
    _add_input(localise)
    localise.add_argument('--out', required=True, help='folder for results.json and the plot')
    localise.add_argument('--kidnap-at', type=int, help='after N scans, jump half the input on')
    localise.add_argument(
        '--kiss-matcher', metavar='MAP_INPUT',
        help="also KISS-Matcher's row: raw keyframe clouds from the recording that built MAP",
    )  # fmt: skip
    return p


def _recording(args: argparse.Namespace) -> Recording:
    return Recording(args.input, args.topic, args.poses, args.gt_topic, args.max_scans)


def _run(args: argparse.Namespace) -> int:
    if args.command == 'info':
        print(describe_map(load_map(args.map)))
        return 0
    pipeline = pipeline_from(args, detector=args.detector)
    pipeline.validate()
    if args.command == 'build':
        out = check_map_path(args.out)  # before the build, which may take minutes
        mapper = MapperConfig(
            keyframe_distance_m=args.keyframe_distance,
            keyframe_angle_deg=args.keyframe_angle,
            loop_closure=not args.no_loops,
        )
        config = BuildConfig(args.num_keypoints, pipeline, mapper=mapper, map_frame=args.map_frame)
        use_poses = bool(args.use_poses or args.poses or args.gt_topic)
        built, summary = build_map(_recording(args), config, use_poses, not args.no_progress)
        path = save_map(built.map, out)
        print(describe_map(built.map))
        print(f'{PROG}: {summary["scans"]} scans -> {summary["keyframes"]} keyframes, '
              f'{summary["loops"]} loops, {summary["seconds"]:.0f} s; wrote {path}')  # fmt: skip
        return 0
    config = LocaliseRunConfig(args.num_keypoints, pipeline, kidnap_at=args.kidnap_at)
    keypoint_map = load_map(args.map)
    clouds = None
    if args.kiss_matcher:
        clouds = keyframe_clouds(keypoint_map, Recording(args.kiss_matcher, args.topic))
    results = localise_recording(
        keypoint_map, _recording(args), config, Path(args.out), not args.no_progress, clouds
    )
    shown = {k: v for k, v in results.items() if k not in ('per_scan', 'machine')}
    print(json.dumps(shown, indent=1))
    print(f'{PROG}: results in {args.out}/results.json, plot {args.out}/localisation.png')
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse and run; exit 2 on bad input."""
    args = parser().parse_args(argv)
    try:
        return _run(args)
    except (MapError, DatasetError, ConfigError, UnknownDetectorError, OSError) as err:
        print(f'{PROG}: error: {err}', file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == '__main__':
    raise SystemExit(main())
