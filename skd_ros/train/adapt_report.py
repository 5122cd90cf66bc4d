"""What ``skd_train adapt`` writes beside the weights: trajectory, report and model card.

- ``write_trajectory``: the poses of the kept scans (KISS-ICP's, or the ``--poses`` file's) in
  TUM format (``stamp tx ty tz qx qy qz qw``, scan -> first scan) and a top-down plot of all
  scans (training part, held-out tail, dropped scans).
- ``evaluate_weights``: the held-out pairs through ``skd_ros.evaluation.evaluate_pairs`` once
  with the shipped weights and once with the adapted ones (detectors ``skd`` and ``featnet``),
  the shipped default detector ``skd_fast`` (whose student is not adapted), and ISS keypoints
  with oriented FPFH + RANSAC as the classical row. The reference poses are
  the run's (KISS-ICP odometry, not ground truth, unless a poses file was given).
- ``report_markdown``, ``model_card``: the two Markdown files; both name the poses' source.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402 (after the backend choice)
import numpy as np  # noqa: E402

from skd_ros.datasets._geometry import pose_to_xyz_quat  # noqa: E402
from skd_ros.evaluation import EvalPair, EvaluationConfig, evaluate_pairs  # noqa: E402
from skd_ros.metrics import SUCCESS_RRE_DEG, SUCCESS_RTE_M  # noqa: E402
from skd_ros.pipeline import PipelineConfig  # noqa: E402
from skd_ros.registration import RansacConfig  # noqa: E402
from skd_ros.train.adapt_data import KISS_ICP, Odometry, Recording, poses_name  # noqa: E402

LEARNED = ('skd', 'featnet')
DEFAULT = 'skd_fast'  # the shipped default detector (its student is not adapted): a shipped row
CLASSICAL = 'iss+fpfh'


def write_trajectory(recording: Recording, odometry: Odometry, held_out: np.ndarray,
                     folder: Path) -> None:  # fmt: skip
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
    train = odometry.kept & ~held_out
    tail = odometry.kept & held_out
    ax.plot(xyz[:, 0], xyz[:, 1], '-', color='0.7', lw=1)
    ax.plot(xyz[train, 0], xyz[train, 1], '.', ms=4, label=f'training ({train.sum()} scans)')
    ax.plot(xyz[tail, 0], xyz[tail, 1], '.', ms=4, label=f'held out ({tail.sum()} scans)')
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


def evaluate_weights(
    pairs: list[EvalPair],
    featnet: Path,
    skd: Path,
    pipeline: PipelineConfig,
    num_keypoints: int,
    seed: int,
) -> dict[str, dict]:
    """Rows ``'<detector> (shipped|adapted)'`` and the classical row, each a summary at K."""
    base = EvaluationConfig(
        num_keypoints=(num_keypoints,), pipeline=pipeline, ransac=RansacConfig(seed=seed)
    )
    shipped = evaluate_pairs(pairs, replace(base, methods=(*LEARNED, DEFAULT, CLASSICAL)))
    adapted = evaluate_pairs(pairs, replace(
        base,
        methods=LEARNED,
        pipeline=replace(pipeline, featnet_weights=str(featnet), skd_weights=str(skd)),
    ))  # fmt: skip
    key = str(num_keypoints)
    rows = {}
    for method in LEARNED:
        rows[f'{method} (shipped)'] = shipped['detectors'][method][key]
        rows[f'{method} (adapted)'] = adapted['detectors'][method][key]
    rows[f'{DEFAULT} (shipped, the default detector)'] = shipped['detectors'][DEFAULT][key]
    rows['ISS + oriented FPFH (classical)'] = shipped['detectors'][CLASSICAL][key]
    return rows


def results_table(rows: dict[str, dict]) -> str:
    """Render ``evaluate_weights``' rows as the before/after Markdown table."""
    lines = [
        '| method | MS@1m | Rep@0.5m | success | RTE m | RRE deg | inlier ratio |',
        '|---|---|---|---|---|---|---|',
    ]
    for name, r in rows.items():
        reg = r['registration']
        lines.append(
            f'| {name} | {r["matching_score_1m"]:.3f} | {r["repeatability_0.5m"]:.3f} | '
            f'{reg["successes"]}/{reg["pairs"]} | {_mean(reg["rte_m"], 3)} | '
            f'{_mean(reg["rre_deg"], 2)} | {_num(reg["inlier_ratio_mean"], 3)} |'
        )
    return '\n'.join(lines)


