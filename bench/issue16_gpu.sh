#!/usr/bin/env bash
# Issue 16's GPU measurements in one go, on the device machine (../shared/gpu/README.md): the
# built-in floor at 0.4 m built on the GPU, then with one GPU worker and frames rendered on the
# CPU machine (FRAMES: `vgm loadtest --map floor-g0.4 --save-frames F.npz`; the GPU image has no
# OpenCV): the attacker run (20 robots at 1 Hz, one of them hostile at 50 Hz, and the same
# without it; then 200 with 10 hostile), and the worker's capacity ramp.
#
#   bash bench/issue16_gpu.sh OUT_DIR FRAMES.npz     # PARTS="20 200 capacity" (default) picks what runs
set -euo pipefail
out=$1 frames=$2
map=/tmp/issue16-maps/floor-g0.4
mkdir -p "$out"
vgm() { python -m fleet.cli -q "$@"; }
[ -f "$map/meta.json" ] || vgm map build --device cuda:0 --no-progress --grid 0.4 --out "$map"
run() {  # name robots hostile
  vgm loadtest --map "$map" --device cuda:0 --frames-file "$frames" --seconds "${SECONDS_PER_RUN:-60}" \
    --robots "$2" --hostile "$3" --out "$out/$1" | tail -4
}
parts=" ${PARTS:-20 200 capacity} "
if [[ $parts == *" 20 "* ]]; then run calm-20 20 0; run attacked-20 20 1; fi
if [[ $parts == *" 200 "* ]]; then run calm-200 200 0; run attacked-200 200 10; fi
if [[ $parts == *" capacity "* ]]; then
  python bench/worker_capacity.py --map "$map" --device cuda:0 --frames-file "$frames" \
    --robots "${CAPACITY_ROBOTS:-500,1000,1500}" --seconds 20 --json "$out/capacity.json"
fi
