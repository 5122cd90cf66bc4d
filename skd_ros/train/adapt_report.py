"""What ``skd_train adapt`` writes beside the weights: trajectory, report and model card.

- ``write_trajectory``: the poses of the kept scans (KISS-ICP's, or the ``--poses`` file's) in
  TUM format (``stamp tx ty tz qx qy qz qw``, scan -> first scan) and a top-down plot of all
  scans (training part, held-out tail, dropped scans).
- ``evaluate_shipped``, then ``evaluate_adapted`` (``evaluate_weights``: both): the held-out
  pairs through ``skd_ros.evaluation.evaluate_pairs`` once with the shipped weights (before
  training, so that its minutes estimate the second half's) and once with the adapted ones (the
  default detector ``skd_fast``, ``skd`` and ``featnet``), and ISS keypoints with oriented
  FPFH + RANSAC as the classical row.
  The reference transforms are the run's (KISS-ICP odometry refined by ICP per pair, not
  ground truth, unless a poses file was given). Each adapted row names the held-out pairs it
  registers and the shipped weights do not, and the reverse (a success count alone hides
  which places got worse), and its matching score's change over the shipped row with a paired
  bootstrap interval over the held-out pairs (``matching_change``: on a few dozen pairs, a
  few places move it by several per cent); ``held_out_changes`` words both.
- ``report_markdown``, ``model_card``: the two Markdown files; both name the poses' source.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402 (after the backend choice)
import numpy as np  # noqa: E402

from skd_ros.datasets._geometry import pose_to_xyz_quat  # noqa: E402
from skd_ros.evaluation import EvalPair, EvaluationConfig, evaluate_pairs  # noqa: E402
from skd_ros.formatting import number
from skd_ros.metrics import (  # noqa: E402
    SUCCESS_RRE_DEG,
    SUCCESS_RTE_M,
    pooled_change,
    registration_success,
)
from skd_ros.pipeline import PipelineConfig  # noqa: E402
from skd_ros.registration import RansacConfig  # noqa: E402
from skd_ros.train.adapt_data import KISS_ICP, Odometry, Recording, poses_name  # noqa: E402

LEARNED = ('skd_fast', 'skd', 'featnet')  # skd_fast: the default detector
CLASSICAL = 'iss+fpfh'


def write_trajectory(recording: Recording, odometry: Odometry, held_out: np.ndarray,
                     validation: np.ndarray, folder: Path) -> None:  # fmt: skip
    """Write ``trajectory.tum`` (kept scans) and ``trajectory.png`` into ``folder``."""
    xyz, quat = pose_to_xyz_quat(odometry.poses)
    lines = [
        f'{ns // 10**9}.{ns % 10**9:09d} ' + ' '.join(f'{v:.6f}' for v in (*t, *q))
        for ns, t, q, kept in zip(
            recording.stamps_ns.tolist(), xyz, quat, odometry.kept, strict=True
        )
        if kept
    ]
    (folder / 'trajectory.tum').write_text('\n'.join(lines) + '\n')
    fig, ax = plt.subplots(figsize=(5.5, 5.0))
    ax.plot(xyz[:, 0], xyz[:, 1], '-', color='0.7', lw=1)
    for name, part in (('training', ~held_out & ~validation), ('validation', validation),
                       ('held out', held_out)):  # fmt: skip
        part = odometry.kept & part
        ax.plot(xyz[part, 0], xyz[part, 1], '.', ms=4, label=f'{name} ({part.sum()} scans)')
    dropped = ~odometry.kept
    if dropped.any():
        ax.plot(xyz[dropped, 0], xyz[dropped, 1], 'rx', label=f'dropped ({dropped.sum()})')
    ax.plot(0, 0, 'k^', label='start')
    source = KISS_ICP if odometry.source == KISS_ICP else f'--poses {Path(odometry.source).name}'
    ax.set(title=f'{source}: {Path(recording.source).name}', xlabel='x (m)', ylabel='y (m)')
    ax.set_aspect('equal', adjustable='datalim')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / 'trajectory.png', dpi=120)
    plt.close(fig)


def evaluate_shipped(
    pairs: list[EvalPair],
    pipeline: PipelineConfig,
    num_keypoints: int,
    seed: int,
    done: Iterable[dict] = (),
    on_row: Callable[[dict], None] | None = None,
) -> tuple[dict, list[dict]]:
    """Evaluate the shipped weights: the learned detectors and the classical row on ``pairs``.

    Returns ``evaluate_pairs``' results and the per-pair rows; ``done``: rows of an earlier run
    (not evaluated again), ``on_row`` gets each new one.
    """
    done = list(done)
    rows = list(done)

    def keep(row: dict) -> None:
        rows.append(row)
        if on_row is not None:
            on_row(row)

    config = replace(_evaluation(pipeline, num_keypoints, seed), methods=(*LEARNED, CLASSICAL))
    return evaluate_pairs(pairs, config, done=done, on_row=keep), rows


def evaluate_adapted(
    pairs: list[EvalPair],
    shipped: tuple[dict, list[dict]],
    adapted: Path,
    pipeline: PipelineConfig,
    num_keypoints: int,
    seed: int,
) -> dict[str, dict]:
    """Rows ``'<detector> (shipped|adapted)'`` and the classical row, each a summary at K.

    ``shipped``: ``evaluate_shipped``'s; ``adapted``: the folder with the adapted
    ``featnet.pt``, ``skd.pt`` and ``skd_fast.pt``.
    """
    shipped_results, shipped_rows = shipped
    weights = {f'{name}_weights': str(adapted / f'{name}.pt')
               for name in ('featnet', 'skd', 'skd_fast')}  # fmt: skip
    base = _evaluation(replace(pipeline, **weights), num_keypoints, seed)
    tuned_rows: list[dict] = []
    tuned = evaluate_pairs(pairs, replace(base, methods=LEARNED), on_row=tuned_rows.append)
    key = str(num_keypoints)
    rows = {}
    for method in LEARNED:
        before, after = (_registered(found, method) for found in (shipped_rows, tuned_rows))
        rows[f'{method} (shipped)'] = shipped_results['detectors'][method][key]
        rows[f'{method} (adapted)'] = {
            **tuned['detectors'][method][key],
            'registration_changes': {'lost': sorted(before - after),
                                     'gained': sorted(after - before)},
            'matching_change': matching_change(shipped_results['detectors'][method][key],
                                               tuned['detectors'][method][key], seed),
        }  # fmt: skip
    rows['ISS + oriented FPFH (classical)'] = shipped_results['detectors'][CLASSICAL][key]
    return rows


def evaluate_weights(
    pairs: list[EvalPair],
    adapted: Path,
    pipeline: PipelineConfig,
    num_keypoints: int,
    seed: int,
) -> dict[str, dict]:
    """Both halves at once: ``evaluate_adapted`` of ``evaluate_shipped`` (the bench scripts)."""
    shipped = evaluate_shipped(pairs, pipeline, num_keypoints, seed)
    return evaluate_adapted(pairs, shipped, adapted, pipeline, num_keypoints, seed)


def _evaluation(pipeline: PipelineConfig, num_keypoints: int, seed: int) -> EvaluationConfig:
    return EvaluationConfig(
        num_keypoints=(num_keypoints,), pipeline=pipeline, ransac=RansacConfig(seed=seed)
    )


def matching_change(before: dict, after: dict, seed: int) -> dict | None:
    """MS@1m of the ``after`` summary relative to ``before``'s, 95 % interval, on their pairs.

    From the summaries' per-pair rows (matching score x anchors in the overlap = hits);
    ``metrics.pooled_change``, None where ``before`` matched nothing.
    """
    by_pair = [{row['pair']: row for row in summary['per_pair']} for summary in (before, after)]
    common = sorted(by_pair[0].keys() & by_pair[1].keys())

    def hits_and_counts(rows: dict) -> tuple[np.ndarray, np.ndarray]:
        counts = np.array([rows[n]['anchors_in_overlap'] for n in common], dtype=np.float64)
        scores = np.array([rows[n]['matching_score_1m'] for n in common], dtype=np.float64)
        return np.rint(scores * counts), counts

    return pooled_change(*(hits_and_counts(rows) for rows in by_pair), seed=seed)


def _registered(rows: list[dict], method: str) -> set[tuple[int, int]]:
    """Return the (target, source) scans of the pairs ``method``'s rows register."""
    return {
        (int(row['i']), int(row['j']))
        for row in rows
        if row['method'] == method and not row.get('skipped')
        and registration_success(row['rte_m'], row['rre_deg'])
    }  # fmt: skip


