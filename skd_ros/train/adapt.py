"""``skd_train adapt``: tune SKD to the user's sensor from one unlabelled recording.

``run_adapt(config)`` writes everything into ``<out>.partial/`` beside ``<out>``, which is
replaced only when the run completes (an existing ``<out>`` needs ``force``; an interrupted run
is continued with ``resume``), so a partial result never looks complete. ``StageRunner`` runs
the stages in order, each once (a resumed run skips the finished ones):

1. ``data`` (``skd_ros.train.adapt_data``): scans, their poses (KISS-ICP, or the ``poses`` file
   to see what the odometry costs) checked per scan, the held-out tail (last 20 % by time), the
   validation block before it, training, validation and held-out pairs, each pair's transform
   refined by ICP between its scans (``refine_pairs``; off for exact poses); the trajectory is
   written. Run again on resume, from its files, for the data in memory;
2. ``baseline``: the shipped weights on the held-out pairs, the report's first half;
3. ``featnet``, ``skd_cache``, ``skd``, ``fast``: the training stages, each resumable from its
   own checkpoint and each starting from the shipped model, which it keeps unless the
   recording's validation pairs say the tuned one is better: 3DFeat-Net fine-tuned on the
   pairs (``featnet_loop``; kept by ``_choose_featnet``), the SKD cache for the 3DFeat-Net
   kept (``skd_data``'s format), SKD fine-tuned for it (``skd_loop``; a target match within
   1 m and range x tan ``skd_angular_deg`` of its place) and the default detector's student
   distilled from that SKD (``fast_loop``); none may forget: each keeps a tuned model only
   while its matching score on the forgetting guard's simulated pairs (``write_guard_cache``)
   stays within ``forget_tolerance`` of the shipped weights' and its gain on validation
   exceeds its loss there (``keep_best.keeps``);
4. ``report`` (``skd_ros.train.adapt_report``): the adapted weights on the held-out pairs,
   ``results.json``, ``report.md``, ``MODEL_CARD.md``; then ``<out>.partial`` becomes ``<out>``.

``max_minutes`` bounds the whole run: the training stages share (``BUDGET``) what is left of it
after the data and baseline stages and the report's estimate (the baseline's minutes: the same
evaluation, of the adapted weights). The log, ``results.json`` and ``report.md`` give the
minutes per stage. The SKD cache, SKD and student stages run on the CPU; ``device`` moves the
3DFeat-Net fine-tuning and the evaluations.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from skd_ros.evaluation import EvalPair, EvaluationConfig, evaluate_pairs
from skd_ros.jsonl import open_appending
from skd_ros.nn.featnet import DEFAULT_WEIGHTS
from skd_ros.nn.skd_fast_net import DEFAULT_FAST_WEIGHTS, SkdFastNet
from skd_ros.nn.skd_net import DEFAULT_SKD_WEIGHTS, SkdNet, file_sha256
from skd_ros.pipeline import PipelineConfig
from skd_ros.registration import RansacConfig
from skd_ros.replay_run import plain
from skd_ros.train.adapt_data import (
    KISS_ICP,
    AdaptError,
    Odometry,
    PairTransforms,
    PoseFile,
    Recording,
    RecordingPairs,
    RehearsalPairs,
    dense_enough,
    eval_pairs,
    pair_transforms,
    poses_name,
    read_pose_file,
    read_recording,
    refine_pairs,
    run_odometry,
    select_pairs,
    split,
    write_guard_cache,
    write_skd_cache,
)
from skd_ros.train.adapt_report import (
    evaluate_adapted,
    evaluate_shipped,
    model_card,
    report_markdown,
    write_trajectory,
)
from skd_ros.train.data import PairConfig, TripletSampler
from skd_ros.train.fast_data import FastDataConfig, fast_cache_dir, teach_cached_pairs
from skd_ros.train.fast_loop import (
    FastTrainConfig,
    add_features,
    fast_matching_score,
    train_fast,
)
from skd_ros.train.featnet_loop import FeatNetTrainConfig, train_featnet
from skd_ros.train.keep_best import keeps
from skd_ros.train.skd_data import SkdDataConfig, cache_dir, load_pairs
from skd_ros.train.skd_loop import SkdTrainConfig, skd_matching_score, train_skd
from skd_ros.train.stages import Stage, StageRunner

# The training stages' shares of the training minutes: SKD learns new places from more pairs and
# steps; the 3DFeat-Net fine-tune rarely beats the shipped one; the SKD cache costs one
# 3DFeat-Net pass per scan
BUDGET = {'featnet': 0.1, 'skd_cache': 0.2, 'skd': 0.55, 'fast': 0.15}
MIN_SKD_PAIRS = 5  # four training pairs and one validation pair
FEATNET_VAL_PAIRS = 10  # of the validation pairs, those that choose the 3DFeat-Net
MIN_FREE_BYTES = 500 * 2**20
STATE_FILE = 'state.json'
BASELINE_FILE = 'baseline.jsonl'  # the shipped weights' per-pair rows on the held-out pairs
OUTPUTS = ('featnet.pt', 'skd.pt', 'skd_fast.pt', 'MODEL_CARD.md', 'report.md', 'results.json',
           'trajectory.tum', 'trajectory.png')  # fmt: skip

__all__ = ['AdaptConfig', 'AdaptError', 'Stage', 'StageRunner', 'run_adapt']


def _option(default: Any, text: str, **cli: Any) -> Any:
    """Return a dataclass field whose metadata holds its ``skd_train adapt`` help (and flag)."""
    return field(default=default, metadata={'help': text, **cli})


@dataclass(frozen=True)
class AdaptConfig:
    """One ``skd_train adapt`` run (each field's help: ``metadata``); ``validate()`` checks it."""

    input: str = field(metadata={
        'help': 'rosbag2 folder, .mcap, .db3, ROS 1 .bag or KITTI-style folder',
        'positional': True})  # fmt: skip
    topic: str | None = _option(None, 'PointCloud2 topic (default: the only one)')
    out: str = _option('', 'output folder (default runs/adapt/<input>)')
    max_minutes: float = _option(30.0, 'wall-time budget of the whole run (odometry, training, '
                                 'report), minutes')  # fmt: skip
    device: str = _option('cpu', 'where the 3DFeat-Net fine-tuning and the evaluations run',
                          choices=('cpu', 'cuda'))  # fmt: skip
    resume: bool = _option(False, 'continue an interrupted run')
    force: bool = _option(False, 'replace an existing output folder')
    seed: int = _option(0, 'seed of the pairs, training and evaluation')
    threads: int = _option(2, 'torch CPU threads')
    # data
    max_scans: int = _option(2000, 'longer recordings are read every n-th scan')
    min_scans: int = _option(30, 'fewest scans to adapt from (read, and kept by the pose check)')
    poses: str | None = _option(
        None, 'use these poses instead of KISS-ICP (KITTI format, sensor frame, one row-major 3x4 '
        'per scan of INPUT, e.g. the poses.txt of skd_simulate --format kitti), to see what the '
        'odometry costs; the same pose check drops scans', metavar='FILE')  # fmt: skip
    refine: bool = _option(True, "each pair's transform refined by ICP between its scans "
                           "(--no-refine: the poses' as they are, for exact poses)")  # fmt: skip
    min_fitness: float = _option(0.5, "least fitness of a scan's pose, whatever its source "
                                 '(adapt_data.pose_fitness)')  # fmt: skip
    fitness_radius_m: float = _option(0.5, 'radius of the pose fitness, m')
    min_kept_fraction: float = _option(0.5, 'least share of the scans the pose check keeps '
                                       '(below: the odometry failed)')  # fmt: skip
    holdout_fraction: float = _option(0.2, 'share of the time at the end held out for the report')
    val_fraction: float = _option(0.15, 'share of the time just before the held-out tail that '
                                  'validates (never trained on)')  # fmt: skip
    pair_distance_m: tuple[float, float] = _option(
        (1.0, 10.0), 'distance of the scans of a pair', flag='--pair-distance',
        metavar=('MIN_M', 'MAX_M'))  # fmt: skip
    min_overlap: float = _option(0.3, "least share of its 1 m cells a pair's scans share")
    max_train_pairs: int = _option(2000, 'training pairs, at most')
    max_eval_pairs: int = _option(40, 'held-out pairs of the report, at most')
    max_val_pairs: int = _option(100, 'validation pairs, at most')
    rehearsal: float = _option(0.2, "share of training draws from the shipped weights' simulated "
                               'streams (forgetting)')  # fmt: skip
    skd_rehearsal_pairs: int = _option(40, "simulated pairs SKD's cache holds for those draws")
    guard_pairs: int = _option(24, 'simulated pairs (never trained on) a tuned model must not '
                               'score worse on')  # fmt: skip
    forget_tolerance: float = _option(0.05, 'the most a tuned model may lose on the guard pairs '
                                      'vs the shipped (0.05: 5%)')  # fmt: skip
    # 3DFeat-Net fine-tuning (stage 2 of featnet_loop from the start)
    featnet_lr: float = _option(1e-4, "3DFeat-Net fine-tuning's learning rate")
    featnet_steps: int = _option(100_000, 'step cap of the 3DFeat-Net fine-tuning')
    batch_size: int = _option(2, '3DFeat-Net triplets per step')
    val_triplets: int = _option(4, "triplets of the 3DFeat-Net fine-tuning's validation")
    checkpoint_minutes: float = _option(3.0, 'minutes between 3DFeat-Net checkpoints')
    pair: PairConfig = field(  # 1024-point samples: a 16-beam scan indoors has ~1.6-5k voxels
        default_factory=lambda: PairConfig(sample_points=1024, sim_fraction=1.0),
        metadata={'help': "3DFeat-Net's training clouds (triplets from the pairs)"})  # fmt: skip
    # SKD and its student
    num_candidates: int = _option(4096, 'SKD candidates per scan')
    skd_lr: float = _option(1e-4, "SKD's Phi learning rate (a tenth of skd_train skd's)")
    skd_context_lr: float = _option(1e-5, "SKD's context network learning rate (a tenth)")
    skd_steps: int = _option(10_000, 'step cap of SKD (the budget usually ends it first)')
    skd_val_every: int = _option(50, 'SKD validation interval, steps')
    skd_angular_deg: float = _option(3.0, "SKD's targets: a match also within range x tan(this) "
                                     'of its place (0: 1 m only)')  # fmt: skip
    fast_steps: int = _option(20_000, 'step cap of the skd_fast student (the budget usually ends '
                              'it first)')  # fmt: skip
    # report
    num_keypoints: int = _option(512, 'K of the validation and the report')
    command: str = _option('', 'the command line, for the model card')

    def validate(self) -> AdaptConfig:
        """Raise ``AdaptError`` naming the field and the problem."""
        if self.device not in ('cpu', 'cuda'):
            raise AdaptError(f'device={self.device!r}: expected cpu or cuda')
        if self.device == 'cuda' and not torch.cuda.is_available():
            raise AdaptError('device=cuda: CUDA is not available here')
        if self.resume and self.force:
            raise AdaptError('give --resume or --force, not both')
        if self.poses is not None and not Path(self.poses).is_file():
            raise AdaptError(f'--poses {self.poses}: no such file')
        if not self.max_minutes > 0 or not self.checkpoint_minutes > 0:
            raise AdaptError('max_minutes and checkpoint_minutes must be > 0')
        for name in ('featnet_lr', 'skd_lr', 'skd_context_lr'):
            if not getattr(self, name) > 0:
                raise AdaptError(f'{name}={getattr(self, name)}: must be > 0')
        for name in ('threads', 'max_scans', 'min_scans', 'max_train_pairs', 'max_eval_pairs',
                     'max_val_pairs', 'guard_pairs', 'featnet_steps', 'batch_size', 'val_triplets',
                     'skd_steps', 'skd_val_every', 'fast_steps', 'num_keypoints'):  # fmt: skip
            if getattr(self, name) < 1:
                raise AdaptError(f'{name}={getattr(self, name)}: must be >= 1')
        for name in ('min_fitness', 'min_kept_fraction', 'min_overlap'):
            if not 0 <= getattr(self, name) <= 1:
                raise AdaptError(f'{name}={getattr(self, name)}: must be in [0, 1]')
        for name in ('rehearsal', 'forget_tolerance'):
            if not 0 <= getattr(self, name) < 1:
                raise AdaptError(f'{name}={getattr(self, name)}: must be in [0, 1)')
        if not 0 < self.holdout_fraction < 1:
            raise AdaptError(f'holdout_fraction={self.holdout_fraction}: must be in (0, 1)')
        if not 0 < self.val_fraction < 1 - self.holdout_fraction:
            raise AdaptError(f'val_fraction={self.val_fraction}: must be in (0, '
                             f'{1 - self.holdout_fraction:g}) (1 - holdout_fraction)')  # fmt: skip
        low, high = self.pair_distance_m
        if not 0 <= low < high:
            raise AdaptError(f'pair_distance_m={self.pair_distance_m}: need 0 <= min < max')
        if self.pair.sim_fraction != 1.0:
            raise AdaptError('pair.sim_fraction must be 1: every triplet comes from the pairs')
        if self.skd_rehearsal_pairs < 0:
            raise AdaptError(f'skd_rehearsal_pairs={self.skd_rehearsal_pairs}: must be >= 0')
        if not 0 <= self.skd_angular_deg < 90:
            raise AdaptError(f'skd_angular_deg={self.skd_angular_deg}: must be in [0, 90)')
        if self.num_candidates < 64:
            raise AdaptError(f'num_candidates={self.num_candidates}: must be >= 64')
        return self

    @property
    def out_dir(self) -> Path:
        """The output folder."""
        return Path(self.out) if self.out else Path('runs/adapt') / Path(self.input).name

    @property
    def work_dir(self) -> Path:
        """The folder the run writes into until it completes."""
        return self.out_dir.with_name(self.out_dir.name + '.partial')


# -- the run ------------------------------------------------------------------------------------


@dataclass
class _Data:
    recording: Recording
    odometry: Odometry
    held_out: np.ndarray
    validation: np.ndarray  # the scans of the validation block
    train_pairs: PairTransforms
    val_pairs: PairTransforms  # of the validation block, never trained on: choose the models
    eval_pairs: PairTransforms


@dataclass
class _Run:
    """What the stages of one run share: the config, the folder, the state, the data read."""

    config: AdaptConfig
    work: Path
    state: dict
    pose_file: PoseFile | None
    runner: StageRunner
    data: _Data | None = None


def run_adapt(config: AdaptConfig) -> Path:
    """Adapt per ``config`` (module docstring); return the output folder."""
    config.validate()
    pose_file = None if config.poses is None else read_pose_file(config.poses)
    fresh = not config.work_dir.exists()
    work = _prepare(config)
    state = _load_state(work, config)
    runner = StageRunner(state, lambda: _save_state(work, state), config.max_minutes)
    run = _Run(config, work, state, pose_file, runner)
    try:
        runner.run(_stages(run))
    except AdaptError:
        if fresh and 'data' not in state['done']:  # nothing was trained: leave no folder behind
            shutil.rmtree(work)
        raise
    minutes = runner.minutes()
    split = ', '.join(f'{name} {value:.2f}' for name, value in minutes.items())
    print(f'skd_train adapt: {sum(minutes.values()):.2f} min of a {config.max_minutes:g} min '
          f'budget ({split})')  # fmt: skip
    return _finish(config, work)


def _stages(run: _Run) -> list[Stage]:
    """Return the run's stages in order (module docstring)."""
    return [
        Stage('data', partial(_read_data, run), every_run=True),
        Stage('baseline', partial(_baseline, run)),
        *_training_stages(run),
        Stage('report', partial(_report, run), estimate=lambda: run.state['minutes']['baseline']),
    ]


def _training_stages(run: _Run) -> list[Stage]:
    """Return the training stages, each with its ``BUDGET`` share."""
    stages = {'featnet': _featnet, 'skd_cache': _skd_cache, 'skd': _skd, 'fast': _fast}
    return [Stage(name, partial(stages[name], run), share) for name, share in BUDGET.items()]


# -- folders and state ------------------------------------------------------------------------


def _prepare(config: AdaptConfig) -> Path:
    out, work = config.out_dir, config.work_dir
    if config.resume:
        if not work.is_dir():
            done = ' (it is complete; --force redoes it)' if out.exists() else ''
            raise AdaptError(f'--resume: no interrupted run {work} to continue{done}')
    elif out.exists() or work.exists():
        if not config.force:
            what = out if out.exists() else work
            raise AdaptError(
                f'{what} exists: pass --force to replace it (the old one stays until the new run '
                'completes) or --resume to continue an interrupted run'
            )
        shutil.rmtree(work, ignore_errors=True)
    work.parent.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(work.parent).free
    if free < MIN_FREE_BYTES:
        raise AdaptError(
            f'{work.parent}: {free / 2**20:.0f} MiB free, need {MIN_FREE_BYTES >> 20} MiB for '
            'checkpoints and the SKD cache'
        )
    work.mkdir(exist_ok=True)
    return work


def _load_state(work: Path, config: AdaptConfig) -> dict:
    path = work / STATE_FILE
    if not path.is_file():
        state = {'input': str(Path(config.input).resolve()), 'done': [], 'minutes': {}}
        _save_state(work, state)
        return state
    state = json.loads(path.read_text())
    if state['input'] != str(Path(config.input).resolve()):
        raise AdaptError(f'--resume: {work} adapts {state["input"]}, not {config.input}')
    return state


def _save_state(work: Path, state: dict) -> None:
    tmp = work / (STATE_FILE + '.tmp')
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(work / STATE_FILE)


def _finish(config: AdaptConfig, work: Path) -> Path:
    """Drop the caches, then make ``<out>.partial`` the output (replacing an old one)."""
    missing = [name for name in OUTPUTS if not (work / name).is_file()]
    if missing:
        raise AdaptError(f'{work}: {missing} were not written; the run is not complete')
    for cache in ('skd_cache', 'fast_cache', 'guard'):
        shutil.rmtree(work / cache, ignore_errors=True)
    out = config.out_dir
    if out.exists():
        old = out.with_name(out.name + '.old')
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        work.rename(out)
        shutil.rmtree(old)
    else:
        work.rename(out)
    return out


# -- data ---------------------------------------------------------------------------------------


def _read_data(run: _Run, deadline: float) -> None:
    """Read the recording, its poses and pairs (from their files on resume): the data stage."""
    run.data = _data(run.config, run.work, run.pose_file)


def _data(config: AdaptConfig, work: Path, pose_file: PoseFile | None) -> _Data:
    recording = read_recording(config.input, config.topic, config.max_scans)
    count = len(recording.scans)
    if count < config.min_scans:
        raise AdaptError(f'{config.input}: {count} scans, need at least {config.min_scans}')
    odometry = _odometry(config, work, recording, pose_file)
    kept = int(odometry.kept.sum())
    if kept < config.min_kept_fraction * count or kept < config.min_scans:
        what = 'the odometry (KISS-ICP)' if pose_file is None else poses_name(pose_file.path)
        raise AdaptError(
            f'{config.input}: {what} failed on most of the recording: '
            f'{kept} of {count} scans passed the pose check (fitness >= {config.min_fitness}), '
            f'need {max(config.min_scans, int(np.ceil(config.min_kept_fraction * count)))}'
        )
    held_out = split(recording.stamps_ns, config.holdout_fraction)
    validation = split(recording.stamps_ns, config.holdout_fraction + config.val_fraction)
    validation &= ~held_out
    write_trajectory(recording, odometry, held_out, validation, work)

    def pairs(scans: np.ndarray, limit: int, seed: int) -> list[tuple[int, int]]:
        return select_pairs(recording, odometry, scans, config.pair_distance_m,
                            config.min_overlap, limit, seed)  # fmt: skip

    trainable = ~held_out & ~validation & dense_enough(recording, config.pair)
    train, val, tail = _pair_transforms(config, work, recording, odometry, {
        'train': pairs(np.flatnonzero(trainable), config.max_train_pairs, config.seed),
        'val': pairs(np.flatnonzero(validation), config.max_val_pairs, config.seed + 2),
        'tail': pairs(np.flatnonzero(held_out), config.max_eval_pairs, config.seed + 1),
    })  # fmt: skip
    low, high = config.pair_distance_m
    for name, found, need in (('training part', train, MIN_SKD_PAIRS),
                              ('validation block', val, 1),
                              ('held-out tail', tail, 1)):  # fmt: skip
        if len(found) < need:
            raise AdaptError(
                f'{config.input}: the {name} has {len(found)} pairs of scans {low:g}-{high:g} m '
                f'apart with {config.min_overlap:.0%} overlap, need {need}: the recording is '
                f'too short or too still ({int(trainable.sum())} training scans are dense enough '
                f'for {config.pair.sample_points}-point samples)'
            )
    return _Data(recording, odometry, held_out, validation, train, val, tail)


def _pair_transforms(
    config: AdaptConfig,
    work: Path,
    recording: Recording,
    odometry: Odometry,
    pairs: dict[str, list[tuple[int, int]]],
) -> tuple[PairTransforms, ...]:
    """Return the transforms of each set of ``pairs`` (ICP-refined unless told not to).

    Kept in ``pairs.npz`` for a resumed run: its SKD cache and checkpoints were made with them,
    so resuming with the other ``refine`` is refused.
    """
    path = work / 'pairs.npz'
    if path.is_file():
        with np.load(path) as saved:
            if bool(saved['refined']) != config.refine:
                was = 'with' if saved['refined'] else 'without'
                raise AdaptError(
                    f'--resume: {work} was started {was} the ICP refinement of the pairs: resume '
                    f'{"without" if saved["refined"] else "with"} --no-refine, or start again '
                    'with --force'
                )
            return tuple(
                dict(
                    zip(map(tuple, saved[f'{name}_ij'].tolist()), saved[f'{name}_T'], strict=True)
                )
                for name in pairs
            )
    if config.refine:
        found = tuple(refine_pairs(recording, odometry.poses, chosen) for chosen in pairs.values())
    else:
        found = tuple(pair_transforms(odometry.poses, chosen) for chosen in pairs.values())
    arrays = {'refined': np.array(config.refine)}
    for name, transforms in zip(pairs, found, strict=True):
        arrays[f'{name}_ij'] = np.array(list(transforms), dtype=int).reshape(-1, 2)
        arrays[f'{name}_T'] = np.array(list(transforms.values())).reshape(-1, 4, 4)
    np.savez(path, **arrays)
    return found


def _odometry(
    config: AdaptConfig, work: Path, recording: Recording, pose_file: PoseFile | None
) -> Odometry:
    """Return the checked poses, from ``odometry.npz`` when resuming.

    The cache names its source (KISS-ICP or the poses file): resuming with other poses is
    refused, since the stages already run trained on the cached ones.
    """
    path = work / 'odometry.npz'
    source = KISS_ICP if pose_file is None else pose_file.path
    if path.is_file():
        with np.load(path) as saved:
            cached = str(saved['source'])
            if cached != source:
                raise AdaptError(
                    f'--resume: {work} was started with {poses_name(cached)}, not '
                    f'{poses_name(source)}: resume with the same poses, or start again with '
                    '--force'
                )
            if len(saved['poses']) == len(recording.scans):
                arrays = (saved[name] for name in ('poses', 'fitness', 'kept', 'segment'))
                return Odometry(*arrays, source)
    odometry = run_odometry(recording, config.min_fitness, config.fitness_radius_m, pose_file)
    np.savez(path, **asdict(odometry))
    return odometry


# -- training -----------------------------------------------------------------------------------


def _featnet(run: _Run, deadline: float) -> None:
    """Fine-tune 3DFeat-Net by ``deadline``; ``featnet.pt``: the one ``_choose_featnet`` kept."""
    _fine_tune(run.config, run.work, run.data, _minutes_until(deadline))
    run.state['featnet_choice'] = _choose_featnet(run.config, run.work, run.data)


def _skd_cache(run: _Run, deadline: float) -> None:
    """Cache the pairs for SKD, described by the 3DFeat-Net kept, until ``deadline``."""
    config, data = run.config, run.data
    rehearsal = config.skd_rehearsal_pairs if config.rehearsal > 0 else 0
    run.state['skd_pairs'] = write_skd_cache(data.recording, data.train_pairs, data.val_pairs,
                                             _skd_data(run), deadline, MIN_SKD_PAIRS,
                                             rehearsal)  # fmt: skip


def _skd(run: _Run, deadline: float) -> None:
    """Fine-tune SKD from the shipped weights on the cache until ``deadline``."""
    config, work = run.config, run.work
    guard = _guard_folder(config, work, work / 'featnet.pt')
    train_skd(SkdTrainConfig(
        init_weights=str(DEFAULT_SKD_WEIGHTS), out=str(work / 'skd'), data=_skd_data(run),
        max_steps=config.skd_steps, max_minutes=_minutes_until(deadline),
        val_every=min(config.skd_val_every, config.skd_steps), seed=config.seed,
        threads=config.threads, val_k=config.num_keypoints, guard=str(guard),
        guard_floor=run.state['featnet_choice']['guard']['skd_floor'],
        rehearsal=config.rehearsal, lr=config.skd_lr, context_lr=config.skd_context_lr,
        angular_deg=config.skd_angular_deg,
    ), resume=True)  # fmt: skip


def _fast(run: _Run, deadline: float) -> None:
    """Distil the ``skd_fast`` student from the SKD kept, from the shipped one, by ``deadline``.

    The teacher's pass over the cache and the guard's scores come out of its loop's minutes.
    """
    config, work = run.config, run.work
    guard = _guard_folder(config, work, work / 'featnet.pt')
    fast_data = FastDataConfig(skd_weights=str(work / 'skd' / 'skd.pt'), pairs=_skd_data(run),
                               cache=str(work / 'fast_cache'))  # fmt: skip
    teach_cached_pairs(cache_dir(fast_data.pairs), work / 'skd' / 'skd.pt',
                       fast_cache_dir(fast_data))  # fmt: skip
    run.state['fast_guard'] = _fast_guard(config, work, guard)
    train_fast(FastTrainConfig(
        out=str(work / 'fast'), data=fast_data, init_weights=str(DEFAULT_FAST_WEIGHTS),
        max_steps=config.fast_steps, max_minutes=_minutes_until(deadline),
        val_every=min(100, config.fast_steps), seed=config.seed, threads=config.threads,
        val_k=config.num_keypoints, guard=str(guard),
        guard_floor=run.state['fast_guard']['floor'],
    ), resume=True)  # fmt: skip


def _skd_data(run: _Run) -> SkdDataConfig:
    """Return the SKD cache of the run: the kept 3DFeat-Net's descriptions of the pairs."""
    config = run.config
    return SkdDataConfig(
        featnet_weights=str(run.work / 'featnet.pt'), cache=str(run.work / 'skd_cache'),
        num_pairs=MIN_SKD_PAIRS, num_candidates=config.num_candidates, seed=config.seed,
        threads=config.threads,
    )  # fmt: skip


def _choose_featnet(config: AdaptConfig, work: Path, data: _Data) -> dict:
    """Copy to ``featnet.pt`` the fine-tuned 3DFeat-Net if it beats the shipped one, else it.

    Judged by the matching score of the ``featnet`` detector on the validation pairs (never
    trained on): a short fine-tune can move the descriptors the wrong way; and it must not
    forget: the shipped SKD on its descriptors of the guard's pairs must score within
    ``forget_tolerance`` of the shipped SKD on the shipped ones (whose floor SKD's fine-tune
    keeps to, ``guard['skd_floor']``), and gain more on validation than it loses there.
    """
    chosen = list(data.val_pairs)
    chosen = chosen[:: max(1, len(chosen) // FEATNET_VAL_PAIRS)][:FEATNET_VAL_PAIRS]
    val = {pair: data.val_pairs[pair] for pair in chosen}
    pairs = eval_pairs(data.recording, val, config.seed + 2)
    candidates = {'shipped': DEFAULT_WEIGHTS, 'fine-tuned': work / 'featnet' / 'featnet.pt'}
    scores = {}
    for name, weights in candidates.items():
        evaluation = EvaluationConfig(
            methods=('featnet',), num_keypoints=(config.num_keypoints,),
            pipeline=PipelineConfig(featnet_weights=str(weights), device=config.device,
                                    seed=config.seed),
            ransac=RansacConfig(seed=config.seed),
        )  # fmt: skip
        row = evaluate_pairs(pairs, evaluation)['detectors']['featnet'][str(config.num_keypoints)]
        scores[name] = row['matching_score_1m']
    skd = SkdNet.load(DEFAULT_SKD_WEIGHTS)
    won = scores['fine-tuned'] > scores['shipped']
    guard = {  # a fine-tune that lost on validation is not described on the guard's pairs
        name: skd_matching_score(
            skd, load_pairs(_guard_folder(config, work, candidates[name])), config.num_keypoints
        )
        for name in (candidates if won else ['shipped'])
    }
    floor = (1 - config.forget_tolerance) * guard['shipped']
    ms = {name: {'val_ms': scores[name], 'guard_ms': guard[name]} for name in guard}
    better = won and keeps(ms['fine-tuned'], scores['shipped'], floor, ms['shipped'])
    kept = 'fine-tuned' if better else 'shipped'
    shutil.copyfile(candidates[kept], work / 'featnet.pt')
    return {'val_pairs': len(pairs), 'matching_score_1m': scores, 'kept': kept,
            'guard': {'skd_ms': guard, 'skd_floor': floor}}  # fmt: skip


def _guard_folder(config: AdaptConfig, work: Path, featnet: Path) -> Path:
    """Return the guard's pairs described by the 3DFeat-Net ``featnet`` (cached once)."""
    data = SkdDataConfig(featnet_weights=str(featnet), num_candidates=config.num_candidates,
                         seed=config.seed, threads=config.threads)  # fmt: skip
    out = work / 'guard' / file_sha256(featnet)[:12]
    return write_guard_cache(data, out, config.guard_pairs)


def _fast_guard(config: AdaptConfig, work: Path, guard: Path) -> dict:
    """Return the student's guard scores and floor.

    The floor: the shipped student on the shipped 3DFeat-Net's guard pairs less
    ``forget_tolerance``, or its start (on the kept 3DFeat-Net's) if that is lower.
    """
    student = SkdFastNet.load(DEFAULT_FAST_WEIGHTS)
    folders = {'shipped': _guard_folder(config, work, DEFAULT_WEIGHTS), 'start': guard}
    scored: dict[Path, float] = {}  # the shipped 3DFeat-Net kept: one folder, scored once
    for folder in dict.fromkeys(folders.values()):
        pairs = load_pairs(folder)
        add_features(student, pairs)
        scored[folder] = fast_matching_score(student, pairs, config.num_keypoints)
    scores = {name: scored[folder] for name, folder in folders.items()}
    floor = min((1 - config.forget_tolerance) * scores['shipped'], scores['start'])
    return {'ms': scores, 'floor': floor}


def _minutes_until(deadline: float) -> float:
    """Minutes from now to ``deadline`` (at least 0.01: a loop gets one step)."""
    return max((deadline - time.monotonic()) / 60, 0.01)


def _fine_tune(config: AdaptConfig, work: Path, data: _Data, minutes: float) -> None:
    """3DFeat-Net from the shipped weights on the recording's pairs (stage 2 throughout)."""
    run = work / 'featnet'
    pairs = RecordingPairs(data.recording, data.odometry, data.train_pairs)
    pair = replace(config.pair, random_yaw=True)
    mixed = RehearsalPairs(pairs, config.rehearsal, config.seed)
    sampler = TripletSampler({}, pair, seed=config.seed, sims=[mixed])
    val = TripletSampler({}, pair, seed=12345, sims=[pairs]).batch(config.val_triplets)
    cfg = FeatNetTrainConfig(
        out=str(run), seed=config.seed, device=config.device, threads=config.threads,
        batch_size=config.batch_size, lr=config.featnet_lr, stage1_steps=0,
        max_steps=config.featnet_steps, max_minutes=minutes,
        checkpoint_minutes=config.checkpoint_minutes,
        val_every=max(1, min(50, config.featnet_steps)), val_triplets=config.val_triplets,
        corr_weight=1.0, orient_weight=1.0, init_weights=str(DEFAULT_WEIGHTS), pair=pair,
    )  # fmt: skip
    resume = str(run) if (run / 'checkpoint.pt').is_file() else None
    train_featnet(cfg, resume=resume, sampler=sampler, val=val)


# -- evaluation and report ----------------------------------------------------------------------


def _baseline(run: _Run, deadline: float) -> None:
    """Evaluate the shipped weights on the held-out pairs, each row kept in ``BASELINE_FILE``."""
    config = run.config
    torch.set_num_threads(config.threads)
    path = run.work / BASELINE_FILE
    with open_appending(path) as log:  # a torn last row is cut off before the rows are read
        done = _rows(path)

        def keep(row: dict) -> None:
            log.write(json.dumps(row) + '\n')
            log.flush()

        evaluate_shipped(_held_out_pairs(run), _pipeline(config), config.num_keypoints,
                         config.seed, done, keep)  # fmt: skip


def _report(run: _Run, deadline: float) -> None:
    """Evaluate the adapted weights; write ``results.json``, ``report.md``, ``MODEL_CARD.md``."""
    config, work, data, state = run.config, run.work, run.data, run.state
    torch.set_num_threads(config.threads)
    shutil.copyfile(work / 'skd' / 'skd.pt', work / 'skd.pt')
    shutil.copyfile(work / 'fast' / 'skd_fast.pt', work / 'skd_fast.pt')
    pairs = _held_out_pairs(run)
    pipeline = _pipeline(config)
    shipped = evaluate_shipped(pairs, pipeline, config.num_keypoints, config.seed,
                               _rows(work / BASELINE_FILE))  # fmt: skip
    rows = evaluate_adapted(pairs, shipped, work, pipeline, config.num_keypoints, config.seed)
    minutes = {name: round(value, 3) for name, value in run.runner.minutes().items()}
    minutes['total'] = round(sum(minutes.values()), 3)
    recording, odometry = data.recording, data.odometry
    summary = {
        'input': config.input,
        'topic': recording.topic,
        'sensor': recording.sensor,
        'scans': len(recording.scans),
        'stride': recording.stride,
        'kept_scans': int(odometry.kept.sum()),
        'min_fitness': config.min_fitness,
        'held_out': {
            'fraction': config.holdout_fraction,
            'scans': int((odometry.kept & data.held_out).sum()),
            'pairs': len(pairs),
        },
        'validation': {
            'fraction': config.val_fraction,
            'scans': int((odometry.kept & data.validation).sum()),
            'pairs': len(data.val_pairs),
        },
        'pair_distance_m': list(config.pair_distance_m),
        'train_pairs': len(data.train_pairs),
        'skd_pairs': int(state['skd_pairs']),
        'rehearsal': config.rehearsal,
        'refined_pairs': config.refine,
        'featnet_steps': _last_step(work / 'featnet' / 'log.jsonl'),
        'featnet_choice': state['featnet_choice'],
        'fast_step_kept': int(SkdFastNet.load(work / 'skd_fast.pt').metadata['step']),
        'guard': _guard_summary(config, work, state),
        'featnet_sha256': file_sha256(work / 'featnet.pt'),
        'minutes': minutes,
        'max_minutes': config.max_minutes,
        'num_keypoints': config.num_keypoints,
        'num_candidates': config.num_candidates,
        'device': config.device,
        'seed': config.seed,
        'command': config.command,
        'poses': odometry.source,
        'reference': ('KISS-ICP odometry poses (no ground truth)' if odometry.source == KISS_ICP
                      else f'poses of {odometry.source} (--poses, instead of KISS-ICP)'),
    }  # fmt: skip
    results = {**summary, 'config': plain(asdict(config)), 'rows': rows}
    (work / 'results.json').write_text(json.dumps(results, indent=1) + '\n')
    (work / 'report.md').write_text(report_markdown(summary, rows))
    (work / 'MODEL_CARD.md').write_text(model_card(summary))


def _guard_summary(config: AdaptConfig, work: Path, state: dict) -> dict:
    """Return the forgetting guard's scores: shipped, floor and adapted, per detector."""
    skd, fast = SkdNet.load(work / 'skd.pt'), SkdFastNet.load(work / 'skd_fast.pt')
    choice = state['featnet_choice']['guard']
    return {
        'pairs': config.guard_pairs,
        'tolerance': config.forget_tolerance,
        'skd': {'shipped': choice['skd_ms']['shipped'], 'floor': choice['skd_floor'],
                'adapted': skd.metadata.get('guard_ms')},
        'skd_fast': {'shipped': state['fast_guard']['ms']['shipped'],
                     'floor': state['fast_guard']['floor'],
                     'adapted': fast.metadata.get('guard_ms')},
    }  # fmt: skip


def _last_step(log: Path) -> int:
    steps = [json.loads(line).get('step', 0) for line in log.read_text().splitlines() if line]
    return max(steps, default=0)


def _held_out_pairs(run: _Run) -> list[EvalPair]:
    """Return the report's pairs: the held-out tail's, each source yawed at random (seeded)."""
    return eval_pairs(run.data.recording, run.data.eval_pairs, run.config.seed)


def _pipeline(config: AdaptConfig) -> PipelineConfig:
    """Return the pipeline both halves of the report evaluate with (the weights aside)."""
    return PipelineConfig(num_candidates=config.num_candidates, device=config.device,
                          seed=config.seed)  # fmt: skip


def _rows(path: Path) -> list[dict]:
    """Return the per-pair rows of ``path`` (JSON lines; none when it is missing)."""
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line]
