#!/usr/bin/env bash
# Seconds per 3DFeat-Net training step: live simulation in fp32 (the loop before the pair cache)
# against the pair cache in fp32 and in bf16 autocast, on the same machine in one go.
#
#   bash scripts/featnet_step_bench.sh CACHE [OUT] [STEPS]
#
# CACHE: a `skd_train pairs` folder of the zoo sources. Each variant fine-tunes the shipped
# weights for STEPS (default 20) steps of 2 triplets, half simulated, 2 threads; the table gives
# the median step time after the first 2 steps (log.jsonl's `seconds`, setup excluded).
set -euo pipefail
cd "$(dirname "$0")/.."
CACHE=$1
OUT=${2:-runs/step_bench}
STEPS=${3:-20}
BIN=${BIN:-.venv/bin}
COMMON=(--init-weights skd_ros/weights/featnet.pt --stage1-steps 0 --sim-fraction 0.5
  --sim-sources zoo --corr-weight 1.0 --orient-weight 1.0 --lr 1e-4 --threads 2
  --max-steps "$STEPS" --val-every 1000 --val-triplets 1)
rm -rf "$OUT"
"$BIN/skd_train" featnet "${COMMON[@]}" --precision fp32 --out "$OUT/live_fp32"
"$BIN/skd_train" featnet "${COMMON[@]}" --precision fp32 --pair-cache "$CACHE" \
  --out "$OUT/cache_fp32"
"$BIN/skd_train" featnet "${COMMON[@]}" --precision bf16 --pair-cache "$CACHE" \
  --out "$OUT/cache_bf16"
"$BIN/python" - "$OUT" <<'PY'
import json, statistics, sys
from pathlib import Path

print('| variant | s per step (median, steps 3+) |\n|---|---|')
for run in ('live_fp32', 'cache_fp32', 'cache_bf16'):
    rows = [json.loads(x) for x in (Path(sys.argv[1]) / run / 'log.jsonl').read_text().splitlines()]
    seconds = [b['seconds'] - a['seconds'] for a, b in zip(rows[1:], rows[2:])]
    print(f'| {run} | {statistics.median(seconds):.2f} |')
PY
