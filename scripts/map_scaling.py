"""Map memory and search time against map size: one real map tiled out to N keyframes.

    .venv/bin/python scripts/map_scaling.py MAP.mcap [--sizes 100,500,1000,2000,4000]

The keyframes of MAP (e.g. from `skd_map build`) are repeated, each copy shifted 1 km, until
the map has N; for each N it reports the map's bytes (keyframes, place index, the localiser's
map-frame keypoints), the file's size and load time, and the median time of the place query
and of one global localisation (query + 5 registrations + keypoint ICP) of a map keyframe.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from skd_ros.mapping.keyframes import Keyframe, KeypointMap
from skd_ros.mapping.localise import Localiser
from skd_ros.mapping.map_file import load_map, save_map


def tiled(source: KeypointMap, size: int) -> KeypointMap:
    """Return ``source``'s keyframes repeated to ``size``, each copy 1 km further along x."""
    out = KeypointMap(source.map_frame, info=dict(source.info))
    for n in range(size):
        k = source.keyframes[n % len(source)]
        pose = k.pose.copy()
        pose[0, 3] += 1000.0 * (n // len(source))
        out.add(Keyframe(n, k.frame_id, pose, k.xyz, k.score, k.descriptor))
    return out


def main() -> None:
    """Print the table of the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('map')
    ap.add_argument('--sizes', default='100,500,1000,2000,4000')
    ap.add_argument('--queries', type=int, default=10)
    args = ap.parse_args()
    source = load_map(args.map)
    rng = np.random.default_rng(0)
    print(
        '| keyframes | MB in memory | MB per 100 keyframes | file MB | load s | place query ms '
        '| global localisation ms |\n|---|---|---|---|---|---|---|'
    )
    for size in (int(s) for s in args.sizes.split(',')):
        keypoint_map = tiled(source, size)
        with tempfile.TemporaryDirectory() as tmp:
            path = save_map(keypoint_map, Path(tmp) / 'map.mcap')
            started = time.perf_counter()
            load_map(path)
            load_s, file_mb = time.perf_counter() - started, path.stat().st_size / 2**20
        localiser = Localiser(keypoint_map)
        memory = keypoint_map.nbytes + localiser.place.nbytes
        memory += sum(x.nbytes for x in localiser._in_map)
        query_ms, global_ms = [], []
        for i in rng.choice(len(source), args.queries):
            k = source.keyframes[int(i)]
            vector = localiser.place.describe(k.xyz, k.descriptor)
            started = time.perf_counter()
            localiser.place.query(vector, 5)
            query_ms.append(1000 * (time.perf_counter() - started))
            localiser._last = None  # force the global search
            started = time.perf_counter()
            localiser.localise(k.xyz, k.descriptor)
            global_ms.append(1000 * (time.perf_counter() - started))
        mb = memory / 2**20
        print(
            f'| {size} | {mb:.1f} | {100 * mb / size:.2f} | {file_mb:.1f} | {load_s:.2f} | '
            f'{statistics.median(query_ms):.2f} | {statistics.median(global_ms):.0f} |'
        )


if __name__ == '__main__':
    main()
