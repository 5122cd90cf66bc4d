#!/usr/bin/env bash
# make demo: simulate a short HDL-64 drive (mcap), run both nodes on it over DDS (skd_demo),
# then replay it offline with skd_replay and show where everything went.
# Usage: scripts/demo.sh [PYTHON] [OUT_DIR]   (defaults: .venv/bin/python, build/demo)
# Everything printed comes from the run itself; nothing here is a canned number.
set -euo pipefail

PY="${1:-.venv/bin/python}"
OUT="${2:-build/demo}"
BAG="$OUT/drive"

mkdir -p "$OUT"
echo "== 1/3 skd_simulate: 8 HDL-64 scans, seed 7 -> $BAG (mcap)"
"$PY" -m skd_ros.tools.simulate --out "$BAG" --scans 8 --seed 7 --sensor hdl64 \
    --format mcap --azimuth-steps 1024 --overwrite

echo "== 2/3 skd_demo: skd_detector + skd_registration over DDS, first 4 scans"
"$PY" -m skd_ros.nodes.demo "$BAG" --gt-topic /ground_truth/odom --scans 4 \
    --num-keypoints 256 --out "$OUT"

echo "== 3/3 skd_replay: consecutive pairs, skd_fast (the default) + skd + featnet + random, K=256 -> $OUT/results"
"$PY" -m skd_ros.tools.replay "$BAG" --gt-topic /ground_truth/odom --pair-mode consecutive \
    --detectors skd_fast,skd,featnet,random --reference none --num-keypoints 256 \
    --out "$OUT/results" --write-bag "$OUT/keypoints.mcap"

echo
echo "== registration and matching (from $OUT/results/latest/summary.md)"
sed -n '/^| data /,/^$/p' "$OUT/results/latest/summary.md" | grep -v '^| paper'
sed -n '/^| detector + descriptor | K | matching/,/^$/p' "$OUT/results/latest/summary.md"
echo "summary:  $OUT/results/latest/summary.md"
echo "results:  $OUT/results/latest/results.json (plots: *.png beside it)"
echo "keypoints for RViz/Foxglove: $OUT/keypoints.mcap (/points, /skd/keypoints, /skd/descriptors)"
