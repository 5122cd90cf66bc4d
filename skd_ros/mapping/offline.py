"""``skd_map``'s work without a ROS graph: build a map from a recording, localise one in a map.

Both read anything ``open_dataset`` reads (rosbag2, ROS1 bag, KITTI-style folder), run the
shipped pipeline on every scan and stream: no scan is kept after its keypoints are found.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import matplotlib
import numpy as np
from tqdm import tqdm

from skd_ros.datasets import open_dataset
from skd_ros.datasets.kitti import read_kitti_poses
from skd_ros.mapping.keyframes import KeypointMap, MapError
from skd_ros.mapping.localise import MODES, Localiser, LocaliserConfig
from skd_ros.mapping.map_file import descriptor_id, require_descriptor
from skd_ros.mapping.mapper import Mapper, MapperConfig
from skd_ros.nodes.odometry import OdometryChain, OdometryConfig
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.registration import pose_errors
from skd_ros.replay_run import machine

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402 (after the backend)

LOCALISED_M, LOCALISED_DEG = 0.3, 1.0  # a scan is localised within these of the truth
IN_MAP_M = 5.0  # a scan is over the map when a keyframe lies this close (ground truth)
PLACE_RECALL_AT = (1, 5)  # place recognition: is a keyframe within IN_MAP_M among the top k?


@dataclass(frozen=True)
class Recording:
    """A recording to read: path, cloud topic, ground truth (a poses file or a pose topic)."""

    path: str
    topic: str | None = None
    poses_file: str | None = None
    gt_topic: str | None = None
    max_scans: int | None = None


@dataclass(frozen=True)
class BuildConfig:
    """How ``build_map`` makes a map: the pipeline, the odometry (without poses), the mapper."""

    num_keypoints: int = 512
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    map_frame: str = 'map'


def _scans(recording: Recording, progress: bool, desc: str):
    """Yield (scan, T_world_sensor or None) of ``recording``, its own or the given poses."""
    options = {'pose_topic': recording.gt_topic} if recording.gt_topic else {}
    with open_dataset(recording.path, topic=recording.topic, **options) as dataset:
        poses = dataset.poses
        if recording.poses_file is not None:
            poses = read_kitti_poses(recording.poses_file)
        count = min(len(dataset), recording.max_scans or len(dataset))
        if poses is not None and len(poses) < count:
            raise MapError(f'{recording.path}: {len(poses)} poses for {count} scans')
        for n, scan in enumerate(tqdm(dataset, total=count, disable=not progress, desc=desc)):
            if n == count:
                break
            yield scan, (None if poses is None else np.asarray(poses[n]))


def radii_text(radii: tuple[float, ...]) -> str:
    """Return ``describe_radii`` as a map records it and the command line takes it: '2 4'."""
    return ' '.join(f'{r:g}' for r in radii)


def require_description(keypoint_map: KeypointMap, pipeline: PipelineConfig) -> None:
    """Raise ``MapError`` unless this run describes as the map's builder did.

    Samples per ball and ball radii; a map that records no radii was described at 2 m, the
    only radius before ``describe_radii``.
    """
    settings = (  # (info key, how the message says the value, ours, if the map has none)
        ('describe_samples', '{} samples per ball', str(pipeline.describe_samples), None),
        ('describe_radii', 'balls of radii {} m', radii_text(pipeline.describe_radii), '2'),
    )
    for key, says, ours, unrecorded in settings:
        built = keypoint_map.info.get(key, unrecorded or ours)
        if built != ours:
            raise MapError(
                f'the map was described with {says.format(built)}, this run with '
                f'{says.format(ours)}: their descriptors do not match; localise with '
                f'--{key.replace("_", "-")} {built}'
            )


def build_map(
    recording: Recording, config: BuildConfig, use_poses: bool, progress: bool = True
) -> tuple[Mapper, dict]:
    """Build a map of ``recording``; return the mapper and a summary.

    ``use_poses``: keyframe poses from the recording's poses (its own, ``poses_file`` or
    ``gt_topic``), no loop closure; otherwise from the product's odometry, loops closed.
    """
    pipeline = Pipeline(config.pipeline)
    chain = OdometryChain(config.odometry)
    mapper_config = config.mapper
    if use_poses:
        mapper_config = replace(mapper_config, loop_closure=False)
    info = {
        'detector': config.pipeline.detector,
        'num_keypoints': str(config.num_keypoints),
        'describe_samples': str(config.pipeline.describe_samples),
        'describe_radii': radii_text(config.pipeline.describe_radii),
        'descriptor': descriptor_id(pipeline.descriptor_weights),
        'poses': 'given' if use_poses else 'odometry + loop closure',
        'source': str(recording.path),
    }
    mapper = Mapper(mapper_config, config.map_frame, info)
    started, scans = time.perf_counter(), 0
    for scan, truth in _scans(recording, progress, 'map'):
        found = pipeline.run(scan.points, config.num_keypoints)
        if use_poses:
            if truth is None or not np.isfinite(truth).all():
                raise MapError(f'{recording.path}: scan {scans} has no pose; give --poses or '
                               '--gt-topic, or build from odometry')  # fmt: skip
            pose = truth
        else:
            pose = chain.step(found.xyz, found.descriptor, scan.points).pose
        mapper.add(scan.stamp_ns, scan.frame_id, pose, found.xyz, found.score, found.descriptor)
        scans += 1
    if len(mapper.map) == 0:
        raise MapError(f'{recording.path}: no scans to build a map from')
    summary = {
        'scans': scans,
        'keyframes': len(mapper.map),
        'loops': len(mapper.loops),
        'map_mb': mapper.map.nbytes / 2**20,
        'seconds': time.perf_counter() - started,
    }
    return mapper, summary


def describe_map(keypoint_map: KeypointMap) -> str:
    """Return what ``skd_map info`` prints: frame, keyframes, extent, time span, size."""
    if len(keypoint_map) == 0:
        return f'map frame {keypoint_map.map_frame!r}: empty'
    xyz = keypoint_map.poses()[:, :3, 3]
    path = float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())
    stamps = [k.stamp_ns for k in keypoint_map.keyframes]
    keypoints = [len(k.xyz) for k in keypoint_map.keyframes]
    lines = [
        f'map frame:    {keypoint_map.map_frame}',
        f'keyframes:    {len(keypoint_map)} (sensor frames: '
        f'{", ".join(sorted({k.frame_id for k in keypoint_map.keyframes}))})',
        f'keypoints:    {min(keypoints)}-{max(keypoints)} per keyframe, '
        f'{keypoint_map.descriptor_dim}-D descriptors',
        f'extent:       x {xyz[:, 0].min():.1f}..{xyz[:, 0].max():.1f} m, '
        f'y {xyz[:, 1].min():.1f}..{xyz[:, 1].max():.1f} m, path {path:.0f} m',
        f'time:         {(max(stamps) - min(stamps)) / 1e9:.1f} s of stamps',
        f'memory:       {keypoint_map.nbytes / 2**20:.2f} MB '
        f'({keypoint_map.nbytes / 2**20 / len(keypoint_map) * 100:.1f} MB per 100 keyframes)',
    ]
    lines += [f'{key + ":":<13} {value}' for key, value in sorted(keypoint_map.info.items())]
    return '\n'.join(lines)


@dataclass(frozen=True)
class LocaliseRunConfig:
    """How ``localise_recording`` runs: pipeline, localiser, and an optional kidnap."""

    num_keypoints: int = 512
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    localiser: LocaliserConfig = field(default_factory=LocaliserConfig)
    kidnap_at: int | None = None  # after this many scans, jump half the recording ahead
    kiss_candidates: int = 3  # keyframes KISS-Matcher registers each scan against (its row)


def keyframe_clouds(keypoint_map: KeypointMap, source: Recording) -> dict[int, np.ndarray]:
    """Return the raw clouds of the map's keyframes by stamp, from the recording that built it."""
    stamps = {k.stamp_ns for k in keypoint_map.keyframes}
    clouds = {s.stamp_ns: np.asarray(s.points[:, :3], np.float32)
              for s, _ in _scans(source, False, 'map clouds') if s.stamp_ns in stamps}  # fmt: skip
    if len(clouds) < len(stamps):
        raise MapError(f'{source.path}: holds {len(clouds)} of the map\'s {len(stamps)} '
                       'keyframe scans (by stamp): not the recording that built it')  # fmt: skip
    return clouds