def report_markdown(summary: dict, rows: dict[str, dict]) -> str:
    """``report.md``: what was held out, the reference, the table."""
    held = summary['held_out']
    return '\n'.join([
        f'# skd_train adapt: {summary["input"]}',
        '',
        f'Held out: the last {held["fraction"]:.0%} of the recording by time, '
        f'{held["scans"]} scans, {held["pairs"]} pairs {summary["pair_distance_m"][0]:g}-'
        f'{summary["pair_distance_m"][1]:g} m apart (source yawed at random, seed '
        f'{summary["seed"]}); never trained on.',
        reference_note(summary['poses']),
        f'K = {summary["num_keypoints"]} keypoints, {summary["num_candidates"]} candidates, '
        f'RANSAC per the protocol (1 m inliers); success: RTE <= {SUCCESS_RTE_M:g} m and RRE <= '
        f'{SUCCESS_RRE_DEG:g} deg; RTE and RRE are means over successes.',
        '',
        results_table(rows),
        '',
        f'Training: {summary["minutes"]["total"]:.1f} min of a {summary["max_minutes"]:g} min '
        f'budget ({_stages(summary["minutes"])}); {summary["train_pairs"]} training pairs, '
        f'{summary["skd_pairs"]} of them cached for SKD.',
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
        f'{summary["held_out"]["fraction"]:.0%} by time)',
        f'- Pairs: {summary["train_pairs"]} training pairs '
        f'{summary["pair_distance_m"][0]:g}-{summary["pair_distance_m"][1]:g} m apart by '
        f'{poses_name(summary["poses"])} ({summary["skd_pairs"]} cached for SKD), '
        f'{summary["held_out"]["pairs"]} held-out pairs for the report',
        f'- Training: 3DFeat-Net fine-tuned from the shipped weights for '
        f'{summary["featnet_steps"]} steps, then SKD (context + Phi) retrained for it; '
        f'{summary["minutes"]["total"]:.1f} min ({_stages(summary["minutes"])}) of a '
        f'{summary["max_minutes"]:g} min budget on {summary["device"]}',
        f'- Seed: {summary["seed"]}',
        f'- `featnet.pt` sha256 `{summary["featnet_sha256"]}`; `skd.pt` is trained for it',
        f'- Command: `{summary["command"]}`',
        '',
        'Use: `skd_detector --ros-args -p detector:=skd -p featnet_weights:=DIR/featnet.pt '
        '-p skd_weights:=DIR/skd.pt`, or `skd_replay ... --detectors skd --weights '
        'DIR/featnet.pt --skd-weights DIR/skd.pt`. Before/after numbers: `report.md`. The '
        'poses used for training and for the report (`trajectory.tum`) are '
        + ('KISS-ICP odometry, not ground truth.' if summary['poses'] == KISS_ICP else
           f'those of `{summary["poses"]}` (`--poses`), not KISS-ICP odometry.'),
        '',
    ])  # fmt: skip


def reference_note(source: str) -> str:
    """Write the report's line on the reference poses of ``Odometry.source``."""
    if source == KISS_ICP:
        return ('Reference poses: the KISS-ICP odometry of the recording (no ground truth); '
                'errors below are relative to it, not to the truth.')  # fmt: skip
    return (f'Reference poses: {source} (given with --poses, instead of KISS-ICP odometry; the '
            'training pairs were chosen and aligned by them too); errors below are relative to '
            'them, ground truth only as far as they are.')  # fmt: skip


def _stages(minutes: dict[str, float]) -> str:
    return ', '.join(f'{name} {value:.1f}' for name, value in minutes.items() if name != 'total')


def _mean(stats: dict, digits: int) -> str:
    return '-' if stats['mean'] is None else f'{stats["mean"]:.{digits}f}'


def _num(value: float | None, digits: int) -> str:
    return '-' if value is None else f'{value:.{digits}f}'
