"""Score ``skd_train adapt`` outputs on the forgetting guard's pairs, beside the shipped weights.

    .venv/bin/python scripts/adapt_guard_check.py CACHE RUN_DIR [RUN_DIR ...]

CACHE: a folder for the guard's cached pairs (one per 3DFeat-Net, reused); RUN_DIR: ``skd_train
adapt`` outputs (``featnet.pt``, ``skd.pt``, ``skd_fast.pt``). Prints, per run and detector, the
matching score on the guard's pairs (the defaults of ``AdaptConfig``: 24 pairs, 4096
candidates, K 512, seed 0) and its change against the shipped weights, to set beside kitti00: does
the guard see what kitti00 sees? A bench script, for docs/RESULTS.md (issue 12).
"""

from __future__ import annotations

import sys
from pathlib import Path

from skd_ros.nn.featnet import DEFAULT_WEIGHTS
from skd_ros.nn.skd import DEFAULT_SKD_WEIGHTS, SkdNet, file_sha256
from skd_ros.nn.skd_fast import DEFAULT_FAST_WEIGHTS, SkdFastNet
from skd_ros.train.adapt import AdaptConfig
from skd_ros.train.adapt_data import write_guard_cache
from skd_ros.train.fast_loop import add_features, fast_matching_score
from skd_ros.train.skd_data import SkdDataConfig, load_pairs
from skd_ros.train.skd_loop import skd_matching_score


def guard_scores(cache: Path, featnet: Path, skd: Path, fast: Path) -> dict[str, float]:
    """Return the matching scores of SKD and the student (with ``featnet``) on the guard pairs."""
    d = AdaptConfig(input='')
    data = SkdDataConfig(featnet_weights=str(featnet), num_candidates=d.num_candidates,
                         seed=d.seed, threads=d.threads)  # fmt: skip
    pairs = load_pairs(write_guard_cache(data, cache / file_sha256(featnet)[:12], d.guard_pairs))
    student = SkdFastNet.load(fast)
    add_features(student, pairs)
    return {
        'skd': skd_matching_score(SkdNet.load(skd), pairs, d.num_keypoints),
        'skd_fast': fast_matching_score(student, pairs, d.num_keypoints),
    }


def main(argv: list[str]) -> int:
    """Print one row per run and detector."""
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    cache, runs = Path(argv[0]), [Path(r) for r in argv[1:]]
    shipped = guard_scores(cache, DEFAULT_WEIGHTS, DEFAULT_SKD_WEIGHTS, DEFAULT_FAST_WEIGHTS)
    print('| weights | skd guard MS | change | skd_fast guard MS | change |')
    print('|---|---|---|---|---|')
    print(f'| shipped | {shipped["skd"]:.3f} | | {shipped["skd_fast"]:.3f} | |')
    for run in runs:
        scores = guard_scores(cache, run / 'featnet.pt', run / 'skd.pt', run / 'skd_fast.pt')
        cells = ' | '.join(
            f'{scores[name]:.3f} | {100 * (scores[name] / shipped[name] - 1):+.1f} %'
            for name in ('skd', 'skd_fast')
        )
        print(f'| {run} | {cells} |')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