def localise_recording(
    keypoint_map: KeypointMap,
    recording: Recording,
    config: LocaliseRunConfig,
    out: Path,
    progress: bool = True,
    kiss_clouds: dict[int, np.ndarray] | None = None,
) -> dict:
    """Localise every scan of ``recording`` in ``keypoint_map``; write ``out``/results.json.

    With ground truth (in the map's frame) each scan's error is judged, and place recognition's
    recall@1 / @5 (a keyframe within 5 m among its first candidates, over the scans that have
    one) is measured; ``kidnap_at`` N feeds
    scans 0..N-1, then carries the robot half the recording ahead without warning.
    ``kiss_clouds`` (``keyframe_clouds``): also KISS-Matcher's row, each scan's raw cloud
    registered against the raw clouds of the ``kiss_candidates`` keyframes our place
    recognition ranks first (every scan searched globally: it has no tracking), the fix the
    valid one with the most final inliers.
    """
    require_description(keypoint_map, config.pipeline)
    pipeline = Pipeline(config.pipeline)
    weights = str(pipeline.descriptor_weights)
    fix = 'localise with --descriptor-weights'
    require_descriptor(keypoint_map, weights, fix)
    localiser = Localiser(keypoint_map, config.localiser)
    positions = keypoint_map.poses()[:, :3, 3]
    ranks = max(PLACE_RECALL_AT[-1], config.kiss_candidates)
    rows, truths = [], []
    for step, (index, (scan, truth)) in enumerate(_in_order(recording, config, progress)):
        truths.append(truth)
        started = time.perf_counter()
        found = pipeline.run(scan.points, config.num_keypoints)
        fix = localiser.localise(found.xyz, found.descriptor)
        vector = localiser.place.describe(found.xyz, found.descriptor)
        ranked = [i for i, _ in localiser.place.query(vector, ranks)]  # recall and KISS's row
        row = {
            'step': step,
            'scan': index,
            'mode': fix.mode,
            'keyframe': fix.keyframe,
            'inliers': fix.inliers,
            'ms': 1000 * (time.perf_counter() - started),
            'pose': None if fix.pose is None else fix.pose.tolist(),
        }
        if truth is not None and np.isfinite(truth).all():
            row['in_map'] = bool(np.linalg.norm(positions - truth[:3, 3], axis=1).min() < IN_MAP_M)
            row['place_m'] = [
                float(np.linalg.norm(positions[i] - truth[:3, 3]))
                for i in ranked[: PLACE_RECALL_AT[-1]]
            ]
            if fix.pose is not None:
                error = pose_errors(fix.pose, truth)
                row.update(rte_m=error.rte_m, rre_deg=error.rre_deg)
            row['localised'] = bool(
                fix.pose is not None and row['rte_m'] <= LOCALISED_M
                and row['rre_deg'] <= LOCALISED_DEG
            )  # fmt: skip
        if kiss_clouds is not None:
            row['kiss_matcher'] = _kiss_fix(keypoint_map, kiss_clouds, scan.points,
                                            ranked[: config.kiss_candidates], truth)  # fmt: skip
        rows.append(row)
    results = _localise_summary(rows, config, recording)
    if kiss_clouds is not None:
        judged = [r['kiss_matcher'] for r in rows if 'localised' in r['kiss_matcher']]
        results['kiss_matcher'] = {
            'localised': sum(k['localised'] for k in judged),
            'localised_share': sum(k['localised'] for k in judged) / max(len(judged), 1),
            'ms_per_scan': float(np.median([r['kiss_matcher']['ms'] for r in rows])),
            'candidates': config.kiss_candidates,
        }
    out.mkdir(parents=True, exist_ok=True)
    (out / 'results.json').write_text(json.dumps(results, indent=1) + '\n')
    _plot_localisation(keypoint_map, truths, rows, out / 'localisation.png')
    return results


