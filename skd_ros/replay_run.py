"""Offline replay: scans + ground truth from any dataset -> evaluation pairs -> a results folder.

The pieces ``skd_replay`` is made of, without the command line:

- ``ReplayConfig``: what to read, how to pair it, where to write; validated in one place.
- Ground truth, in this order: a pairs file (``i j`` + row-major 3x4 ``T_i_j``, indices into the
  dataset's scan order, as ``../shared/data/kitti00/pairs_*.txt``), or poses (a bag's pose topic
  matched by header stamp, a KITTI-format poses file in the sensor frame, or the dataset's own
  poses such as a KITTI ``poses.txt``) paired by ``pair_mode``: ``consecutive`` (i, i+1),
  ``every:N`` (0, N), (N, 2N), ..., ``within:M`` (every i < j whose sensor positions are at most
  M metres apart) or ``distance:MIN:MAX`` (every i < j MIN..MAX metres apart: the wide-baseline
  pairs of relocalisation and loop closure). ``T_i_j = P_i^-1 P_j``. ``max_pairs`` caps the
  pairs; in ``distance`` mode the kept ones are spread evenly over the sorted distances, so a cap
  thins the range rather than cutting its far end.
- ``build_pairs``: ``EvalPair`` list (source yawed at random when ``random_yaw``; seeded).
- ``references``: field tools run on the same pairs beside the detectors (``kiss-matcher``:
  ``skd_ros.kiss.evaluate_kiss_matcher``); recomputed, not resumed, on ``--resume``.
- Run folders (KISS-ICP style): ``out/<YYYY-mm-dd_HH-MM-SS>/`` with ``config.yaml``, the per-pair
  rows ``rows.jsonl`` (appended as they are made, so ``resume`` continues an interrupted run),
  ``results.json``, ``summary.md`` and plots; ``out/latest`` links to the newest run.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime
from pathlib import Path

import numpy as np
import yaml

from skd_ros.cloud import points_from_xyz
from skd_ros.datasets import BagWriter, DatasetError, open_dataset, read_pairs
from skd_ros.datasets.kitti import read_kitti_poses
from skd_ros.evaluation import EvalPair, EvaluationConfig, yawed_pair
from skd_ros.jsonl import open_appending
from skd_ros.kiss import KISS_MATCHER
from skd_ros.nodes.messages import descriptor_fields
from skd_ros.pipeline import ConfigError, Pipeline, PipelineConfig
from skd_ros.registration import AcceptanceConfig, RansacConfig

ROWS_FILE = 'rows.jsonl'
CONFIG_FILE = 'config.yaml'
KEYPOINTS_TOPIC = '/skd/keypoints'
FIELD_REFERENCES = (KISS_MATCHER,)
DESCRIPTORS_TOPIC = '/skd/descriptors'


class ReplayError(ValueError):
    """The input cannot be replayed as asked (no ground truth, no pairs, a bad run folder)."""


@dataclass(frozen=True)
class ReplayConfig:
    """Input, ground truth, pairing and output of one replay run."""

    input: str
    topic: str | None = None
    pairs_file: str | None = None
    gt_topic: str | None = None
    poses_file: str | None = None
    pair_mode: str = 'consecutive'
    random_yaw: bool = False
    yaw_seed: int = 0
    max_pairs: int | None = None
    out: str = 'results'
    write_bag: str | None = None
    references: tuple[str, ...] = ()  # FIELD_REFERENCES run on the same pairs
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)

    def validate(self) -> ReplayConfig:
        """Raise ``ConfigError`` naming the field and the problem."""
        sources = [x for x in (self.pairs_file, self.gt_topic, self.poses_file) if x is not None]
        if len(sources) > 1:
            raise ConfigError('ReplayConfig: give at most one of pairs_file, gt_topic, poses_file')
        parse_pair_mode(self.pair_mode)
        if self.max_pairs is not None and self.max_pairs < 1:
            raise ConfigError(f'ReplayConfig.max_pairs={self.max_pairs}: must be >= 1')
        if self.write_bag is not None and not self.write_bag.endswith('.mcap'):
            raise ConfigError(f'ReplayConfig.write_bag={self.write_bag!r}: must end in .mcap')
        unknown = [r for r in self.references if r not in FIELD_REFERENCES]
        if unknown:
            raise ConfigError(f'ReplayConfig.references: {unknown[0]!r} is not one of '
                              f'{FIELD_REFERENCES}')  # fmt: skip
        self.evaluation.validate()
        return self


def parse_pair_mode(mode: str) -> tuple[str, tuple[float, ...]]:
    """Parse a pair mode into its name and numbers (module docstring).

    ``'consecutive'`` -> ('consecutive', ()); ``'every:N'`` -> ('every', (N,)); ``'within:M'`` ->
    ('within', (M,)); ``'distance:MIN:MAX'`` -> ('distance', (MIN, MAX)).
    """
    name, _, rest = mode.partition(':')
    try:
        values = tuple(float(v) for v in rest.split(':')) if rest else ()
    except ValueError:
        values = None
    if name == 'consecutive' and values == ():
        return name, values
    if name == 'every' and values and len(values) == 1 and values[0] >= 1 and values[0] % 1 == 0:
        return name, values
    if name == 'within' and values and len(values) == 1 and values[0] > 0:
        return name, values
    if name == 'distance' and values and len(values) == 2 and 0 <= values[0] < values[1]:
        return name, values
    raise ConfigError(f"pair_mode={mode!r}: expected 'consecutive', 'every:N' (N >= 1), "
                      "'within:M' (M > 0 metres) or 'distance:MIN:MAX' (0 <= MIN < MAX "
                      "metres)")  # fmt: skip


def pairs_from_poses(
    poses: np.ndarray, mode: str, max_pairs: int | None = None
) -> list[tuple[int, int, np.ndarray]]:
    """``(i, j, T_i_j)`` for the pair mode over scans that have a (finite) pose, capped."""
    name, values = parse_pair_mode(mode)
    valid = np.flatnonzero(np.isfinite(poses).all(axis=(1, 2)))
    if name == 'consecutive':
        index = list(zip(valid[:-1], valid[1:], strict=True))
    elif name == 'every':
        kept = valid[:: int(values[0])]
        index = list(zip(kept[:-1], kept[1:], strict=True))
    else:
        xyz = poses[valid, :3, 3]
        dist = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
        low, high = (0.0, values[0]) if name == 'within' else values
        a, b = np.nonzero(np.triu((dist >= low) & (dist <= high), k=1))
        if name == 'distance' and max_pairs is not None and len(a) > max_pairs:
            by_distance = np.argsort(dist[a, b], kind='stable')
            spread = by_distance[np.linspace(0, len(a) - 1, max_pairs).round().astype(int)]
            a, b = a[np.sort(spread)], b[np.sort(spread)]
        index = list(zip(valid[a], valid[b], strict=True))
    index = index[:max_pairs]
    return [(int(i), int(j), np.linalg.inv(poses[i]) @ poses[j]) for i, j in index]


def ground_truth_pairs(
    config: ReplayConfig, dataset_poses: np.ndarray | None, num_scans: int
) -> list[tuple[int, int, np.ndarray]]:
    """Return ``(i, j, T_i_j)`` from the configured ground-truth source (module docstring)."""
    if config.pairs_file is not None:
        pairs = [(p.i, p.j, p.T_i_j) for p in read_pairs(config.pairs_file)]
        bad = [(i, j) for i, j, _ in pairs if not (0 <= i < num_scans and 0 <= j < num_scans)]
        if bad:
            raise ReplayError(
                f'{config.pairs_file}: pair {bad[0]} indexes beyond the {num_scans} scans of '
                f'{config.input}'
            )
        pairs = pairs[: config.max_pairs]
    else:
        poses = dataset_poses
        if config.poses_file is not None:
            poses = read_kitti_poses(config.poses_file)
            if len(poses) != num_scans:
                raise ReplayError(f'{config.poses_file}: {len(poses)} poses for {num_scans} scans')
        if poses is None:
            raise ReplayError(
                f'{config.input}: no ground truth; pass --pairs FILE, --gt-topic TOPIC or '
                '--poses FILE'
            )
        pairs = pairs_from_poses(poses, config.pair_mode, config.max_pairs)
    if not pairs:
        raise ReplayError(f'{config.input}: no pairs with ground truth ({config.pair_mode})')
    return pairs


@dataclass
class Loaded:
    """What replay reads from the input: the pairs, and what it needs to report on them."""

    pairs: list[EvalPair]
    num_scans: int
    scans_without_pose: int


def build_pairs(config: ReplayConfig) -> Loaded:
    """Open the input, read the ground truth, load the scans the pairs need, yaw the sources."""
    options = {'pose_topic': config.gt_topic} if config.gt_topic else {}
    with open_dataset(config.input, topic=config.topic, **options) as dataset:
        poses = dataset.poses
        num_scans = len(dataset)
        gt = ground_truth_pairs(config, poses, num_scans)
        needed = {i for i, _, _ in gt} | {j for _, j, _ in gt}
        scans = {
            n: np.asarray(scan.points, dtype=np.float32)[:, :3]
            for n, scan in enumerate(dataset)
            if n in needed
        }
    missing = 0 if poses is None else int((~np.isfinite(poses).all(axis=(1, 2))).sum())
    if config.pairs_file is not None or config.poses_file is not None:
        missing = 0
    yaws = np.random.default_rng(config.yaw_seed).uniform(0.0, 2.0 * math.pi, len(gt))
    pairs = [
        yawed_pair(i, j, scans[i], scans[j], transform, float(yaw) if config.random_yaw else 0.0)
        for (i, j, transform), yaw in zip(gt, yaws, strict=True)
    ]
    return Loaded(pairs, num_scans, missing)


def write_keypoint_bag(config: ReplayConfig, path: str | Path) -> int:
    """Write the input clouds and ``/skd/keypoints``, ``/skd/descriptors`` as the node would.

    The first detector at the first K of the evaluation, on the scans as recorded (no yaw),
    stamped and framed as the input (header stamps), into one standalone ``.mcap`` file (the
    rosbag2 writer's folder is written beside it, then removed). Returns the scans written.
    """
    evaluation = config.evaluation
    detector = evaluation.methods[0].split('+')[0]
    pipeline = Pipeline(replace(evaluation.pipeline, detector=detector))
    k = evaluation.num_keypoints[0]
    count, path = 0, Path(path)
    folder = path.with_name(path.name + '.rosbag2')
    with (
        open_dataset(config.input, topic=config.topic) as dataset,
        BagWriter(folder, 'mcap', overwrite=True) as bag,
    ):
        topic = getattr(dataset, 'topic', '/points')
        for scan in dataset:
            columns = {
                name: np.asarray(value)
                for name, value in scan.fields.items()
                if np.asarray(value).ndim == 1
            }
            bag.write_cloud(
                topic, scan.stamp_ns, scan.frame_id, points_from_xyz(scan.points, **columns)
            )
            found = pipeline.run(scan.points, k)
            score = found.score.astype(np.float32)
            bag.write_cloud(KEYPOINTS_TOPIC, scan.stamp_ns, scan.frame_id,
                            points_from_xyz(found.xyz, score=score))  # fmt: skip
            names = descriptor_fields(found.descriptor.shape[1])
            values = dict(zip(names, found.descriptor.astype(np.float32).T, strict=True))
            bag.write_cloud(DESCRIPTORS_TOPIC, scan.stamp_ns, scan.frame_id,
                            points_from_xyz(found.xyz, score=score, **values))  # fmt: skip
            count += 1
    (inner,) = folder.glob('*.mcap')  # the rosbag2 folder's one file: a standalone mcap
    os.replace(inner, path)
    shutil.rmtree(folder)
    return count


# -- run folders ----------------------------------------------------------------------------


def new_run_dir(out: str | Path) -> Path:
    """Create ``out/<timestamp>`` (a suffix if it exists) and point ``out/latest`` at it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now().strftime('%Y-%m-%d_%H-%M-%S')
    run = out / stamp
    suffix = 1
    while run.exists():
        run = out / f'{stamp}_{suffix}'
        suffix += 1
    run.mkdir()
    link_latest(run)
    return run


def link_latest(run: Path) -> None:
    """Point ``run.parent/latest`` at ``run`` (a relative symlink, replaced atomically)."""
    latest = run.parent / 'latest'
    temporary = run.parent / f'.latest-{os.getpid()}'
    temporary.unlink(missing_ok=True)
    temporary.symlink_to(run.name, target_is_directory=True)
    os.replace(temporary, latest)


def save_config(config: ReplayConfig, run: Path) -> None:
    """Write ``config.yaml``: everything needed to rebuild the config for ``--resume``."""
    (run / CONFIG_FILE).write_text(yaml.safe_dump(plain(asdict(config)), sort_keys=False))


def load_config(run: Path) -> ReplayConfig:
    """Read a run folder's ``config.yaml`` back into a validated ``ReplayConfig``."""
    path = Path(run) / CONFIG_FILE
    if not path.is_file():
        raise ReplayError(f'{run}: not a replay run folder (no {CONFIG_FILE})')
    try:
        values = yaml.safe_load(path.read_text())
        evaluation = dict(values.pop('evaluation'))
        evaluation['pipeline'] = PipelineConfig.from_dict(evaluation['pipeline'])
        evaluation['ransac'] = RansacConfig(**evaluation['ransac'])
        evaluation['acceptance'] = AcceptanceConfig(**evaluation['acceptance'])
        evaluation.setdefault('mutual', False)  # runs from before the product's own matching
        for name in ('methods', 'num_keypoints'):
            evaluation[name] = tuple(evaluation[name])
        values['references'] = tuple(values.get('references', ()))
        return ReplayConfig(**values, evaluation=EvaluationConfig(**evaluation)).validate()
    except (TypeError, KeyError, AttributeError, ConfigError, yaml.YAMLError) as err:
        raise ReplayError(f'{path}: unreadable replay config ({err})') from None


def load_rows(run: Path, pairs: list[EvalPair]) -> list[dict]:
    """Rows of an earlier run that still fit the pairs; a torn last line is ignored."""
    path = Path(run) / ROWS_FILE
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # the line being written when the run was interrupted
        n = row.get('pair', -1)
        if not (0 <= n < len(pairs) and (row['i'], row['j']) == (pairs[n].i, pairs[n].j)):
            raise ReplayError(f'{path}: row for pair {n} does not match the input pairs')
        rows.append(row)
    return rows


class RowLog:
    """Append rows as JSON lines, flushed at once, so an interrupted run loses at most one."""

    def __init__(self, run: Path) -> None:
        self.file = open_appending(Path(run) / ROWS_FILE)  # a torn last row is cut off

    def __call__(self, row: dict) -> None:
        """Append one row."""
        self.file.write(json.dumps(row) + '\n')
        self.file.flush()

    def close(self) -> None:
        """Close the file."""
        self.file.close()


def machine() -> dict:
    """Where this ran: CPU count, load average, host (for results next to timings)."""
    return {
        'cpus': os.cpu_count(),
        'load_average': [round(x, 2) for x in os.getloadavg()],
        'host': os.uname().nodename,
        'time': time.strftime('%Y-%m-%dT%H:%M:%S%z'),
    }


def plain(value: object) -> object:
    """Return an ``asdict`` config with its tuples as lists: plain data for YAML and JSON."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


__all__ = [
    'DatasetError',
    'Loaded',
    'ReplayConfig',
    'ReplayError',
    'RowLog',
    'build_pairs',
    'ground_truth_pairs',
    'load_config',
    'load_rows',
    'new_run_dir',
    'pairs_from_poses',
    'parse_pair_mode',
    'plain',
    'save_config',
    'write_keypoint_bag',
]
