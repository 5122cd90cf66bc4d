"""Reports of a results dict (``skd_ros.evaluation``): summary.md tables and PNG plots.

The registration table has the paper's columns (Table "Geometric registration", RTE, RRE,
success rate, average iterations, inlier ratio); the paper's own rows are quoted beside ours,
labelled as the paper's, on the paper's datasets (Tinchev et al., RA-L 2021, Table
``tab:geom_errors`` of ``../shared/paper/skd_paper.tex``). They are quoted numbers, never
measured here.

Field-tool references that are not a detector + descriptor of ours (``results['references']``,
KISS-Matcher) get registration and time rows only: matching score and repeatability are not
defined for them, and the tables say so.

Odometry (``skd_ros.odometry_evaluation``): ``odometry_markdown`` and ``plot_trajectories``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

from skd_ros.formatting import number, percent

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402 (after the backend choice)

# (dataset, detector + descriptor, RTE m, RRE deg, success %, iterations, inlier %), quoted from
# the paper's Table (skd_paper.tex, tab:geom_errors); '*' = the paper's evaluation of that method.
PAPER_TABLE = (
    ('Oxford', 'ELF + 3DFeatNet *', '0.42 +- 0.31', '1.66 +- 1.09', '86.49 %', '9788', '5.3 %'),
    ('Oxford', '3DFeatNet + 3DFeatNet *', '0.30 +- 0.25', '1.07 +- 0.85', '97.64 %', '3083',
     '12.9 %'),
    ('Oxford', 'USIP + 3DFeatNet *', '0.29 +- 0.26', '0.96 +- 0.77', '98.74 %', '823', '21.0 %'),
    ('Oxford', 'DH3D + 3DFeatNet', '0.28', '1.04', '98.2 %', '2908', '-'),
    ('Oxford', 'SKD + 3DFeatNet', '0.31 +- 0.27', '1.11 +- 0.89', '97.64 %', '393', '32.7 %'),
    ('KITTI', '3DFeatNet + 3DFeatNet *', '0.142 +- 0.120', '0.533 +- 0.410', '97.80 %', '3917',
     '12.7 %'),
    ('KITTI', 'USIP + 3DFeatNet *', '0.203 +- 0.193', '0.637 +- 0.517', '97.12 %', '5324',
     '11.0 %'),
    ('KITTI', 'SKD + 3DFeatNet', '0.140 +- 0.134', '0.579 +- 0.480', '96.52 %', '594', '32.2 %'),
)  # fmt: skip


_MATCHING = {
    'mutual': 'mutual nearest-neighbour descriptor matches',
    'nearest': "every target keypoint's nearest descriptor (the protocol's matches)",
}


def registration_rows(results: dict) -> list[str]:
    """Markdown rows of our registration results in the paper's columns."""
    rows = []
    for method, per_k in results['detectors'].items():
        for k, entry in per_k.items():
            reg = entry['registration']
            rows.append(
                f'| ours: {results.get("dataset", "input")} | {_label(method)} | {k} | '
                f'{_pm(reg["rte_m"], 3)} | {_pm(reg["rre_deg"], 3)} | '
                f'{100 * reg["success_rate"]:.2f} % ({reg["successes"]}/{reg["pairs"]}) | '
                f'{number(reg["iterations_mean"], 0)} | {percent(reg["inlier_ratio_mean"])} |'
            )
    for name, entry in results.get('references', {}).items():
        reg = entry['registration']
        rows.append(
            f'| ours: {results.get("dataset", "input")} | {_reference_label(name)} | - | '
            f'{_pm(reg["rte_m"], 3)} | {_pm(reg["rre_deg"], 3)} | '
            f'{100 * reg["success_rate"]:.2f} % ({reg["successes"]}/{reg["pairs"]}) | '
            '- (no RANSAC) | - |'
        )
    return rows


def accepted_rows(results: dict) -> list[str]:
    """Markdown rows of the accepted-pose counts (runs written before they existed: none)."""
    rows = []
    for method, per_k in results['detectors'].items():
        for k, entry in per_k.items():
            if 'accepted' not in entry:
                continue
            a = entry['accepted']
            registered = f'{a["registered"]}/{a["pairs"]}' if 'registered' in a else '-'
            rows.append(
                f'| {_label(method)} | {k} | {registered} | {a["accepted"]}/{a["pairs"]} | '
                f'{a["right"]} | {a["wrong"]} | {a["flipped"]} |'
            )
    return rows