def _in_order(recording: Recording, config: LocaliseRunConfig, progress: bool):
    """Yield (scan index, (scan, truth)) in the order localised.

    Streamed, unless a kidnap reorders them: then the recording is read first, and scans
    0..N-1 come, then those from half the recording on.
    """
    scans = _scans(recording, progress, 'localise')
    if config.kidnap_at is None:
        yield from enumerate(scans)
        return
    scans = list(scans)
    if not 0 < config.kidnap_at < len(scans):
        raise MapError(f'kidnap_at={config.kidnap_at}: must lie within 1..{len(scans) - 1}')
    jump = config.kidnap_at + len(scans) // 2
    for index in [*range(config.kidnap_at), *range(jump, len(scans))]:
        yield index, scans[index]


def _kiss_fix(keypoint_map, clouds, points, candidates: list[int], truth) -> dict:
    """KISS-Matcher's answer for one scan against ``candidates`` (see ``localise_recording``)."""
    from skd_ros.kiss import kiss_matcher_pair

    started = time.perf_counter()
    best, best_inliers = None, -1
    for index in candidates:
        keyframe = keypoint_map.keyframes[index]
        pair = kiss_matcher_pair(clouds[keyframe.stamp_ns], np.asarray(points[:, :3]))
        if pair.valid and pair.inliers > best_inliers:
            best, best_inliers = keyframe.pose @ pair.transform, pair.inliers
    row = {'ms': 1000 * (time.perf_counter() - started), 'found': best is not None}
    if truth is not None and np.isfinite(truth).all():
        error = None if best is None else pose_errors(best, truth)
        row['localised'] = bool(error is not None and error.rte_m <= LOCALISED_M
                                and error.rre_deg <= LOCALISED_DEG)  # fmt: skip
    return row


