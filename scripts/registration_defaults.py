"""Which registration settings suit the default keypoints? A markdown table on stdout.

    .venv/bin/python scripts/registration_defaults.py [--sets runs/wide/sets] [--k 512 1024]
        [--close CLOSE]

The six wide-baseline validation sets of ``scripts/wide_validation.sh`` (its four simulated
pair sets under ``--sets``, made by that script, and the real ``balm_os0_handheld`` and
``hilti_xt32_handheld`` at 1.5-30 m), random yaw (seed 0): the default pipeline's keypoints
at each K, then ``skd_ros.registration.register`` as ``skd_registration`` calls it, per
solver (RANSAC at seeds 0-2, KISS-Matcher's GNC-TLS) and with or without mutual matches, and
its acceptance rule (``registration.accept``, keypoint checks only). Per row: pairs within
the success bounds, poses accepted right / wrong / flipped (RRE > 90 deg), median solve time.
``--close``: the same for close pairs as well (the four simulated worlds at 0.5-3 m under
CLOSE, each a ``skd_simulate --pairs 15 --pair-distance 0.5:3`` set of the same seed, sensor,
world and rig; ``balm_os0_handheld`` at 0.3-1.5 m, 15 pairs; ``rs32_norlab`` consecutive).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from skd_ros.metrics import accepted_table, registration_success
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.registration import RansacConfig, accept, pose_errors, register
from skd_ros.replay_run import ReplayConfig, build_pairs

REAL = Path('../shared/data/real_sequences')
WORLDS = Path(__file__).with_name('validation_worlds.txt')  # the simulated sets, one per line
SIMULATED = tuple(
    line.split()[0] for line in WORLDS.read_text().splitlines() if not line.startswith('#')
)
SOLVES = (  # (row name, solver, mutual, RANSAC seed)
    ('RANSAC (seed 0)', 'ransac', False, 0),
    ('RANSAC (seed 1)', 'ransac', False, 1),
    ('RANSAC (seed 2)', 'ransac', False, 2),
    ('RANSAC, mutual matches (seed 0)', 'ransac', True, 0),
    ('RANSAC, mutual matches (seed 1)', 'ransac', True, 1),
    ('RANSAC, mutual matches (seed 2)', 'ransac', True, 2),
    ('KISS-Matcher solver', 'kiss_matcher', False, 0),
    ('KISS-Matcher solver, mutual matches', 'kiss_matcher', True, 0),
)


def validation_sets(sets: Path, close: bool = False) -> dict[str, ReplayConfig]:
    """Return the replay configs of the six sets: wide (``wide_validation.sh``) or close."""
    yaw = {'random_yaw': True, 'yaw_seed': 0}
    configs = {
        f'sim_{name}': ReplayConfig(
            str(sets / name), pairs_file=str(sets / name / 'pairs.txt'), **yaw
        )
        for name in SIMULATED
    }
    balm, hilti, rs32 = (REAL / name for name in ('balm_os0_handheld', 'hilti_xt32_handheld',
                                                  'rs32_norlab'))  # fmt: skip
    if close:
        configs['balm'] = ReplayConfig(
            str(balm),
            poses_file=str(balm / 'poses.txt'),
            pair_mode='distance:0.3:1.5',
            max_pairs=15,
            **yaw,
        )
        configs['rs32'] = ReplayConfig(
            str(rs32), poses_file=str(rs32 / 'poses.txt'), pair_mode='every:1', **yaw
        )
    else:
        for name, folder, poses in (('balm', balm, 'poses.txt'),
                                    ('hilti', hilti, 'poses_icp_refined.txt')):  # fmt: skip
            configs[name] = ReplayConfig(
                str(folder),
                poses_file=str(folder / poses),
                pair_mode='distance:1.5:30',
                max_pairs=20,
                **yaw,
            )
    return {name: config.validate() for name, config in configs.items()}


def keypoints(configs: dict[str, ReplayConfig], k: int) -> list[dict]:
    """Return every pair's keypoints and descriptors from the default pipeline at ``k``."""
    pipeline = Pipeline(PipelineConfig(num_keypoints=k))
    rows = []
    for config in configs.values():
        for pair in build_pairs(config).pairs:
            target, source = pipeline.run(pair.target), pipeline.run(pair.source)
            rows.append({'T': pair.T_target_source, 'target': target, 'source': source})
    return rows


def solve_row(pairs: list[dict], solver: str, mutual: bool, seed: int) -> dict[str, float]:
    """Return ``metrics.accepted_table``, the pairs registered and the median solve time."""
    rte, rre, accepted, times = [], [], [], []
    for pair in pairs:
        source, target = pair['source'], pair['target']
        start = time.perf_counter()
        result = register(source.xyz, source.descriptor, target.xyz, target.descriptor,
                          RansacConfig(seed=seed), mutual=mutual, solver=solver)  # fmt: skip
        times.append(1000 * (time.perf_counter() - start))
        errors = pose_errors(result.transform, pair['T'])
        rte.append(errors.rte_m)
        rre.append(errors.rre_deg)
        accepted.append(accept(result, source.xyz, target.xyz)[0])
    rte, rre = np.array(rte), np.array(rre)
    return {
        **accepted_table(rte, rre, accepted),
        'success': int(registration_success(rte, rre).sum()),
        'ms': float(np.median(times)),
    }


def main(argv: list[str] | None = None) -> int:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sets', type=Path, default=Path('runs/wide/sets'),
                    help="wide_validation.sh's OUT/sets")  # fmt: skip
    ap.add_argument('--k', type=int, nargs='+', default=[512, 1024])
    ap.add_argument('--close', type=Path, help='the simulated close-pair sets (docstring)')
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    groups = {'wide': validation_sets(args.sets)}
    if args.close:
        groups['close'] = validation_sets(args.close, close=True)
    print(
        '| pairs | K | solve | registered | accepted: right / wrong / flipped | median solve ms |'
    )
    print('|---|---|---|---|---|---|')
    for group, configs in groups.items():
        for k in args.k:
            pairs = keypoints(configs, k)
            for name, solver, mutual, seed in SOLVES:
                row = solve_row(pairs, solver, mutual, seed)
                accepted = f'{row["right"]} / {row["wrong"]} / {row["flipped"]}'
                print(f'| {group} | {k} | {name} | {row["success"]}/{len(pairs)} | {accepted} | '
                      f'{row["ms"]:.0f} |', flush=True)  # fmt: skip
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