def summary_markdown(results: dict, title: str = 'skd_replay results') -> str:
    """Render summary.md: registration (paper columns, paper rows), matching, timing."""
    header = (
        '| data | detector + descriptor | K | RTE (m) | RRE (deg) | success rate | avg # iter | '
        'inlier ratio |\n|---|---|---|---|---|---|---|---|'
    )
    paper = [
        f'| paper: {data} (their data) | {name} | - | {rte} | {rre} | {ok} | {it} | {inl} |'
        for data, name, rte, rre, ok, it, inl in PAPER_TABLE
    ]
    lines = [
        f'# {title}',
        '',
        f'{results["pairs"]} pairs evaluated, {results.get("pairs_skipped", 0)} skipped. '
        'Success: RTE <= 2 m and geodesic RRE <= 5 deg; RTE/RRE mean +- std over successes; '
        'iterations and inlier ratio averaged over successes.',
        '',
        "## Registration (the paper's table, our rows first)",
        '',
        "Rows marked 'paper' are the paper's published numbers on its own datasets (Oxford "
        'RobotCar, KITTI at the 3DFeat-Net protocol), quoted, not measured here; K there is '
        'not stated per row. Our RRE is the geodesic angle.',
        '',
        header,
        *registration_rows(results),
        *paper,
        '',
        "## The product's registration (what skd_registration would hand on)",
        '',
        f'RANSAC as above on {_MATCHING[results.get("product_matching", "nearest")]} '
        "(`skd_registration`'s `mutual`); registered: within the success bounds; accepted: "
        'kept by the acceptance rule of `skd_registration` (distinct inliers, inlier ratio, '
        'keypoint overlap, and cloud overlap as with its `icp_refine`: '
        '`skd_ros.registration.accept`); wrong: accepted but outside the success bounds; '
        'flipped: accepted with RRE > 90 deg.',
        '',
        '| detector + descriptor | K | registered | accepted | right | wrong | flipped |',
        '|---|---|---|---|---|---|---|',
        *accepted_rows(results),
        '',
        '## Matching score and repeatability',
        '',
        '| detector + descriptor | K | matching score @1 m | @0.5 m | @2 m | repeatability '
        '@0.5 m |',
        '|---|---|---|---|---|---|',
    ]
    for method, per_k in results['detectors'].items():
        for k, entry in per_k.items():
            curve = entry['matching_curve']
            lines.append(
                f'| {_label(method)} | {k} | {entry["matching_score_1m"]:.3f} | '
                f'{_curve_at(curve, 0.5):.3f} | {_curve_at(curve, 2.0):.3f} | '
                f'{entry["repeatability_0.5m"]:.3f} |'
            )
    for name in results.get('references', {}):
        lines.append(f'| {_reference_label(name)} | - | not defined (no keypoints + descriptors '
                     'of ours to score) | - | - | not defined |')  # fmt: skip
    lines += [
        '',
        '## Time per scan (ms, mean over pairs, measured on the source scan)',
        '',
        '| detector + descriptor | K | preprocess | detect | describe | RANSAC |',
        '|---|---|---|---|---|---|',
    ]
    for method, per_k in results['detectors'].items():
        for k, entry in per_k.items():
            t = entry['time_ms']
            lines.append(
                f'| {_label(method)} | {k} | {entry.get("preprocess_ms", 0.0):.0f} | '
                f'{t["detect"]:.0f} | {t["describe"]:.0f} | {t["ransac"]:.0f} |'
            )
    for name, entry in results.get('references', {}).items():
        t = entry['time_per_pair_ms']
        lines += ['', f'{_reference_label(name)}: {t["wall"]:.0f} ms wall, {t["cpu"]:.0f} ms CPU '
                  'per pair (the whole pair: voxel grid, features of both scans, matching, '
                  'solver).']  # fmt: skip
    if 'run' in results:
        run = results['run']
        lines += [
            '',
            f'Run: {run["elapsed_s"]:.1f} s wall, {run["cpu_s"]:.1f} s CPU, '
            f'{run["scans_per_s"]:.2f} input scans/s, load average {run["load_average"]} on '
            f'{run["cpus"]} CPUs.',
        ]
    return '\n'.join(lines) + '\n'


def plot_matching_curve(results: dict, path: str | Path) -> None:
    """Plot matching score vs distance threshold (0.1-10 m), one line per method, at each K."""
    ks = _ks(results)
    fig, axes = plt.subplots(1, len(ks), figsize=(3.2 * len(ks) + 0.8, 3.0), squeeze=False)
    for ax, k in zip(axes[0], ks, strict=True):
        for method, per_k in results['detectors'].items():
            if k in per_k:
                curve = per_k[k]['matching_curve']
                ax.plot([float(d) for d in curve], list(curve.values()), label=_label(method))
        ax.set(title=f'K = {k}', xlabel='distance threshold (m)', xscale='log', ylim=(0, 1))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel('matching score')
    axes[0][-1].legend(fontsize=7)
    _save(fig, path)


def plot_vs_k(results: dict, key: str, ylabel: str, path: str | Path) -> None:
    """Plot ``matching_score_1m`` or ``repeatability_0.5m`` vs K, one line per method."""
    fig, ax = plt.subplots(figsize=(4.2, 3.0))
    for method, per_k in results['detectors'].items():
        ks = sorted(per_k, key=int)
        ax.plot([int(k) for k in ks], [per_k[k][key] for k in ks], 'o-', label=_label(method))
    ax.set(xlabel='number of keypoints K', ylabel=ylabel, xscale='log', ylim=(0, None))
    ax.set_xticks(sorted({int(k) for p in results['detectors'].values() for k in p}))
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _save(fig, path)


