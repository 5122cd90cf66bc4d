"""Which registration settings suit the default keypoints? Markdown tables on stdout.

    .venv/bin/python scripts/registration_defaults.py [--sets runs/wide/sets] [--k 512]
        [--seeds 0 1 2] [--close CLOSE]

The six wide-baseline validation sets of ``scripts/wide_validation.sh`` (its four simulated
pair sets under ``--sets``, made by that script, and the real ``balm_os0_handheld`` and
``hilti_xt32_handheld`` at 1.5-30 m), random yaw; each seed draws the yaws, the pipeline's
subsample and RANSAC's samples, as ``skd_replay --seed`` does. The default pipeline's keypoints
at each K, then ``skd_ros.registration.register`` as ``skd_registration`` calls it, per solver
(RANSAC, KISS-Matcher's GNC-TLS) with or without mutual matches, and the acceptance rule
(``registration.accept``, keypoint checks only). Table 1, per solve: pairs within the success
bounds (per seed and summed), poses accepted right / wrong / flipped (RRE > 90 deg) under the
default rule, median solve time. Table 2, for the product's solve (``PRODUCT_MUTUAL``, RANSAC):
the poses each acceptance rule (``min_inliers`` x ``min_keypoint_overlap``) lets through.
``--close``: the same for close pairs as well (the four simulated worlds at 0.5-3 m under
CLOSE, each a ``skd_simulate --pairs 15 --pair-distance 0.5:3`` set of the same seed, sensor,
world and rig; ``balm_os0_handheld`` at 0.3-1.5 m, 15 pairs; ``rs32_norlab`` consecutive).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import time
from pathlib import Path

import numpy as np
import torch

from skd_ros.metrics import accepted_table, registration_success
from skd_ros.pipeline import Pipeline, PipelineConfig
from skd_ros.registration import (
    PRODUCT_MUTUAL,
    AcceptanceConfig,
    RansacConfig,
    accept,
    pose_errors,
    register,
)
from skd_ros.replay_run import ReplayConfig, build_pairs

REAL = Path('../shared/data/real_sequences')
WORLDS = Path(__file__).with_name('validation_worlds.txt')  # the simulated sets, one per line
SIMULATED = tuple(
    line.split()[0] for line in WORLDS.read_text().splitlines() if not line.startswith('#')
)
SOLVES = (  # (row name, solver, mutual)
    ('RANSAC', 'ransac', False),
    ('RANSAC, mutual matches', 'ransac', True),
    ('KISS-Matcher solver', 'kiss_matcher', False),
    ('KISS-Matcher solver, mutual matches', 'kiss_matcher', True),
)
MIN_INLIERS = (10, 14, 18)
MIN_KEYPOINT_OVERLAP = (0.15, 0.2, 0.25)


def validation_sets(sets: Path, close: bool = False) -> dict[str, ReplayConfig]:
    """Return the replay configs of the six sets: wide (``wide_validation.sh``) or close."""
    configs = {
        f'sim_{name}': ReplayConfig(
            str(sets / name), pairs_file=str(sets / name / 'pairs.txt'), random_yaw=True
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
            random_yaw=True,
        )
        configs['rs32'] = ReplayConfig(
            str(rs32), poses_file=str(rs32 / 'poses.txt'), pair_mode='every:1', random_yaw=True
        )
    else:
        for name, folder, poses in (('balm', balm, 'poses.txt'),
                                    ('hilti', hilti, 'poses_icp_refined.txt')):  # fmt: skip
            configs[name] = ReplayConfig(
                str(folder),
                poses_file=str(folder / poses),
                pair_mode='distance:1.5:30',
                max_pairs=20,
                random_yaw=True,
            )
    return {name: config.validate() for name, config in configs.items()}


def keypoints(configs: dict[str, ReplayConfig], k: int, seed: int) -> list[dict]:
    """Return every pair's keypoints from the default pipeline at ``k``, yaws of ``seed``."""
    pipeline = Pipeline(PipelineConfig(num_keypoints=k, seed=seed))
    rows = []
    for config in configs.values():
        for pair in build_pairs(dataclasses.replace(config, yaw_seed=seed)).pairs:
            target, source = pipeline.run(pair.target), pipeline.run(pair.source)
            rows.append({'T': pair.T_target_source, 'target': target, 'source': source})
    return rows


