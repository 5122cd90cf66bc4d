#!/usr/bin/env bash
# Rerun the commands behind a table of docs/benchmarks.md; outputs under runs/benchmarks/NAME/.
#
#   bash scripts/benchmarks.sh close|wide|speed|nodes|odometry|map|adapt|reliability|sim|all
#
# Each function runs its table's commands as the document prints them (the `# [id]` comments
# are the table's cmd ids). Run from anywhere; ../shared/data must lie beside the project and
# the venv must exist (make venv). Rough durations on a 2-core CPU: close 15 min, wide 25 min,
# speed 2 min, nodes 25 min, odometry 1.5 h, map 1.5 h, adapt 4 h, reliability 1.5 h, sim
# 5 min. Time the speed and node tables on a quiet machine.
set -euo pipefail
cd "$(dirname "$0")/.."
export BIN=${BIN:-.venv/bin}
ROOT_OUT=${OUT:-runs/benchmarks}
DATA=../shared/data
K=$DATA/kitti00
KW=$DATA/kitti00_wide
SEQ=$DATA/real_sequences
WALK=(--laps 2 --rate-hz 2 --pose-frame world --sensor vlp16 --world construction --rig handheld)

# simulate OUT ARGS...: skd_simulate once (a folder already holding poses.txt or a bag is reused)
simulate() {
  local out=$1
  shift
  if [ ! -e "$out/poses.txt" ] && [ ! -e "$out/metadata.yaml" ]; then
    "$BIN/skd_simulate" --out "$out" "$@" --overwrite
  fi
}

close() {
  local o=$ROOT_OUT/close
  mkdir -p "$o"
  # [close-1]
  "$BIN/skd_replay" "$K" --pairs "$K/pairs_refined.txt" --random-yaw --detectors skd_fast \
    --reference none --num-keypoints 512 --no-progress --out "$o/default"
  # [close-2]
  "$BIN/skd_replay" "$K" --pairs "$K/pairs_refined.txt" --random-yaw \
    --detectors skd_fast,skd,featnet,random --reference skd_fast+fpfh,kiss-matcher \
    --num-keypoints 512 --no-progress --out "$o/baselines"
  # [close-3]
  "$BIN/skd_replay" "$K" --pairs "$K/pairs_refined.txt" --random-yaw --detectors skd,featnet \
    --reference iss+fpfh,kiss-matcher --num-keypoints 512 --no-progress --out "$o/iss_fpfh"
  # [close-4]
  "$BIN/skd_replay" "$K" --pairs "$K/pairs_refined.txt" --detectors skd_fast --reference skd_fast+fpfh \
    --num-keypoints 512 --no-progress --out "$o/no_yaw"
  # [close-5]
  "$BIN/skd_replay" "$K" --pairs "$K/pairs_refined.txt" --random-yaw --detectors featnet \
    --reference featnet+fpfh --num-keypoints 512 --num-candidates 8192 --seed 0 --no-progress \
    --out "$o/descriptor_yaw"
  "$BIN/skd_replay" "$K" --pairs "$K/pairs_refined.txt" --detectors featnet \
    --reference featnet+fpfh --num-keypoints 512 --num-candidates 8192 --seed 0 --no-progress \
    --out "$o/descriptor_no_yaw"
  # [close-6]
  local sets=$o/sets
  simulate "$sets/vlp16_handheld_construction" --scans 151 --seed 9001 --sensor vlp16 \
    --rig handheld --world construction --format kitti
  simulate "$sets/os0_legged_indoor" --scans 226 --seed 9002 --sensor os0-128 \
    --rig legged --world indoor --format kitti
  local spec name dir poses mode
  for spec in \
    "vlp16 $sets/vlp16_handheld_construction poses.txt every:10" \
    "os0 $sets/os0_legged_indoor poses.txt every:15" \
    "hilti $SEQ/hilti_xt32_handheld poses_icp_refined.txt every:2"; do
    read -r name dir poses mode <<<"$spec"
    local c=(--poses "$dir/$poses" --pair-mode "$mode" --random-yaw --num-keypoints 512 --seed 0
      --num-candidates 4096 --no-progress)
    # [close-6a]
    "$BIN/skd_replay" "$dir" "${c[@]}" --detectors skd,skd+fpfh --reference none \
      --out "$o/heldout/$name/skd"
    # [close-6b]
    "$BIN/skd_replay" "$dir" "${c[@]}" --detectors skd,skd+fpfh,random+fpfh \
      --reference kiss-matcher --out "$o/heldout/$name/baselines"
    # [close-6c]
    "$BIN/skd_replay" "$dir" "${c[@]}" --detectors skd_fast,skd_fast+fpfh --reference none \
      --out "$o/heldout/$name/default"
    # [close-6d] the product's row beside skd and random keypoints
    "$BIN/skd_replay" "$dir" "${c[@]}" --detectors skd_fast,skd,random --reference none \
      --out "$o/heldout/$name/product"
  done
}

