"""What ``skd_train adapt`` learns from: one recording, its poses, and pairs of scans.

Stages, in the order ``skd_ros.train.adapt`` calls them:

1. ``read_recording``: the scans of a bag topic or KITTI-style folder through
   ``skd_ros.datasets`` (every ``stride``-th scan when the recording is long), with their
   stamps and a sensor guess (``guess_sensor``: ring count or elevation pattern, points per scan).
2. ``run_odometry``: KISS-ICP (``skd_ros.kiss.kiss_icp_poses``, in a child process, deskew off:
   the scans are trained on as recorded), or the poses of a file (``read_pose_file``: KITTI
   format, sensor frame, one per recorded scan, e.g. the simulator's ``poses.txt``, to measure
   what the odometry costs), and the same check of every pose whichever the source: ``fitness``
   is the fraction of a scan's points (0.25 m grid) within ``fitness_radius_m`` of the previous
   scans placed by their poses (Open3D's ``evaluate_registration``). Scans below
   ``min_fitness`` are dropped; poses are only trusted within runs of kept scans (``segment``).
3. ``split`` and ``select_pairs``: the first 65 % of the recording's time trains, the next
   15 % validates (the validation block), the last 20 % is held out for the report; pairs
   are scans of one part and one segment ``min_pair_m`` to ``max_pair_m`` apart whose 1 m
   occupancy grids overlap by ``min_overlap``; training pairs only of scans ``dense_enough``
   for the triplet sampler.
4. ``refine_pairs``: each pair's transform from the poses, refined by point-to-plane ICP
   between its two scans (the odometry drifts over the metres between them); pairs ICP does
   not hold are dropped. ``pair_transforms`` takes the poses as they are (exact poses given).
5. ``RecordingPairs``: the pairs as the 3DFeat-Net triplet sampler draws them (a
   ``TripletSampler`` with ``sim_fraction`` 1 takes it in place of the simulator), the negative
   the training scan farthest from the anchor; ``write_skd_cache``: the pairs as the cached
   SKD training pairs of ``skd_ros.train.skd_data`` (same files, same validation split; each
   scan described once), its validation files the pairs of the validation block (the time
   just before the tail, never trained on: a model is chosen on places it did not see, as the
   report judges it). Both draw a ``rehearsal`` share of pairs of the simulated streams the
   shipped weights were trained on (``REHEARSAL_STREAMS``; never the recording's sensor unless
   the zoo has it), so the adapted weights keep what they knew; validation pairs are the
   recording's.
6. ``write_guard_cache``: pairs of new worlds of those streams, never trained on, the
   forgetting guard's: a stage keeps a tuned model only while it scores on them within
   ``forget_tolerance`` of the shipped weights (``skd_ros.train.adapt``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import open3d as o3d
import torch
from tqdm import tqdm

from skd_ros.datasets import DatasetError, open_dataset
from skd_ros.datasets.kitti import read_kitti_poses
from skd_ros.evaluation import EvalPair, yaw_matrix, yawed_pair
from skd_ros.kiss import KissError, KissIcpConfig, kiss_icp_poses
from skd_ros.nn.ops import voxel_downsample
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.train.data import SIM_SOURCES, PairConfig
from skd_ros.train.skd_data import (
    REHEARSAL_ORIGIN,
    VAL_EVERY,
    SkdDataConfig,
    cache_dir,
    describe_cloud,
    sim_pair,
)

FITNESS_VOXEL_M = 0.25
OVERLAP_CELL_M = 1.0
PREVIOUS_SCANS = 5  # the scans a pose is checked against
KISS_ICP = 'KISS-ICP'  # Odometry.source when the poses are estimated
REFINE_VOXEL_M = 0.2
REFINE_DISTANCES_M = (1.0, 0.5, 0.25)  # ICP's correspondence distances, coarse to fine
REFINE_ITERATIONS = 30  # per distance
MIN_REFINED_FITNESS = 0.2  # share of the source's points within 0.25 m after ICP
REHEARSAL_STREAMS = 'zoo'  # the shipped weights' simulated training streams (train.data)
GUARD_SEED = 0x6A4D  # offsets the streams' seeds: the guard's worlds are not the rehearsal's
ROTATION_TOLERANCE = 1e-3  # max |R^T R - I| of a given pose


class AdaptError(ValueError):
    """The recording cannot be adapted to; the message names the problem and what to do."""


@dataclass(frozen=True)
class Recording:
    """Scans (sensor frame, float32 (N, 3)) of one recording with stamps and a sensor guess."""

    source: str
    topic: str | None
    scans: list[np.ndarray]
    stamps_ns: np.ndarray  # int64 header stamps
    stride: int
    count: int  # scans in the recording, of which every stride-th was read
    sensor: str


@dataclass(frozen=True)
class Odometry:
    """Poses (scan -> first scan), per-scan fitness, kept scans, their segments, the source."""

    poses: np.ndarray
    fitness: np.ndarray
    kept: np.ndarray
    segment: np.ndarray  # run id of consecutive kept scans; -1 where dropped
    source: str  # KISS_ICP, or the resolved path of the poses file


@dataclass(frozen=True)
class PoseFile:
    """Poses given instead of KISS-ICP: (N, 4, 4), sensor i -> sensor 0, one per recorded scan."""

    path: str  # resolved
    poses: np.ndarray


@dataclass(frozen=True)
class TrainingPair:
    """What ``TripletSampler`` reads from a simulated pair, made from two recorded scans."""

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray  # noqa: N815 (the transform's conventional name)
    negative: np.ndarray


def read_recording(path: str, topic: str | None, max_scans: int) -> Recording:
    """Read the recording's scans (every ``stride``-th when it has more than ``max_scans``)."""
    try:
        with open_dataset(path, topic=topic) as dataset:
            count = len(dataset)
            stride = max(1, math.ceil(count / max_scans))
            scans, stamps, rings = [], [], []
            for n, scan in enumerate(dataset):
                if n % stride:
                    continue
                scans.append(np.ascontiguousarray(scan.points[:, :3], dtype=np.float32))
                stamps.append(scan.stamp_ns)
                if 'ring' in scan.fields:
                    rings.append(len(np.unique(scan.fields['ring'])))
            used_topic = getattr(dataset, 'topic', None)
    except DatasetError as exc:
        raise AdaptError(f'cannot read the recording: {exc}') from None
    if not scans:
        raise AdaptError(f'{path}: no scans in the recording')
    sensor = guess_sensor(scans, rings)
    return Recording(path, used_topic, scans, np.array(stamps, np.int64), stride, count, sensor)


