#!/usr/bin/env bash
# The validation that chooses a network or a default of the pipeline, in one command:
#
#   bash scripts/validation_check.sh OUT [pipeline options...]
#   bash scripts/validation_check.sh runs/check/b1600 --descriptor-weights RUN/featnet.pt
#   bash scripts/validation_check.sh runs/check/student --skd-fast-weights RUN/skd_fast.pt
#
# 1. wide: the six wide validation sets (scripts/validation_worlds.txt's four simulated worlds,
#    20 pairs 5-30 m apart; balm_os0_handheld and hilti_xt32_handheld at 1.5-30 m), random yaw,
#    at --seed 0, 1 and 2 (the yaws, the pipeline's subsample and RANSAC's samples: one seed
#    moves the count by up to 6 of 120);
# 2. close: those worlds 0.5-3 m apart (15 pairs each), balm_os0_handheld at 0.3-1.5 m (15),
#    rs32_norlab consecutive (13): 88 pairs;
# 3. walk: the map's validation walk (world 27001, 1200 scans), odometry with loop closure;
# 4. reloc: a second walk through world 27001 (300 scans) localised in a map of the walk built
#    with its true poses (`skd_map build --use-poses`, then `skd_map localise`).
# The default detector (skd_fast), K = 512, the protocol's RANSAC. The options go to skd_replay
# (through scripts/wide_validation.sh for the wide sets), skd_odometry_eval and skd_map alike. The
# simulated sets are made once under SETS (default runs/validation) and reused. Prints
# scripts/validation_summary.py's table. 22 min on 2 cores.
# No evaluation data (kitti00, kitti00_wide) is read.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 1 ]; then
  echo "usage: $0 OUT [skd_replay / skd_odometry_eval / skd_map pipeline options...]" >&2
  exit 2
fi
OUT=$1
shift
OPTIONS=("$@")
BIN=${BIN:-.venv/bin}
SETS=${SETS:-runs/validation}
SEQ=../shared/data/real_sequences
COMMON=(--random-yaw --num-keypoints 512 --detectors skd_fast --reference none --no-progress)
SEEDS=(0 1 2)
if [ ! -d "$SEQ" ]; then
  echo "validation_check: $SEQ is absent (the real validation sequences)" >&2
  exit 2
fi

replay() {  # replay OUT_DIR DATA [skd_replay options...]
  local out=$1
  shift
  "$BIN/skd_replay" "$@" "${COMMON[@]}" "${OPTIONS[@]}" --out "$out" >/dev/null
}

# wide: scripts/wide_validation.sh at each seed, on one copy of its simulated sets (SETS/wide)
mkdir -p "$SETS/wide"
for s in "${SEEDS[@]}"; do
  mkdir -p "$OUT/wide_s$s"
  ln -sfn "$(realpath "$SETS/wide")" "$OUT/wide_s$s/sets"
  bash scripts/wide_validation.sh "$OUT/wide_s$s" --detectors skd_fast --reference none \
    --seed "$s" "${OPTIONS[@]}" >"$OUT/wide_s$s/log.txt" 2>&1
done

mapfile -t WORLDS < <(grep -v '^#' scripts/validation_worlds.txt)
for spec in "${WORLDS[@]}"; do
  read -r name seed sensor world rig <<<"$spec"
  close=$SETS/close/$name
  if [ ! -f "$close/pairs.txt" ]; then
    "$BIN/skd_simulate" --out "$close" --pairs 15 --pair-distance 0.5:3 --seed "$seed" \
      --sensor "$sensor" --world "$world" --rig "$rig" --overwrite >/dev/null
  fi
  replay "$OUT/close/$name" "$close" --pairs "$close/pairs.txt" --seed 0
done
replay "$OUT/close/balm_os0_handheld" "$SEQ/balm_os0_handheld" \
  --poses "$SEQ/balm_os0_handheld/poses.txt" --pair-mode distance:0.3:1.5 --max-pairs 15 --seed 0
replay "$OUT/close/rs32_norlab" "$SEQ/rs32_norlab" --poses "$SEQ/rs32_norlab/poses.txt" \
  --pair-mode every:1 --seed 0

walk=$SETS/walk_27001
if [ ! -f "$walk/poses.txt" ]; then
  "$BIN/skd_simulate" --out "$walk" --scans 1200 --seed 101 --world-seed 27001 --laps 2 \
    --rate-hz 2 --pose-frame world --sensor vlp16 --world construction --rig handheld \
    --overwrite >/dev/null
fi
"$BIN/skd_odometry_eval" "$walk" --solvers ransac --loop-closure --no-kiss-icp --no-progress \
  "${OPTIONS[@]}" --out "$OUT/walk" >/dev/null
pass2=$SETS/reloc_27001
if [ ! -f "$pass2/poses.txt" ]; then
  "$BIN/skd_simulate" --out "$pass2" --scans 300 --seed 102 --world-seed 27001 --rate-hz 2 \
    --pose-frame world --sensor vlp16 --world construction --rig handheld --overwrite >/dev/null
fi
mkdir -p "$OUT/reloc"
"$BIN/skd_map" build "$walk" --use-poses --no-progress "${OPTIONS[@]}" \
  --out "$OUT/reloc/map.mcap" >/dev/null
"$BIN/skd_map" localise "$OUT/reloc/map.mcap" "$pass2" --no-progress "${OPTIONS[@]}" \
  --out "$OUT/reloc" >/dev/null
"$BIN/python" scripts/validation_summary.py "$OUT"