wide() {
  local o=$ROOT_OUT/wide
  mkdir -p "$o"
  # [wide-1]
  bash scripts/wide_validation.sh "$o/default" --detectors skd_fast --reference none \
    | tee "$o/default_table.md"
  # [wide-2]
  "$BIN/skd_replay" "$KW" --pairs "$KW/pairs_refined.txt" --random-yaw --detectors skd_fast \
    --reference none --num-keypoints 512 --no-progress --out "$o/default/kitti00_wide"
  # [wide-3]
  bash scripts/wide_validation.sh "$o/baselines" | tee "$o/baselines_table.md"
  "$BIN/skd_replay" "$KW" --pairs "$KW/pairs_refined.txt" --random-yaw \
    --detectors skd_fast,skd,featnet,random --reference skd_fast+fpfh,kiss-matcher \
    --num-keypoints 512 --no-progress --out "$o/baselines/kitti00_wide"
  # [wide-3s] the same at seeds 1 and 2 (on wide-3's sets)
  local s
  for s in 1 2; do
    mkdir -p "$o/baselines_s$s"
    ln -sfn ../baselines/sets "$o/baselines_s$s/sets"
    bash scripts/wide_validation.sh "$o/baselines_s$s" --detectors skd_fast,skd,featnet,random \
      --reference skd_fast+fpfh,kiss-matcher --seed "$s" | tee "$o/baselines_s${s}_table.md"
    "$BIN/skd_replay" "$KW" --pairs "$KW/pairs_refined.txt" --random-yaw \
      --detectors skd_fast,skd,featnet,random --reference skd_fast+fpfh,kiss-matcher \
      --num-keypoints 512 --no-progress --seed "$s" --out "$o/baselines_s$s/kitti00_wide"
  done
  # [wide-3b] at seeds 0, 1 and 2 (seeds 1 and 2 on wide-3's sets)
  local f
  for s in 0 1 2; do
    f=$o/fpfh
    if [ "$s" != 0 ]; then
      f=$o/fpfh_s$s
      mkdir -p "$f"
      ln -sfn ../baselines/sets "$f/sets"
    fi
    bash scripts/wide_validation.sh "$f" --detectors skd_fast,skd_fast+fpfh --reference none \
      --seed "$s" | tee "${f}_table.md"
    "$BIN/skd_replay" "$KW" --pairs "$KW/pairs_refined.txt" --random-yaw \
      --detectors skd_fast,skd_fast+fpfh --reference none --num-keypoints 512 --no-progress \
      --seed "$s" --out "$f/kitti00_wide"
  done
  # [wide-4]
  "$BIN/python" scripts/density_table.py | tee "$o/density.md"
  # [wide-5] registration settings: the wide sets, and the worlds of wide_validation.sh's
  # simulated sets 0.5-3 m apart
  local spec name seed sensor world rig worlds
  mapfile -t worlds < <(grep -v '^#' scripts/validation_worlds.txt)
  for spec in "${worlds[@]}"; do
    read -r name seed sensor world rig <<<"$spec"
    if [ ! -f "$o/close/$name/pairs.txt" ]; then
      "$BIN/skd_simulate" --out "$o/close/$name" --pairs 15 --pair-distance 0.5:3 --seed "$seed" \
        --sensor "$sensor" --world "$world" --rig "$rig" --overwrite
    fi
  done
  "$BIN/python" scripts/registration_defaults.py --sets "$o/default/sets" --close "$o/close" \
    | tee "$o/registration.md"
}

speed() {
  local o=$ROOT_OUT/speed t d
  mkdir -p "$o"
  # [speed-1]
  vmstat -t 10 >"$o/vmstat.log" &  # the host's steal time beside the timings
  local vmstat=$!
  for t in 1 2 4; do
    "$BIN/python" scripts/bench_pipeline_run.py --threads "$t" --runs 40 >"$o/pipeline_t$t.json"
  done
  OMP_WAIT_POLICY=PASSIVE "$BIN/python" scripts/bench_pipeline_run.py --threads 2 --runs 40 \
    >"$o/pipeline_t2_passive.json"
  local i s  # the samples per descriptor, 128 (the default) against 64, alternated three times
  for i in 1 2 3; do
    for s in 128 64; do
      OMP_WAIT_POLICY=PASSIVE "$BIN/python" scripts/bench_pipeline_run.py --threads 2 --runs 40 \
        --describe-samples "$s" >"$o/pipeline_t2_passive_describe${s}_$i.json"
    done
  done
  local r  # the 2 m ball alone against the default's 2 m and 4 m balls
  for r in 2 "2 4"; do
    # shellcheck disable=SC2086  # two radii are two arguments
    OMP_WAIT_POLICY=PASSIVE "$BIN/python" scripts/bench_pipeline_run.py --threads 2 --runs 30 \
      --describe-radii $r >"$o/pipeline_t2_passive_radii${r// /_}.json"
  done
  kill "$vmstat"
  # [speed-2]
  "$BIN/skd_bench" --detectors skd_fast,iss --scaling none --repeats 5 \
    --json "$o/skd_bench.json" | tee "$o/skd_bench.txt"
  # [speed-3]
  for d in skd featnet; do
    "$BIN/python" scripts/bench_pipeline_run.py --detector "$d" --threads 2 --runs 20 \
      >"$o/pipeline_$d.json"
  done
}

