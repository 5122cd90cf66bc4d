"""Collect ``skd_replay`` runs into one held-out-sensor table (markdown, on stdout).

    .venv/bin/python scripts/heldout_table.py NAME=RUN_DIR [NAME=RUN_DIR ...]

RUN_DIR: a folder ``skd_replay --out`` wrote (``results.json``; ``latest`` links work). One row
per detector + descriptor and KISS-Matcher: registration success (the protocol's; then the
product's, on its mutual matches, and the poses its acceptance rule lets through: right /
wrong / flipped), RTE / RRE over the protocol's successes,
matching score @1 m and repeatability @0.5 m at K = 512, and, for every ``X`` with an
``X+fpfh`` row, the matching score of the 3DFeat-Net descriptor over FPFH's at X's keypoints.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

K = '512'


def _registration(reg: dict) -> str:
    """``n/N (rate)``, RTE and RRE means over the successes."""
    cells = f'{reg["successes"]}/{reg["pairs"]} | '
    if reg['successes']:
        return cells + f'{reg["rte_m"]["mean"]:.3f} | {reg["rre_deg"]["mean"]:.2f}'
    return cells + '- | -'


def _product(result: dict) -> str:
    """``n/N; r / w / f``: the product's registered pairs, its accepted right / wrong / flipped."""
    accepted = result.get('accepted', {})
    if 'registered' not in accepted:
        return '-'
    return (f'{accepted["registered"]}/{accepted["pairs"]}; {accepted["right"]} / '
            f'{accepted["wrong"]} / {accepted["flipped"]}')  # fmt: skip


def rows(name: str, results: dict) -> list[str]:
    """Markdown rows of one run."""
    out = []
    detectors = results['detectors']
    for method, by_k in detectors.items():
        result = by_k[K]
        ratio = ''
        if f'{method}+fpfh' in detectors:
            fpfh = detectors[f'{method}+fpfh'][K]['matching_score_1m']
            ratio = f'{result["matching_score_1m"] / max(fpfh, 1e-9):.2f}x'
        out.append(
            f'| {name} | {method} | {_registration(result["registration"])} | '
            f'{_product(result)} | '
            f'{result["matching_score_1m"]:.3f} | {result["repeatability_0.5m"]:.3f} | {ratio} |'
        )
    for reference, result in (results.get('references') or {}).items():
        out.append(
            f'| {name} | {reference} | {_registration(result["registration"])} | - | - | - | |'
        )
    return out


def main(argv: list[str]) -> int:
    """Print the table of the NAME=RUN_DIR arguments."""
    if not argv or any('=' not in a for a in argv):
        print(__doc__, file=sys.stderr)
        return 2
    print("| set | method | success | RTE (m) | RRE (deg) | product: registered; accepted right / "
          "wrong / flipped | "
          "MS@1m | rep@0.5m | MS / FPFH's |")  # fmt: skip
    print('|---|---|---|---|---|---|---|---|---|')
    for arg in argv:
        name, run = arg.split('=', 1)
        path = Path(run) / 'results.json'
        if not path.is_file():
            print(f'heldout_table: {path}: no results', file=sys.stderr)
            return 2
        print('\n'.join(rows(name, json.loads(path.read_text()))))
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
