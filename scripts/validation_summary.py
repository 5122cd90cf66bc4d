"""Summarise a ``scripts/validation_check.sh`` folder: one table row per part, then per set.

    python scripts/validation_summary.py OUT [OUT ...]

Wide and close: pairs the product registers (its mutual matches; the protocol's count in
brackets), the poses its acceptance rule hands on (right / wrong / flipped, RRE > 90 deg: a
choice must not buy registrations with wrong poses) and the mean over sets of MS@1m (each set
weighs the same),
from each set's latest ``skd_replay`` run (its one detector at its one K; a wide seed's runs lie
in ``wide_sN/replay/``, ``scripts/wide_validation.sh``'s layout); the walk: loops,
wrong loops, loop recall, ATE of the odometry alone and with the loops; the relocalisation:
scans localised (and of those over the map), place recall@1.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

# product registered, protocol registered, pairs, MS@1m, accepted right, wrong, flipped
Row = tuple[int, int, int, float, int, int, int]


def replay_row(run: Path) -> Row:
    """Return the ``Row`` of an ``skd_replay`` run (its one detector, one K).

    Runs from before the product's own matching count the protocol's poses for both.
    """
    detectors = json.loads((run / 'latest' / 'results.json').read_text())['detectors']
    (by_k,) = detectors.values()
    (row,) = by_k.values()
    registration, accepted = row['registration'], row['accepted']
    product = accepted.get('registered', registration['successes'])
    return (product, registration['successes'], registration['pairs'], row['matching_score_1m'],
            accepted['right'], accepted['wrong'], accepted['flipped'])  # fmt: skip


def split_rows(folder: Path) -> dict[str, Row]:
    """Return each set's ``replay_row`` of a split's folder, by set name."""
    return {d.name: replay_row(d) for d in sorted(folder.iterdir()) if d.is_dir()}


def total(rows: dict[str, Row]) -> str:
    """Return 'registered (protocol) of pairs; right / wrong / flipped, mean MS@1m'.

    The mean weighs each set (and seed) the same.
    """
    product, protocol, pairs, ms, right, wrong, flipped = (
        sum(r[i] for r in rows.values()) for i in range(7)
    )
    return (
        f'{product} ({protocol}) of {pairs}; accepted {right} / {wrong} / {flipped}, '
        f'{ms / len(rows):.4f}'
    )


def per_set(rows: dict[str, Row]) -> str:
    """Return 'name registered(protocol)/MS@1m' per set, '!wrong/flipped' where any."""
    return ' '.join(
        f'{name[:10]}:{r[0]}({r[1]})/{r[3]:.3f}' + (f'!{r[5]}/{r[6]}' if r[5] else '')
        for name, r in rows.items()
    )


def walk_summary(folder: Path) -> str:
    """Return loops, wrong, recall and ATE alone / with loops of an ``skd_odometry_eval`` run."""
    methods = json.loads((folder / 'latest' / 'results.json').read_text())['methods']
    looped = next(m for m in methods.values() if 'loop_closure' in m)
    alone = next(m for m in methods.values() if 'loop_closure' not in m)
    loops = looped['loop_closure']
    return (
        f'{loops["loops"]} loops ({loops["wrong"]} wrong), recall {loops["recall"]:.3f}; '
        f'ATE {alone["errors"]["ate_m"]:.3f} m alone, {looped["errors"]["ate_m"]:.3f} m '
        'with the loops'
    )


def reloc_summary(folder: Path) -> str:
    """Return scans localised, of them in the map, and place recall@1 of ``skd_map localise``."""
    result = json.loads((folder / 'results.json').read_text())
    return (
        f'{result["localised"]} of {result["scans"]} localised ({result["localised_in_map"]} of '
        f'{result["in_map"]} over the map), recall@1 {result["place_recall"]["@1"]:.3f}'
    )


def main(argv: list[str]) -> int:
    """Print the table of the folders ``argv``; 2 without any."""
    if not argv:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    print('| run | part | registered (protocol); accepted right / wrong / flipped, mean MS@1m '
          '/ the walk / relocalisation | per set |')  # fmt: skip
    print('|---|---|---|---|')
    for out in map(Path, argv):
        seeds = []
        for part in sorted(p for p in out.iterdir() if p.name.startswith(('wide', 'close'))):
            rows = split_rows(part / 'replay' if part.name.startswith('wide_s') else part)
            print(f'| {out} | {part.name} | {total(rows)} | {per_set(rows)} |')
            seeds += [rows] if part.name.startswith('wide_s') else []
        if len(seeds) > 1:
            pooled = {
                f'{k}:{name}': row for k, rows in enumerate(seeds) for name, row in rows.items()
            }
            print(f'| {out} | wide, {len(seeds)} seeds | {total(pooled)} | |')
        if (out / 'walk').is_dir():
            print(f'| {out} | walk | {walk_summary(out / "walk")} | |')
        if (out / 'reloc' / 'results.json').is_file():
            print(f'| {out} | reloc | {reloc_summary(out / "reloc")} | |')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