def held_out_changes(rows: dict[str, dict]) -> str:
    """One line per adapted detector: its matching score's change, the pairs lost and gained.

    The change reads "higher" or "lower" only where its 95 % interval excludes 0.
    """

    def scans(pairs: list) -> str:
        return ', '.join(f'{i}-{j}' for i, j in pairs) or 'none'

    lines = ['On the held-out pairs, the adapted weights against the shipped ones (registrations'
             ' by target-source scans):']  # fmt: skip
    for name, row in rows.items():
        if 'registration_changes' in row:
            changes, ms = row['registration_changes'], row['matching_change']
            lines.append(f'- {name.removesuffix(" (adapted)")}: MS@1m {_direction(ms)}; '
                         f'registrations lost {scans(changes["lost"])}, gained '
                         f'{scans(changes["gained"])}')  # fmt: skip
    return '\n'.join(lines)


def _direction(change: dict | None) -> str:
    if change is None:
        return 'not comparable (the shipped weights matched nothing)'
    if change['low'] == change['high'] == 0:
        return 'unchanged on every pair'
    if change['low'] > 0:
        return f'higher, {_change_text(change)}'
    if change['high'] < 0:
        return f'lower, {_change_text(change)}'
    return f'no clear change, {_change_text(change)}'


def results_table(rows: dict[str, dict]) -> str:
    """Render ``evaluate_adapted``'s rows as the before/after Markdown table."""
    lines = [
        '| method | MS@1m | MS@1m vs shipped (95 % interval) | Rep@0.5m | success | RTE m | '
        'RRE deg | inlier ratio |',
        '|---|---|---|---|---|---|---|---|',
    ]
    for name, r in rows.items():
        reg = r['registration']
        lines.append(
            f'| {name} | {r["matching_score_1m"]:.3f} | {_change(r)} | '
            f'{r["repeatability_0.5m"]:.3f} | {reg["successes"]}/{reg["pairs"]} | '
            f'{_mean(reg["rte_m"], 3)} | {_mean(reg["rre_deg"], 2)} | '
            f'{number(reg["inlier_ratio_mean"], 3)} |'
        )
    return '\n'.join(lines)


