#!/usr/bin/env bash
# The wide-baseline validation sets that choose models and defaults, and their table.
#
#   bash scripts/wide_validation.sh [OUT] [skd_replay options...]
#   bash scripts/wide_validation.sh runs/wide --detectors skd_fast --reference none
#
# OUT (default runs/wide): sets/ gets four simulated exact-pose pair sets (20 pairs 5-30 m
# apart, random yaw in the replay, world seeds 26001-26004 that no training run draws), made
# once and reused; replay/SET/ gets one skd_replay run per set, including the real handheld
# sequences balm_os0_handheld (validation only) and hilti_xt32_handheld at 1.5-30 m. The table of
# every set is printed at the end (scripts/heldout_table.py). Extra options go to skd_replay
# (default: the detectors and references of docs/benchmarks.md, "Wide baselines").
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/wide}
shift || true
OPTIONS=("$@")
if [ ${#OPTIONS[@]} -eq 0 ]; then
  OPTIONS=(--detectors skd_fast,skd,featnet,random --reference skd_fast+fpfh,kiss-matcher)
fi
BIN=${BIN:-.venv/bin}
DATA=../shared/data/real_sequences
mapfile -t SETS < <(grep -v '^#' scripts/validation_worlds.txt)
COMMON=(--random-yaw --num-keypoints 512 --no-progress)
TABLE=()
for spec in "${SETS[@]}"; do
  read -r name seed sensor world rig <<<"$spec"
  set_dir=$OUT/sets/$name
  if [ ! -f "$set_dir/pairs.txt" ]; then
    "$BIN/skd_simulate" --out "$set_dir" --pairs 20 --pair-distance 5:30 --seed "$seed" \
      --sensor "$sensor" --world "$world" --rig "$rig" --overwrite
  fi
  "$BIN/skd_replay" "$set_dir" --pairs "$set_dir/pairs.txt" "${COMMON[@]}" "${OPTIONS[@]}" \
    --out "$OUT/replay/$name"
  TABLE+=("sim_$name=$OUT/replay/$name/latest")
done
if [ -d "$DATA" ]; then
  for spec in "balm_os0_handheld poses.txt" "hilti_xt32_handheld poses_icp_refined.txt"; do
    read -r name poses <<<"$spec"
    "$BIN/skd_replay" "$DATA/$name" --poses "$DATA/$name/$poses" --pair-mode distance:1.5:30 \
      --max-pairs 20 "${COMMON[@]}" "${OPTIONS[@]}" --out "$OUT/replay/$name"
    TABLE+=("$name=$OUT/replay/$name/latest")
  done
else
  echo "wide_validation: $DATA is absent: the real sequences are skipped" >&2
fi
"$BIN/python" scripts/heldout_table.py "${TABLE[@]}"