def solve(pairs: list[dict], solver: str, mutual: bool, seed: int) -> list[dict]:
    """Register every pair; per pair the result, its pose errors and the solve time."""
    solved = []
    for pair in pairs:
        source, target = pair['source'], pair['target']
        start = time.perf_counter()
        result = register(source.xyz, source.descriptor, target.xyz, target.descriptor,
                          RansacConfig(seed=seed), mutual=mutual, solver=solver)  # fmt: skip
        ms = 1000 * (time.perf_counter() - start)
        errors = pose_errors(result.transform, pair['T'])
        solved.append({'pair': pair, 'result': result, 'errors': errors, 'ms': ms})
    return solved


def _errors(solved: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """RTE (m) and RRE (deg) of the solved pairs."""
    rte = np.array([s['errors'].rte_m for s in solved])
    rre = np.array([s['errors'].rre_deg for s in solved])
    return rte, rre


def accepted(solved: list[dict], rule: AcceptanceConfig) -> dict[str, int]:
    """``metrics.accepted_table`` of the solved pairs under ``rule``."""
    kept = [
        accept(s['result'], s['pair']['source'].xyz, s['pair']['target'].xyz, rule)[0]
        for s in solved
    ]
    return accepted_table(*_errors(solved), kept)


def registered(solved: list[dict]) -> int:
    """Pairs within the protocol's success bounds."""
    return int(registration_success(*_errors(solved)).sum())


def rule_rows(group: str, k: int, solved: list[dict]) -> list[str]:
    """Table 2's rows: the poses each acceptance rule of the grid lets through."""
    rows = []
    for inliers, overlap in itertools.product(MIN_INLIERS, MIN_KEYPOINT_OVERLAP):
        table = accepted(solved, AcceptanceConfig(min_inliers=inliers,
                                                  min_keypoint_overlap=overlap))  # fmt: skip
        rows.append(f'| {group} | {k} | {inliers} | {overlap} | {table["accepted"]} of '
                    f'{len(solved)} | {_counts(table)} |')  # fmt: skip
    return rows


def _counts(table: dict[str, int]) -> str:
    return f'{table["right"]} / {table["wrong"]} / {table["flipped"]}'


def main(argv: list[str] | None = None) -> int:
    """Print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sets', type=Path, default=Path('runs/wide/sets'),
                    help="wide_validation.sh's OUT/sets")  # fmt: skip
    ap.add_argument('--k', type=int, nargs='+', default=[512])
    ap.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    ap.add_argument('--close', type=Path, help='the simulated close-pair sets (docstring)')
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    groups = {'wide': validation_sets(args.sets)}
    if args.close:
        groups['close'] = validation_sets(args.close, close=True)
    seeds = ' / '.join(map(str, args.seeds))
    print(f'| pairs | K | solve | registered, seeds {seeds} | accepted (the default rule): '
          'right / wrong / flipped | median solve ms |')  # fmt: skip
    print('|---|---|---|---|---|---|', flush=True)
    rules = []
    for group, configs in groups.items():
        for k in args.k:
            pairs = {seed: keypoints(configs, k, seed) for seed in args.seeds}
            for name, solver, mutual in SOLVES:
                solved = {seed: solve(pairs[seed], solver, mutual, seed) for seed in args.seeds}
                pooled = [s for seed in args.seeds for s in solved[seed]]
                per_seed = ' / '.join(str(registered(solved[seed])) for seed in args.seeds)
                print(f'| {group} | {k} | {name} | {per_seed} = {registered(pooled)} of '
                      f'{len(pooled)} | {_counts(accepted(pooled, AcceptanceConfig()))} | '
                      f'{np.median([s["ms"] for s in pooled]):.0f} |', flush=True)  # fmt: skip
                if solver == 'ransac' and mutual == PRODUCT_MUTUAL:
                    rules += rule_rows(group, k, pooled)
    matches = 'mutual matches' if PRODUCT_MUTUAL else "the protocol's matches"
    print(f"\nThe product's solve (RANSAC on {matches}), seeds {seeds}, per acceptance rule:\n")
    print('| pairs | K | min_inliers | min_keypoint_overlap | accepted | '
          'right / wrong / flipped |')  # fmt: skip
    print('|---|---|---|---|---|---|')
    print('\n'.join(rules))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