nodes() {
  local o=$ROOT_OUT/nodes
  mkdir -p "$o"
  vmstat -t 10 >"$o/vmstat.log" &  # the host's steal time beside the streams
  local vmstat=$!
  # [nodes-1]
  "$BIN/python" scripts/bench_detector_stream.py --seconds 300 --startup --registration \
    --json "$o/stream_300s.json"
  # [nodes-2]
  "$BIN/python" scripts/bench_detector_stream.py --seconds 60 --registration \
    --json "$o/stream_60s.json"
  "$BIN/python" scripts/bench_detector_stream.py --seconds 60 --registration \
    -p describe_samples:=64 --json "$o/stream_60s_describe64.json"
  # [nodes-3]
  "$BIN/python" scripts/bench_detector_stream.py --seconds 300 --registration \
    --fastdds-profile none --json "$o/stream_300s_default_dds.json"
  # [nodes-4]
  "$BIN/python" scripts/bench_detector_stream.py --seconds 300 --registration \
    --fastdds-profile none -p qos_reliability:=best_effort --json "$o/stream_best_effort.json"
  kill "$vmstat"
}

odometry() {
  local o=$ROOT_OUT/odometry sims=$ROOT_OUT/sims spec name poses
  mkdir -p "$o"
  # [odo-1]
  simulate "$sims/eval_loop" --scans 1200 --seed 201 --world-seed 27002 "${WALK[@]}"
  "$BIN/skd_odometry_eval" "$sims/eval_loop" --solvers ransac --loop-closure --out "$o/eval"
  # [odo-2]
  simulate "$sims/val_a" --scans 1200 --seed 101 --world-seed 27001 "${WALK[@]}"
  "$BIN/skd_odometry_eval" "$sims/val_a" --solvers ransac --loop-closure --no-kiss-icp \
    --out "$o/val"
  # [odo-3]
  for spec in "hilti_xt32_handheld poses_icp_refined.txt" "balm_os0_handheld poses.txt"; do
    read -r name poses <<<"$spec"
    "$BIN/skd_odometry_eval" "$SEQ/$name" --poses "$SEQ/$name/$poses" --no-kiss-icp \
      --out "$o/$name"
  done
  # [odo-4]
  "$BIN/skd_odometry_eval" "$K" --pairs "$K/pairs_refined.txt" --out "$o/kitti00" --no-progress
}

map() {
  local o=$ROOT_OUT/map sims=$ROOT_OUT/sims walk
  mkdir -p "$o"
  simulate "$sims/eval_loop" --scans 1200 --seed 201 --world-seed 27002 "${WALK[@]}"
  # [map-1]
  simulate "$sims/eval_loop_long" --scans 2400 --seed 201 --world-seed 27002 "${WALK[@]}"
  simulate "$sims/eval_pass2" --scans 300 --seed 202 --world-seed 27002 --rate-hz 2 \
    --pose-frame world --sensor vlp16 --world construction --rig handheld
  # [map-2] with the 1200-scan walk (eval_loop)
  for walk in eval_loop_long eval_loop; do
    "$BIN/skd_map" build "$sims/$walk" --use-poses --out "$o/$walk.mcap"
    "$BIN/skd_map" localise "$o/$walk.mcap" "$sims/eval_pass2" --out "$o/localise_$walk" \
      --kiss-matcher "$sims/$walk"
    "$BIN/skd_map" localise "$o/$walk.mcap" "$sims/eval_pass2" --out "$o/kidnap_$walk" \
      --kidnap-at 100
  done
  # [map-3]
  "$BIN/python" scripts/map_scaling.py "$o/eval_loop.mcap" --sizes 100,500,1000,2000,4000 \
    | tee "$o/map_scaling.md"
}