def _change(row: dict) -> str:
    if 'matching_change' not in row:  # a shipped or classical row
        return ''
    return '-' if row['matching_change'] is None else _change_text(row['matching_change'])


def _change_text(change: dict) -> str:
    return (f'{change["relative"]:+.1%} ({change["low"]:+.1%} to {change["high"]:+.1%})'
            .replace('%', ' %'))  # fmt: skip


def report_markdown(summary: dict, rows: dict[str, dict]) -> str:
    """``report.md``: what was held out, the reference, the table."""
    held = summary['held_out']
    return '\n'.join([
        f'# skd_train adapt: {summary["input"]}',
        '',
        f'Held out: the last {held["fraction"]:.0%} of the recording by time, '
        f'{held["scans"]} scans, {held["pairs"]} pairs {summary["pair_distance_m"][0]:g}-'
        f'{summary["pair_distance_m"][1]:g} m apart (source yawed at random, seed '
        f'{summary["seed"]}); never trained on. {_validation(summary["validation"])}',
        reference_note(summary['poses'], summary['refined_pairs']),
        f'K = {summary["num_keypoints"]} keypoints, {summary["num_candidates"]} candidates, '
        f'RANSAC per the protocol (1 m inliers); success: RTE <= {SUCCESS_RTE_M:g} m and RRE <= '
        f'{SUCCESS_RRE_DEG:g} deg; RTE and RRE are means over successes. `skd_fast` is the '
        'default detector (`skd_detector`), `skd` the paper\'s. "MS@1m vs shipped": the '
        'adapted row\'s relative change, with a 95 % paired bootstrap interval over the '
        'held-out pairs (how much the change rests on which of them were held out).',
        '',
        results_table(rows),
        '',
        held_out_changes(rows),
        '',
        f'Minutes: {summary["minutes"]["total"]:.1f} of a {summary["max_minutes"]:g} min '
        f'budget for the whole run ({_stages(summary["minutes"])}); '
        f'{summary["train_pairs"]} training pairs, '
        f'{summary["skd_pairs"]} pairs cached for SKD and its student; '
        f'{_rehearsal(summary["rehearsal"])}. 3DFeat-Net: '
        f'{_featnet_choice(summary["featnet_choice"])}. {_guard(summary["guard"])}',
        '',
    ])  # fmt: skip


