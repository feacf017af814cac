#!/usr/bin/env bash
# Issue 14's GPU measurements in one go, on the device machine (docs/benchmarks.md says how to
# get there: ../shared/gpu/README.md). Part "calibrate": maps of the built-in floor (seeds 0 and 1,
# 0.4 m) and of three real buildings (GLBs exported from data/models, 0.2 m), then the fix
# confidence fitted on three maps and checked on two held out. Part "speed": matching speed
# (bench/match.py), and global localization with each score (bench/sim_camera.py).
#
#   bash bench/issue14_gpu.sh calibrate OUT_DIR MODELS_DIR     # MODELS_DIR: duplex-l1.glb fzk-eg.glb revit-l1.glb
#   bash bench/issue14_gpu.sh speed OUT_DIR
#   bash bench/issue14_gpu.sh evaluations OUT_DIR      # navigate-eval and durability on the floor at 0.4 m
set -euo pipefail
part=$1 out=$2 models=${3:-}
maps=/tmp/issue14-maps
mkdir -p "$out" "$maps"
vgm() { python -m fleet.cli -q "$@"; }
build() {  # name, then map build options; skipped when built already (the machine stays warm between parts)
  local name=$1; shift
  [ -f "$maps/$name/meta.json" ] || vgm map build --device cuda:0 --no-progress --out "$maps/$name" "$@"
}
if [ "$part" = calibrate ]; then
  build floor-g0.4 --grid 0.4
  build floor-s1-g0.4 --grid 0.4 --seed 1
  for m in duplex-l1 fzk-eg revit-l1; do build "$m-g0.2" --model "$models/$m.glb" --grid 0.2; done
  python bench/calibrate.py --device cuda:0 --frames "${FRAMES:-120}" \
    --map "$maps/floor-g0.4" --map "$maps/duplex-l1-g0.2" --map "$maps/fzk-eg-g0.2" \
    --held-out "$maps/floor-s1-g0.4" --held-out "$maps/revit-l1-g0.2" \
    --preset plain --preset realistic --preset busy \
    --model-out "$out/confidence-oriented.json" --out "$out/calibrate"
elif [ "$part" = speed ]; then
  build floor-g0.4 --grid 0.4
  python bench/sim_camera.py --map "$maps/floor-g0.4" --device cuda:0 --queries 60 --variant realistic \
    --variant busy --score oriented --score paper --json "$out/sim_camera.json"
  python bench/match.py --device cuda:0 --counts 1379,5109 --batches 1,16 --bits 8 --scores oriented,paper \
    --json "$out/match.json"
elif [ "$part" = evaluations ]; then
  build floor-g0.4 --grid 0.4
  vgm navigate-eval --map "$maps/floor-g0.4" --device cuda:0 --out "$out/navigate-floor"
  vgm durability --map "$maps/floor-g0.4" --device cuda:0 --trials 3 --max-km 1.0 \
    --max-wall-minutes "${DURABILITY_WALL_MINUTES:-2}" --out "$out/durability-floor"
fi
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