adapt() {
  local o=$ROOT_OUT/adapt rec=$ROOT_OUT/adapt/recordings n run
  mkdir -p "$rec"
  # [adapt-1]
  for n in 8 9 10; do
    simulate "$rec/walk300_s$n" --scans 300 --seed "$n" --sensor vlp16 --world indoor \
      --rig handheld --format mcap
  done
  for n in 9 10; do
    simulate "$rec/walk300_s${n}_k" --scans 300 --seed "$n" --sensor vlp16 --world indoor \
      --rig handheld --format kitti
  done
  simulate "$rec/legged300_os0_s10" --scans 300 --seed 10 --sensor os0-128 --world indoor \
    --rig legged --format mcap
  # [adapt-2]
  # the whole run's minutes: 30 of training + what the poses took there (docs/benchmarks.md)
  local spec run minutes
  for spec in "walk300_s10 36" "legged300_os0_s10 47" "walk300_s9 36" "walk300_s8 36"; do
    read -r run minutes <<<"$spec"
    "$BIN/skd_train" adapt "$rec/$run" --out "$o/$run" --max-minutes "$minutes" --threads 1 \
      --force
  done
  # [adapt-3]
  for n in 10 9; do
    "$BIN/skd_train" adapt "$rec/walk300_s$n" --poses "$rec/walk300_s${n}_k/poses.txt" \
      --no-refine --out "$o/walk300_s${n}_sim" --max-minutes 32 --threads 1 --force
  done
  # [adapt-5]
  "$BIN/skd_train" adapt "$SEQ/hdl32_garage" --out "$o/hdl32_garage" --max-minutes 30 \
    --threads 1 --force
  # [adapt-4]
  for run in walk300_s10 legged300_os0_s10 walk300_s9 walk300_s8 hdl32_garage; do
    "$BIN/skd_replay" "$K" --pairs "$K/pairs_refined.txt" --random-yaw --num-keypoints 512 \
      --seed 0 --detectors skd_fast,skd --reference none --weights "$o/$run/featnet.pt" \
      --skd-weights "$o/$run/skd.pt" --skd-fast-weights "$o/$run/skd_fast.pt" --no-progress \
      --out "$o/$run/kitti00"
  done
}

reliability() {
  local o=$ROOT_OUT/reliability
  mkdir -p "$o"
  # [rel-1]
  "$BIN/python" scripts/soak.py --minutes 5 --interval 30 --detector skd_fast --out "$o/soak5"
  # [rel-2]
  "$BIN/python" scripts/soak.py --minutes 30 --interval 30 --detector skd_fast --out "$o/soak30"
  # [rel-3]
  "$BIN/python" -m pytest test/test_damaged_bags.py test/test_checkpoint.py \
    test/test_node_faults.py test/test_map_node.py -q | tee "$o/pytest.txt"
  # [rel-4]
  nice -n 10 "$BIN/python" scripts/hostile_burst.py --messages 10000 --rate 200 \
    | tee "$o/hostile_burst.txt"
  # [rel-5]
  nice -n 10 "$BIN/python" scripts/lifecycle_churn.py --cycles 200 --signal SIGINT \
    --csv "$o/churn.csv" | tee "$o/churn.txt"
  # [rel-6]
  nice -n 10 "$BIN/python" scripts/property_bench.py --examples 50000 \
    --log "$o/property_bench.log"
}

sim() {
  local o=$ROOT_OUT/sim spec name sensor world rig
  mkdir -p "$o"
  # [sim-1] [sim-2]
  for spec in "hdl64_urban hdl64 urban car" "vlp16_indoor vlp16 indoor handheld" \
    "os0_construction os0-128 construction legged" "livox_forest livox forest handheld"; do
    read -r name sensor world rig <<<"$spec"
    { time "$BIN/skd_simulate" --out "$o/$name" --scans 100 --seed 0 --sensor "$sensor" \
      --world "$world" --rig "$rig" --format kitti --overwrite; } 2>"$o/$name.time"
  done
  # [sim-3]
  "$BIN/python" -m skd_ros.sim.stats --kitti "$K" --scans 20 --figure "$o/sim_vs_kitti.png" \
    | tee "$o/sim_vs_kitti.md"
}

NAMES=(close wide speed nodes odometry map adapt reliability sim)
case "${1:-}" in
  all)
    for name in "${NAMES[@]}"; do "$name"; done
    ;;
  close | wide | speed | nodes | odometry | map | adapt | reliability | sim)
    "$1"
    ;;
  *)
    echo "usage: $0 close|wide|speed|nodes|odometry|map|adapt|reliability|sim|all" >&2
    echo "  (one table of docs/benchmarks.md; outputs under $ROOT_OUT/NAME/)" >&2
    exit 2
    ;;
esac