def _localise_summary(rows: list[dict], config: LocaliseRunConfig, recording: Recording) -> dict:
    judged = [r for r in rows if 'localised' in r]
    good = [r['step'] for r in judged if r['localised']]
    summary = {
        'input': str(recording.path),
        'scans': len(rows),
        'fixes': sum(r['mode'] != 'lost' for r in rows),
        'modes': {m: sum(r['mode'] == m for r in rows) for m in MODES},
        'ms_per_scan': float(np.median([r['ms'] for r in rows])) if rows else None,
        'criterion': f'<= {LOCALISED_M} m and <= {LOCALISED_DEG} deg from the ground truth',
        'machine': machine(),
    }
    if judged:
        over = [r for r in judged if r['in_map']]
        summary.update(
            in_map=len(over),
            localised=len(good),
            localised_share=len(good) / len(judged),
            localised_in_map=sum(r['localised'] for r in over),
            first_fix=good[0] if good else None,
            place_recall={
                f'@{k}': sum(min(r['place_m'][:k], default=np.inf) < IN_MAP_M for r in over)
                / max(len(over), 1)
                for k in PLACE_RECALL_AT
            },
        )
        if config.kidnap_at is not None:
            after = [s - config.kidnap_at for s in good if s >= config.kidnap_at]
            summary['kidnap'] = {
                'at_step': config.kidnap_at,
                'recovered_after_scans': after[0] if after else None,
            }
    summary['per_scan'] = rows
    return summary


def _plot_localisation(keypoint_map: KeypointMap, truths, rows: list[dict], path: Path) -> None:
    """Top-down: the map's keyframes, the truth, and each fix coloured by its outcome."""
    fig, ax = plt.subplots(figsize=(6.0, 5.5))
    kf = keypoint_map.poses()[:, :3, 3]
    ax.plot(kf[:, 0], kf[:, 1], '.', color='0.7', ms=4, label='map keyframes')
    truth = np.array([t[:3, 3] for t in truths if t is not None])
    if len(truth):
        ax.plot(truth[:, 0], truth[:, 1], 'k-', lw=1, alpha=0.5, label='ground truth')
    for outcome, colour in (('localised', 'tab:green'), ('off', 'tab:red')):
        xy = np.array([np.array(r['pose'])[:2, 3] for r in rows if r['pose'] is not None
                       and r.get('localised', True) == (outcome == 'localised')])  # fmt: skip
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], 'o', ms=3, color=colour, label=f'fix: {outcome}')
    ax.set(xlabel='x (m)', ylabel='y (m)', title=f'{sum(r["mode"] == "lost" for r in rows)} lost')
    ax.set_aspect('equal', adjustable='datalim')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