def write_report(results: dict, run: str | Path, title: str = 'skd_replay results') -> list[Path]:
    """Write summary.md and the three plots into ``run``; return the paths."""
    run = Path(run)
    paths = [run / 'summary.md', run / 'matching_curve.png', run / 'matching_vs_k.png',
             run / 'repeatability_vs_k.png']  # fmt: skip
    paths[0].write_text(summary_markdown(results, title))
    plot_matching_curve(results, paths[1])
    plot_vs_k(results, 'matching_score_1m', 'matching score @1 m', paths[2])
    plot_vs_k(results, 'repeatability_0.5m', 'relative repeatability @0.5 m', paths[3])
    return paths


def odometry_markdown(results: dict, title: str = 'odometry') -> str:
    """Render an odometry evaluation (``skd_ros.odometry_evaluation``): one row per method."""
    lines = [
        f'# {title}',
        '',
        f'{results["scans"]} scans. ATE: RMSE of positions; RPE: RMSE of the error of each '
        'scan-to-scan motion; both trajectories relative to their first pose, nothing else '
        'aligned. KITTI drift: the devkit measure over 100-800 m segments (n/a below 100 m).',
        '',
        '| method | path m | ATE m | RPE m | RPE deg | KITTI drift % / deg per 100 m | '
        'final error m | failed scans | ms per scan wall / CPU |',
        '|---|---|---|---|---|---|---|---|---|',
    ]
    for entry in results['methods'].values():
        e, t = entry['errors'], entry['time_per_scan_ms']
        drift = e['kitti_drift']
        drift_text = (
            'n/a (< 100 m)'
            if drift is None
            else f'{drift["translation_pct"]:.2f} % / {drift["rotation_deg_per_100m"]:.3f}'
        )
        lines.append(
            f'| {entry["label"]} | {e["path_length_m"]:.1f} | {e["ate_m"]:.3f} | '
            f'{e["rpe_m"]:.3f} | {e["rpe_deg"]:.3f} | {drift_text} | {e["final_error_m"]:.3f} | '
            f'{entry["failed_scans"]} | {t["wall"]:.0f} / {t["cpu"]:.0f} |'
        )
    closed = [e for e in results['methods'].values() if 'loop_closure' in e]
    if closed:
        lines += ['', 'Loop closure: a loop is wrong when its transform errs by > 1 m or 5 deg; '
                  'recall: keyframes with an older keyframe within 5 m that got a right loop.',
                  '', '| method | keyframes | loops | wrong | precision | recall |',
                  '|---|---|---|---|---|---|']  # fmt: skip
        for entry in closed:
            loop = entry['loop_closure']
            lines.append(
                f'| {entry["label"]} | {entry["keyframes"]} | {loop["loops"]} | {loop["wrong"]} | '
                f'{number(loop["precision"], 3)} | {number(loop["recall"], 3)} |'
            )
    run = results['run']
    lines += ['', f'Run: {run["elapsed_s"]:.1f} s wall, {run["cpu_s"]:.1f} s CPU (this process),'
              f' load average {run["load_average"]} on {run["cpus"]} CPUs.']  # fmt: skip
    return '\n'.join(lines) + '\n'


def plot_trajectories(
    truth: np.ndarray, estimates: dict[str, np.ndarray], path: str | Path, title: str = ''
) -> None:
    """Top-down (x, y) plot of the ground truth and each estimated trajectory (scan 0 frame)."""
    fig, ax = plt.subplots(figsize=(5.5, 5.0))
    ax.plot(truth[:, 0, 3], truth[:, 1, 3], 'k-', lw=2.5, alpha=0.4, label='ground truth')
    for name, poses in estimates.items():
        poses = np.linalg.inv(poses[0]) @ poses
        ax.plot(poses[:, 0, 3], poses[:, 1, 3], '.-', ms=3, lw=1, label=name)
    ax.plot(0, 0, 'k^', label='start')
    ax.set(title=title, xlabel='x (m)', ylabel='y (m)')
    ax.set_aspect('equal', adjustable='datalim')  # a straight drive stays readable
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _save(fig, path)


def _reference_label(name: str) -> str:
    return {'kiss-matcher': 'KISS-Matcher (its voxels + Faster-PFH, GNC-TLS)'}.get(name, name)


def _ks(results: dict) -> list[str]:
    return sorted({k for per_k in results['detectors'].values() for k in per_k}, key=int)


def _curve_at(curve: dict, d: float) -> float:
    return next(v for key, v in curve.items() if abs(float(key) - d) < 1e-9)


def _label(method: str) -> str:
    detector, _, descriptor = method.partition('+')
    return f'{detector} + {"FPFH" if descriptor == "fpfh" else "3DFeatNet"}'


def _pm(stats: dict, digits: int) -> str:
    if stats['mean'] is None:
        return '-'
    std = '' if stats['std'] is None else f' +- {stats["std"]:.{digits}f}'
    return f'{stats["mean"]:.{digits}f}{std}'


def _save(fig: plt.Figure, path: str | Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