def guess_sensor(scans: list[np.ndarray], rings: list[int]) -> str:
    """Guess the sensor from the ring field (or elevation pattern) and the points per scan."""
    points = int(np.median([len(s) for s in scans]))
    if rings:
        beams, how = int(np.median(rings)), 'ring field'
    else:
        beams, how = _elevation_rows(scans[len(scans) // 2]), 'elevation pattern'
    known = {16: 'VLP-16 / Puck class', 32: 'HDL-32E / VLP-32 / PandarXT-32 class',
             64: 'HDL-64E / OS1-64 class', 128: 'OS1-128 / VLS-128 class'}  # fmt: skip
    name = known.get(beams, 'non-repetitive or unknown pattern')
    return f'{beams} beams ({how}): {name}; {points} points per scan (median)'


def _elevation_rows(scan: np.ndarray) -> int:
    """Count the elevation rows of a spinning LiDAR scan: runs of occupied 0.1 deg bins."""
    far = scan[np.linalg.norm(scan, axis=1) > 2.0]
    elevation = np.degrees(np.arctan2(far[:, 2], np.hypot(far[:, 0], far[:, 1])))
    counts = np.bincount(np.floor((elevation + 90) / 0.1).astype(int), minlength=1800)
    occupied = np.concatenate([[0], (counts > max(2, 0.001 * len(far))).astype(int), [0]])
    return int((np.diff(occupied) == 1).sum())


def read_pose_file(path: str) -> PoseFile:
    """Read a KITTI-format poses file (``read_kitti_poses``); every 3x3 part must be a rotation.

    Read before the recording, so that a malformed file fails at once.
    """
    try:
        poses = read_kitti_poses(path)
    except DatasetError as exc:
        raise AdaptError(
            f'--poses {exc}; expected a KITTI poses file: one line of 12 numbers (a row-major '
            '3x4 matrix, sensor frame) per scan'
        ) from None
    rotations = poses[:, :3, :3]
    error = np.abs(rotations.transpose(0, 2, 1) @ rotations - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(~(error <= ROTATION_TOLERANCE))  # NaN too
    if len(bad):
        raise AdaptError(
            f'--poses {path}: pose {bad[0] + 1} (of {len(poses)}) is not a rigid transform: its '
            f'3x3 part is not a rotation (|R^T R - I| = {error[bad[0]]:.3g})'
        )
    return PoseFile(str(Path(path).resolve()), poses)


def run_odometry(
    recording: Recording,
    min_fitness: float,
    fitness_radius_m: float,
    pose_file: PoseFile | None = None,
) -> Odometry:
    """KISS-ICP over the recording, or ``pose_file``'s poses, each pose checked (module doc)."""
    if pose_file is None:
        poses, source = _kiss_icp(recording), KISS_ICP
    else:
        poses, source = _given_poses(recording, pose_file), pose_file.path
    fitness = pose_fitness(recording.scans, poses, fitness_radius_m)
    kept = (fitness >= min_fitness) & np.isfinite(poses).all(axis=(1, 2))
    segment = np.full(len(kept), -1)
    run_id = 0
    for n in range(len(kept)):
        if kept[n]:
            run_id += n > 0 and not kept[n - 1]
            segment[n] = run_id
    return Odometry(poses, fitness, kept, segment, source)


def poses_name(source: str) -> str:
    """Name ``Odometry.source`` in a sentence: 'the KISS-ICP poses' or 'the poses of FILE'."""
    return 'the KISS-ICP poses' if source == KISS_ICP else f'the poses of {source}'


def _kiss_icp(recording: Recording) -> np.ndarray:
    """KISS-ICP's poses of the scans, its range cap the 99th range percentile (10-100 m)."""
    ranges = np.concatenate([np.linalg.norm(s[::50], axis=1) for s in recording.scans])
    max_range = float(np.clip(np.percentile(ranges, 99), 10.0, 100.0))
    try:
        run = kiss_icp_poses(recording.scans, None, KissIcpConfig(max_range=max_range))
    except KissError as exc:
        raise AdaptError(f'odometry failed on {recording.source}: {exc}') from None
    return run.poses


def _given_poses(recording: Recording, pose_file: PoseFile) -> np.ndarray:
    """Pick the file's poses of the scans read (every stride-th), as scan -> first scan read."""
    if len(pose_file.poses) != recording.count:
        raise AdaptError(
            f'--poses {pose_file.path}: {len(pose_file.poses)} poses for the {recording.count} '
            f'scans of {recording.source}; expected one per scan, in order'
        )
    poses = pose_file.poses[:: recording.stride]
    return np.linalg.inv(poses[0]) @ poses


def pose_fitness(scans: list[np.ndarray], poses: np.ndarray, radius_m: float) -> np.ndarray:
    """Fraction of each scan's points within ``radius_m`` of the previous scans (1 for scan 0)."""
    world = [_voxel_cloud(scan, FITNESS_VOXEL_M).transform(pose) for scan, pose in
             zip(scans, poses, strict=True)]  # fmt: skip
    fitness = np.ones(len(scans))
    for n in range(1, len(scans)):
        reference = o3d.geometry.PointCloud()
        for previous in world[max(0, n - PREVIOUS_SCANS) : n]:
            reference += previous
        result = o3d.pipelines.registration.evaluate_registration(
            world[n], reference, radius_m, np.eye(4)
        )
        fitness[n] = result.fitness
    return fitness


def _voxel_cloud(points: np.ndarray, voxel_m: float) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    return cloud.voxel_down_sample(voxel_m)


def split(stamps_ns: np.ndarray, holdout_fraction: float) -> np.ndarray:
    """Mark the held-out tail: True for scans in the last ``holdout_fraction`` of the time."""
    seconds = (stamps_ns - stamps_ns[0]) * 1e-9
    return seconds > (1.0 - holdout_fraction) * seconds[-1]


def select_pairs(
    recording: Recording,
    odometry: Odometry,
    scans: np.ndarray,
    distance_m: tuple[float, float],
    min_overlap: float,
    max_pairs: int,
    seed: int,
) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, i < j, of the scans ``scans`` (indices; kept ones, one segment)."""
    scans = np.array([n for n in scans if odometry.kept[n]], dtype=int)
    xyz = odometry.poses[scans, :3, 3]
    dist = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    same = odometry.segment[scans][:, None] == odometry.segment[scans][None]
    a, b = np.nonzero(np.triu((dist >= distance_m[0]) & (dist <= distance_m[1]) & same, k=1))
    order = np.random.default_rng(seed).permutation(len(a))
    cells: dict[int, np.ndarray] = {}
    pairs = []
    for k in order:
        i, j = int(scans[a[k]]), int(scans[b[k]])
        for n in (i, j):
            if n not in cells:
                cells[n] = _cells(recording.scans[n], odometry.poses[n])
        shared = len(np.intersect1d(cells[i], cells[j], assume_unique=True))
        if shared >= min_overlap * min(len(cells[i]), len(cells[j])):
            pairs.append((i, j))
            if len(pairs) == max_pairs:
                break
    return sorted(pairs)


def _cells(scan: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Sorted unique keys of the 1 m cells the scan occupies in the odometry frame."""
    world = scan.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    ijk = np.floor(world / OVERLAP_CELL_M).astype(np.int64) + (1 << 20)
    return np.unique((ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2])


def dense_enough(recording: Recording, config: PairConfig) -> np.ndarray:
    """Mark the scans the triplet sampler can cut a training cloud from (True).

    Their ``crop_radius_m`` disc on the ``voxel_m`` grid must keep ``sample_points`` points
    after the positive's ``keep_fraction`` subsample (sparse scans, e.g. a 16-beam sensor in
    an open space, may not).
    """
    need = 1.1 * config.sample_points / config.keep_fraction  # 10 %: the random subsample
    counts = []
    for scan in recording.scans:
        near = scan[np.hypot(scan[:, 0], scan[:, 1]) <= config.crop_radius_m]
        counts.append(len(voxel_downsample(near, config.voxel_m)[0]))
    return np.array(counts) >= need


def relative_pose(poses: np.ndarray, target: int, source: int) -> np.ndarray:
    """``T_target_source`` from the odometry poses."""
    return np.linalg.inv(poses[target]) @ poses[source]


PairTransforms = dict[tuple[int, int], np.ndarray]  # (i, j) -> T_i_j: scan j into scan i


def pair_transforms(poses: np.ndarray, pairs: list[tuple[int, int]]) -> PairTransforms:
    """Each pair's transform from ``poses`` as they are (poses trusted, e.g. exact ones)."""
    return {(i, j): relative_pose(poses, i, j) for i, j in pairs}


def refine_pairs(
    recording: Recording, poses: np.ndarray, pairs: list[tuple[int, int]], progress: bool = True
) -> PairTransforms:
    """Each pair's transform refined by point-to-plane ICP from the poses'; drop lost pairs.

    Odometry drifts over the metres between a pair's scans (KISS-ICP on a simulated handheld
    VLP-16 indoors: median 8.6 deg relative rotation error over 1-10 m, 0.4 deg after this);
    labels and the report's reference come from these transforms. A pair whose fitness after
    ICP is below ``MIN_REFINED_FITNESS`` is dropped.
    """
    clouds: dict[int, o3d.geometry.PointCloud] = {}

    def cloud(n: int) -> o3d.geometry.PointCloud:
        if n not in clouds:
            clouds[n] = _voxel_cloud(recording.scans[n], REFINE_VOXEL_M)
            clouds[n].estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(1.0, 30))
        return clouds[n]

    registration = o3d.pipelines.registration
    criteria = registration.ICPConvergenceCriteria(max_iteration=REFINE_ITERATIONS)
    refined = {}
    for i, j in tqdm(pairs, desc='refine pairs (ICP)', unit='pair', disable=not progress):
        transform = relative_pose(poses, i, j)
        for distance in REFINE_DISTANCES_M:
            result = registration.registration_icp(
                cloud(j), cloud(i), distance, transform,
                registration.TransformationEstimationPointToPlane(), criteria,
            )  # fmt: skip
            transform = result.transformation
        if result.fitness >= MIN_REFINED_FITNESS:
            refined[(i, j)] = np.asarray(transform)
    return refined


class RecordingPairs:
    """Training pairs in the interface ``TripletSampler`` draws simulated pairs from."""

    def __init__(self, recording: Recording, odometry: Odometry, pairs: PairTransforms):
        if not pairs:
            raise AdaptError('no training pairs')
        self.scans = recording.scans
        self.poses = odometry.poses
        self.pairs = list(pairs)
        self.transforms = pairs
        self.members = np.array(sorted({n for pair in pairs for n in pair}))

    def pair(self, index: int) -> TrainingPair:
        """Pair ``index % len(pairs)``, its direction by ``index // len(pairs)``."""
        i, j = self.pairs[index % len(self.pairs)]
        transform = self.transforms[(i, j)]  # T_i_j
        if (index // len(self.pairs)) % 2:
            source, target = i, j
            transform = np.linalg.inv(transform)
        else:
            source, target = j, i
        distance = np.linalg.norm(
            self.poses[self.members, :3, 3] - self.poses[source, :3, 3], axis=1
        )
        negative = int(self.members[np.argmax(distance)])
        return TrainingPair(
            self.scans[source], self.scans[target], transform, self.scans[negative]
        )


class RehearsalPairs:
    """``RecordingPairs`` and, a ``share`` of the draws, pairs of the ``REHEARSAL_STREAMS``."""

    def __init__(self, recording: RecordingPairs, share: float, seed: int) -> None:
        self.recording = recording
        self.share = share
        self.rng = np.random.default_rng([seed, 0x4E4])
        self.streams = _rehearsal_streams(seed, negatives=True)

    def pair(self, index: int):
        """Return training pair ``index``: the recording's, or a simulated one (``share``)."""
        if self.rng.random() >= self.share:
            return self.recording.pair(index)
        n, stream = divmod(index, len(self.streams))
        return self.streams[stream].pair(n)


def _rehearsal_streams(seed: int, negatives: bool) -> list:
    return [replace(source, seed=source.seed + seed).sampler(negatives=negatives)
            for source in SIM_SOURCES[REHEARSAL_STREAMS]]  # fmt: skip


def eval_pairs(recording: Recording, pairs: PairTransforms, seed: int) -> list[EvalPair]:
    """Build the evaluation pairs: each source yawed at random (seeded), ``pairs`` as truth."""
    yaws = np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, len(pairs))
    return [
        yawed_pair(i, j, recording.scans[i], recording.scans[j], transform, float(yaw))
        for ((i, j), transform), yaw in zip(pairs.items(), yaws, strict=True)
    ]


def cache_index(k: int) -> int:
    """File index of the k-th cached pair: every 5th is a validation pair (skd_data's split)."""
    blocks, rest = divmod(k, 5)
    if rest == 4:  # validation: file indices VAL_EVERY - 2 and VAL_EVERY - 1 of a block of ten
        return VAL_EVERY * (blocks // 2) + VAL_EVERY - 2 + blocks % 2
    return VAL_EVERY * (blocks // 2) + 4 * (blocks % 2) + rest


def write_skd_cache(
    recording: Recording,
    pairs: PairTransforms,
    val_pairs: PairTransforms,
    data: SkdDataConfig,
    deadline: float,
    min_pairs: int,
    rehearsal_pairs: int = 0,
) -> int:
    """Cache the SKD pairs (``skd_data``'s files) until ``deadline`` (monotonic seconds).

    Each scan is described once (``scan_NNNNN.pt``, its index in the recording), turned by a
    random yaw of its own (``scan_yaw``: every pair is then turned, as the report's pairs are),
    and a pair's file names its two scans, so the cost is the scans' (a 300-scan walk: ~2000
    pairs of ~250 scans, one 3DFeat-Net pass each), not the pairs'. Training files hold
    ``pairs`` in ``spread_order`` (a deadline cuts the density, not the span, of the
    recording SKD trains on), then ``rehearsal_pairs`` simulated pairs of the
    ``REHEARSAL_STREAMS`` (origin ``REHEARSAL_ORIGIN``: SKD draws them at its ``rehearsal``
    rate); validation files (every fifth, ``cache_index``) hold ``val_pairs`` while they last.
    At least ``min_pairs`` are written whatever the time; existing files are kept (resume).
    Returns the pairs cached.
    """
    torch.set_num_threads(data.threads)
    out = cache_dir(data)
    out.mkdir(parents=True, exist_ok=True)
    pipeline = Pipeline(PipelineConfig(detector='random', featnet_weights=data.featnet_weights))

    def scan(n: int) -> str:
        name = f'scan_{n:05d}'
        if not (out / f'{name}.pt').is_file():
            turned = recording.scans[n] @ scan_yaw(data.seed, n)[:3, :3].T.astype(np.float32)
            blob = describe_cloud(pipeline, pipeline.model, turned, data, n, True)
            _save(blob, out / f'{name}.pt')
        return name

    def running() -> bool:
        return done < min_pairs or time.monotonic() <= deadline

    scans = iter([(pair, pairs[pair]) for pair in spread_order(pairs)])
    val_scans = iter(val_pairs.items())
    done = k = 0
    total = len(pairs) + len(val_pairs) + rehearsal_pairs
    with tqdm(desc='skd cache', unit='pair', total=total) as bar:
        while running():
            (i, j), transform = next(val_scans if k % 5 == 4 else scans, ((-1, -1), None))
            k += 1
            if transform is None:
                if k % 5 == 0:  # no validation pairs left: the slot stays empty
                    continue
                break
            path = out / f'pair_{cache_index(k - 1):05d}.pt'
            if not path.is_file():
                turned = scan_yaw(data.seed, i) @ transform @ scan_yaw(data.seed, j).T
                origin = f'{recording.source}:{i}-{j}'
                _save({'target': scan(i), 'source': scan(j), 'origin': origin,
                       'T_target_source': torch.from_numpy(turned).float()}, path)  # fmt: skip
            done += 1
            bar.update()
        k -= 1  # the slot the recording's pairs ran out at
        sources = SIM_SOURCES[REHEARSAL_STREAMS]
        streams = _rehearsal_streams(data.seed, negatives=False) if rehearsal_pairs else []
        for r in range(rehearsal_pairs):
            if not running():
                break
            k += k % 5 == 4  # a validation slot: skip it
            path = out / f'pair_{cache_index(k):05d}.pt'
            if not path.is_file():
                rng = np.random.default_rng([data.seed, 0xADA, k])
                index, stream = divmod(r, len(streams))
                target, source, transform = sim_pair(streams[stream], index, rng)
                origin = f'{REHEARSAL_ORIGIN}{sources[stream].world}/{sources[stream].sensor}'
                _write_pair(pipeline, (target, source, transform, f'{origin}:{index}'), data, k,
                            rng, path)  # fmt: skip
            k += 1
            done += 1
            bar.update()
    return done


def spread_order(pairs: PairTransforms) -> list[tuple[int, int]]:
    """Order the pairs as a time-limited cache describes them: the whole recording first.

    The pairs' scans, in recording order, are ranked coarse to fine (the first, then every
    2^L-th, then those halfway between, ...); a pair comes when its later-ranked scan does. Any
    prefix of the order spans the recording at the density it could afford, where the pairs'
    own order (by first scan) would cover its start alone (on a slow CPU, a 300-scan walk's
    cache held 243 training pairs, all among the first half of its training scans).
    """
    scans = sorted({n for pair in pairs for n in pair})
    coarseness = [len(scans).bit_length()]  # the first scan, then by trailing zero bits
    coarseness += [(p & -p).bit_length() for p in range(1, len(scans))]
    ranked = sorted(range(len(scans)), key=lambda p: (-coarseness[p], p))
    rank = {scans[p]: r for r, p in enumerate(ranked)}
    return sorted(pairs, key=lambda pair: max(rank[pair[0]], rank[pair[1]]))


def scan_yaw(seed: int, n: int) -> np.ndarray:
    """Return the random yaw (4x4) at which SKD's cache describes a recording's scan ``n``."""
    yaw = np.random.default_rng([seed, 0x5CA, n]).uniform(0.0, 2.0 * math.pi)
    return yaw_matrix(float(yaw))


def write_guard_cache(data: SkdDataConfig, out: Path, count: int) -> Path:
    """Cache ``count`` pairs of the rehearsal streams' kinds in new worlds; return ``out``.

    Described by ``data.featnet_weights`` in ``write_skd_cache``'s format (with the clouds, for
    the student); never trained on. Existing files are kept (resume).
    """
    missing = [k for k in range(count) if not (out / f'pair_{k:05d}.pt').is_file()]
    if not missing:  # cached: asked again by each stage
        return out
    torch.set_num_threads(data.threads)
    out.mkdir(parents=True, exist_ok=True)
    pipeline = Pipeline(PipelineConfig(detector='random', featnet_weights=data.featnet_weights))
    sources = SIM_SOURCES[REHEARSAL_STREAMS]
    streams = _rehearsal_streams(data.seed + GUARD_SEED, negatives=False)
    for k in tqdm(missing, desc='forgetting guard', unit='pair'):
        path = out / f'pair_{k:05d}.pt'
        rng = np.random.default_rng([data.seed, GUARD_SEED, k])
        index, stream = divmod(k, len(streams))
        target, source, transform = sim_pair(streams[stream], index, rng)
        origin = f'guard:{sources[stream].world}/{sources[stream].sensor}:{index}'
        _write_pair(pipeline, (target, source, transform, origin), data, k, rng, path)
    return out


def _write_pair(pipeline, pair, data, k: int, rng: np.random.Generator, path: Path) -> None:
    """One cached pair, source yawed; the clouds are kept for the student (``fast_data``)."""
    target, source, transform, origin = pair
    yaw = yaw_matrix(float(rng.uniform(0.0, 2.0 * math.pi)))
    source = (source @ yaw[:3, :3].T.astype(np.float32)).astype(np.float32)
    model = pipeline.model
    blob = {
        'target': describe_cloud(pipeline, model, target, data, 2 * k, True),
        'source': describe_cloud(pipeline, model, source, data, 2 * k + 1, True),
        'T_target_source': torch.from_numpy(transform @ yaw.T).float(),
        'origin': origin,
    }
    _save(blob, path)


def _save(blob: dict, path: Path) -> None:
    """Write ``blob`` to ``path`` whole or not at all (a killed run leaves no half file)."""
    torch.save(blob, path.with_name(path.name + '.tmp'))
    path.with_name(path.name + '.tmp').replace(path)
