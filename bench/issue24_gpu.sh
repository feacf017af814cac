#!/usr/bin/env bash
# Issue 24's GPU measurements in one go, on the device machine (../shared/gpu/README.md; tqdm's
# wheel in .whl/): the wide-query matching benchmark (one frame beside a stitched full turn), then
# the built-in floor at 0.4 m built on the GPU and `vgm eval --turn 6` and `--cameras 3` on it with
# the realistic and busy cameras. The GPU image has no matplotlib: the plots are drawn on the CPU
# machine from the reports (python bench/turn_plots.py OUT_DIR).
#
#   bash bench/issue24_gpu.sh OUT_DIR      # PARTS="match eval" (default) picks what runs; QUERIES=50
set -euo pipefail
out=$1
map=/tmp/issue24-maps/floor-g0.4
mkdir -p "$out"
vgm() { python -m fleet.cli -q "$@"; }
parts=" ${PARTS:-match eval} "
if [[ $parts == *" match "* ]]; then
  # Brute force of a turn costs ~6x one frame's: one storage and score, so that it fits a 10-minute call.
  python bench/match.py --device cuda:0 --turn 6 --counts 396,1379,5109 --bits 8 --scores oriented --queries 32 \
    --json "$out/match-turn.json" | tail -30
fi
if [[ $parts == *" eval "* ]]; then
  [ -f "$map/meta.json" ] || vgm map build --device cuda:0 --no-progress --grid 0.4 --out "$map"
  for camera in realistic busy; do
    vgm eval --map "$map" --device cuda:0 --turn 6 --queries "${QUERIES:-50}" --camera "$camera" \
      --out "$out/floor-turn-$camera" | tail -6
  done
  vgm eval --map "$map" --device cuda:0 --cameras 3 --queries "${QUERIES:-50}" --camera realistic \
    --out "$out/floor-rig3-realistic" | tail -5
fi
