"""skd_simulate: write a simulated LiDAR drive (KITTI folder, rosbag2) or a set of scan pairs.

skd_simulate --out DIR --scans 100 --seed 0 --sensor hdl64 --world urban --rig car --format kitti
skd_simulate --out DIR --pairs 20 --pair-distance 5:30 --seed 0 --sensor vlp16 --world indoor
skd_simulate --out DIR --scans 300 --seed 1 --world-seed 7 --laps 2 --rate-hz 2 --pose-frame world

With --pairs, DIR gets N pairs of scans MIN..MAX metres apart with their exact transforms (half
of them facing opposite ways, as on a revisit), in the layout `skd_replay DIR --pairs
DIR/pairs.txt` reads (`skd_ros.sim.output.write_pair_set`); the worlds come from the seed.
With --world-seed two drives (their own --seed: route and noise) share one world, and with
--pose-frame world their poses share its frame: a map of one, a relocalisation test of the other.
"""

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from skd_ros.sim.config import (
    POSE_FRAMES,
    RIG_NAMES,
    SENSOR_NAMES,
    WORLD_NAMES,
    SamplerConfig,
    SequenceConfig,
    SimConfigError,
)
from skd_ros.sim.output import prepare_output, write_bag, write_kitti, write_pair_set
from skd_ros.sim.pairs import PairSampler
from skd_ros.sim.sequence import Sequence

FORMATS = ('kitti', 'mcap', 'sqlite3')


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line (choices are validated here, numbers by SequenceConfig)."""
    p = argparse.ArgumentParser(prog='skd_simulate', description=__doc__.splitlines()[0])
    p.add_argument('--out', type=Path, required=True, help='output folder (KITTI or rosbag2)')
    p.add_argument('--scans', type=int, default=100, help='number of scans (default 100)')
    p.add_argument('--seed', type=int, default=0, help='world, route and noise seed')
    p.add_argument('--sensor', default='hdl64', choices=SENSOR_NAMES, help='LiDAR preset')
    p.add_argument('--world', default='urban', choices=WORLD_NAMES, help='procedural world')
    p.add_argument(
        '--rig', default='car', choices=RIG_NAMES, help='what carries the sensor, how it moves'
    )
    p.add_argument('--format', default='kitti', choices=FORMATS)
    p.add_argument('--pairs', type=int, help='write N scan pairs instead of a sequence')
    p.add_argument(
        '--pair-distance', default='5:30', help='pairs: MIN:MAX metres apart (default 5:30)'
    )
    p.add_argument('--overwrite', action='store_true', help='replace an existing output')
    p.add_argument('--no-noise', action='store_true', help='exact geometry: no noise, dropouts')
    p.add_argument('--motion-distortion', action='store_true', help='cast columns while moving')
    p.add_argument('--azimuth-steps', type=int, help="override the sensor's columns per turn")
    p.add_argument('--world-seed', type=int, help='seed of the world (default: --seed)')
    p.add_argument('--laps', type=int, default=0, help='laps round the first block (loops)')
    p.add_argument('--rate-hz', type=float, help="scans per second (default: the sensor's)")
    p.add_argument(
        '--pose-frame', default='first', choices=POSE_FRAMES,
        help="poses relative to the first scan (KITTI) or in the world's frame",
    )  # fmt: skip
    p.add_argument('--topic', default='/points', help='bag: PointCloud2 topic')
    p.add_argument('--odom-topic', default='/ground_truth/odom', help='bag: Odometry topic')
    p.add_argument('--frame-id', default='lidar', help='bag: sensor frame id')
    p.add_argument('--world-frame', default='map', help='bag: frame id of the poses')
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; return the exit code (errors are printed, not raised)."""
    args = parse_args(argv)
    if args.pairs is not None:
        return _write_pairs(args)
    try:
        config = SequenceConfig(
            seed=args.seed, n_scans=args.scans, sensor=args.sensor, world=args.world,
            rig=args.rig, noise=not args.no_noise, motion_distortion=args.motion_distortion,
            azimuth_steps=args.azimuth_steps, world_seed=args.world_seed, laps=args.laps,
            rate_hz=args.rate_hz, pose_frame=args.pose_frame,
        )  # fmt: skip
        prepare_output(args.out, args.format, args.overwrite)
    except (SimConfigError, FileExistsError) as error:
        print(f'skd_simulate: error: {error}', file=sys.stderr)
        return 2
    sequence = Sequence(config)
    with tqdm(total=len(sequence), unit='scan', desc=f'{args.format} {args.out}') as bar:
        if args.format == 'kitti':
            write_kitti(sequence, args.out, config, on_frame=lambda _: bar.update())
        else:
            write_bag(
                sequence, args.out, args.format, topic=args.topic, odom_topic=args.odom_topic,
                frame_id=args.frame_id, world_frame=args.world_frame, overwrite=args.overwrite,
                on_frame=lambda _: bar.update(),
            )  # fmt: skip
    return 0


def _write_pairs(args: argparse.Namespace) -> int:
    """Write `args.pairs` exact-pose pairs from `PairSampler` (the --pairs mode); exit code."""
    try:
        low, high = (float(v) for v in args.pair_distance.split(':'))
    except ValueError:
        print(f'skd_simulate: error: --pair-distance {args.pair_distance!r}: expected MIN:MAX '
              'metres', file=sys.stderr)  # fmt: skip
        return 2
    try:
        config = SamplerConfig(
            seed=args.seed, sensor=args.sensor, world=args.world, rig=args.rig,
            positive_min_m=low, positive_max_m=high, negative_min_m=None, num_pairs=args.pairs,
            noise=not args.no_noise, azimuth_steps=args.azimuth_steps,
        )  # fmt: skip
        prepare_output(args.out, 'pairs', args.overwrite)
    except (SimConfigError, FileExistsError) as error:
        print(f'skd_simulate: error: {error}', file=sys.stderr)
        return 2
    with tqdm(total=args.pairs, unit='pair', desc=f'pairs {args.out}') as bar:
        write_pair_set(PairSampler(config), args.out, config, on_pair=lambda _: bar.update())
    return 0


if __name__ == '__main__':
    sys.exit(main())