def model_card(summary: dict) -> str:
    """``MODEL_CARD.md`` of the adapted weights."""
    return '\n'.join([
        '# Adapted SKD + 3DFeat-Net weights (skd_train adapt)',
        '',
        f'- Source recording: `{summary["input"]}`'
        + (f', topic `{summary["topic"]}`' if summary['topic'] else ' (a folder of scans)'),
        f'- Sensor (guess): {summary["sensor"]}',
        f'- Scans: {summary["scans"]} read (stride {summary["stride"]}), '
        f'{summary["kept_scans"]} kept by the pose check (fitness >= '
        f'{summary["min_fitness"]:g}), {summary["held_out"]["scans"]} held out (last '
        f'{summary["held_out"]["fraction"]:.0%} by time); {_validation(summary["validation"])}',
        f'- Pairs: {summary["train_pairs"]} training pairs '
        f'{summary["pair_distance_m"][0]:g}-{summary["pair_distance_m"][1]:g} m apart by '
        f'{poses_name(summary["poses"])} ({summary["skd_pairs"]} pairs cached for SKD); '
        f'{_rehearsal(summary["rehearsal"])}; '
        f'{summary["held_out"]["pairs"]} held-out pairs for the report',
        f'- Training: 3DFeat-Net fine-tuned from the shipped weights for '
        f'{summary["featnet_steps"]} steps ({_featnet_choice(summary["featnet_choice"])}), '
        'then the shipped SKD fine-tuned for the 3DFeat-Net kept, then the default detector\'s '
        f'student (`skd_fast.pt`) distilled from that SKD, from the shipped student (step '
        f'{summary["fast_step_kept"]} kept by validation); '
        f'{summary["minutes"]["total"]:.1f} min ({_stages(summary["minutes"])}) of a '
        f'{summary["max_minutes"]:g} min budget on {summary["device"]}',
        f'- Seed: {summary["seed"]}',
        f'- `featnet.pt` sha256 `{summary["featnet_sha256"]}`; `skd.pt` is trained for it, '
        '`skd_fast.pt` from `skd.pt`',
        f'- Command: `{summary["command"]}`',
        '',
        'Use (the default detector): `skd_detector --ros-args -p featnet_weights:=DIR/featnet.pt '
        '-p skd_fast_weights:=DIR/skd_fast.pt`, or `skd_replay ... --weights DIR/featnet.pt '
        '--skd-fast-weights DIR/skd_fast.pt`; the paper\'s SKD: `-p detector:=skd '
        '-p skd_weights:=DIR/skd.pt` (`--detectors skd --skd-weights DIR/skd.pt`). '
        'Before/after numbers: `report.md`. The poses used for training and for the report '
        '(`trajectory.tum`) are '
        + ('KISS-ICP odometry, not ground truth' if summary['poses'] == KISS_ICP else
           f'those of `{summary["poses"]}` (`--poses`), not KISS-ICP odometry')
        + ('; each pair\'s transform refined by ICP between its scans.'
           if summary['refined_pairs'] else '.'),
        '',
    ])  # fmt: skip


def reference_note(source: str, refined: bool) -> str:
    """Write the report's line on the reference of ``Odometry.source``, ICP-``refined``."""
    icp = ', each pair refined by ICP between its two scans' if refined else ''
    if source == KISS_ICP:
        return (f'Reference poses: the KISS-ICP odometry of the recording{icp} (no ground '
                'truth); errors below are relative to it, not to the truth.')  # fmt: skip
    return (f'Reference poses: {source} (given with --poses, instead of KISS-ICP odometry; the '
            f'training pairs were chosen and aligned by them too{icp}); errors below are '
            'relative to them, ground truth only as far as they are.')  # fmt: skip


def _featnet_choice(choice: dict) -> str:
    scores = choice['matching_score_1m']
    return (f'the {choice["kept"]} one kept by the matching score on {choice["val_pairs"]} '
            f'validation pairs never trained on: fine-tuned {scores["fine-tuned"]:.3f}, shipped '
            f'{scores["shipped"]:.3f}')  # fmt: skip


def _guard(guard: dict) -> str:
    scores = '; '.join(
        f'{name} shipped {g["shipped"]:.3f}, floor {g["floor"]:.3f}, '
        f'adapted {number(g["adapted"], 3)}'
        for name, g in (('skd', guard['skd']), ('skd_fast', guard['skd_fast']))
    )
    return (
        f'Forgetting guard: a tuned model is kept only while its matching score on '
        f'{guard["pairs"]} simulated pairs of new worlds of those streams (never trained '
        f"on) stays within {guard['tolerance']:.0%} of the shipped weights' ({scores})."
    )


def _validation(validation: dict) -> str:
    return (f'Validation: the {validation["scans"]} scans of the {validation["fraction"]:.0%} '
            f'of the time before the tail, {validation["pairs"]} pairs, never trained on; '
            'they choose the models.')  # fmt: skip


def _rehearsal(share: float) -> str:
    if share == 0:
        return 'no rehearsal pairs'
    return (f'about {share:.0%} of the training draws are rehearsal pairs of the simulated '
            'streams the shipped weights trained on (against forgetting)')  # fmt: skip


def _stages(minutes: dict[str, float]) -> str:
    return ', '.join(f'{name} {value:.1f}' for name, value in minutes.items() if name != 'total')


def _mean(stats: dict, digits: int) -> str:
    return '-' if stats['mean'] is None else f'{stats["mean"]:.{digits}f}'
