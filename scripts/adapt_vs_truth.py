"""Score shipped and adapted SKD weights against true poses on ``skd_train adapt`` held-out pairs.

    .venv/bin/python scripts/adapt_vs_truth.py RECORDING TRUE_POSES RUN_DIR [RUN_DIR ...]

RECORDING: the KITTI-style folder the runs adapted on; TRUE_POSES: its KITTI poses file (e.g. the
simulator's ``poses.txt``); RUN_DIR: ``skd_train adapt`` outputs. For each run's held-out pairs
(the same pairs and seed-0 yaws as its report) prints the shipped rows (the default
``skd_fast`` and SKD) and every run's adapted rows, scored against TRUE_POSES instead of the
transforms the run trained with: what training on the odometry's transforms instead of true
poses costs. A bench script (numbers for docs/benchmarks.md, "Adaptation").
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from skd_ros.datasets.kitti import read_kitti_poses
from skd_ros.pipeline import PipelineConfig
from skd_ros.train.adapt_data import eval_pairs, pair_transforms, read_recording
from skd_ros.train.adapt_report import evaluate_weights, results_table

DETECTORS = ('skd_fast', 'skd')


def main(argv: list[str]) -> int:
    """Print one table per run's held-out pairs."""
    if len(argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    recording, poses, runs = argv[0], argv[1], [Path(r) for r in argv[2:]]
    rec = read_recording(recording, None, 100_000)
    truth = read_kitti_poses(poses)
    for held_out in runs:
        result = json.loads((held_out / 'results.json').read_text())
        pairs = [(p['i'], p['j']) for p in result['rows']['skd (adapted)']['per_pair']]
        pairs_yawed = eval_pairs(rec, pair_transforms(truth, pairs), 0)
        rows = {}
        for run in runs:
            got = evaluate_weights(pairs_yawed, run, PipelineConfig(), 512, 0)
            for name in DETECTORS:
                rows.setdefault(f'{name} (shipped)', got[f'{name} (shipped)'])
            for name in DETECTORS:
                rows[f'{name} (adapted: {run.name})'] = got[f'{name} (adapted)']
        print(f'held-out pairs of {held_out.name}, against {poses}:\n')
        print(results_table(rows) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
