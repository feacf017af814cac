#!/usr/bin/env bash
# Issue 26's GPU measurements, on the device machine (../shared/gpu/README.md; tqdm's wheel in .whl/).
# Each part fits one 10-minute call and writes its JSON as it goes, so a call cut short keeps what
# it measured; the tables are printed last.
#
#   bash bench/issue26_gpu.sh match OUT_DIR     # bench/match.py: oriented and paper score at 1,379 / 5,109
#                                               # templates (one frame and a full turn, batch 1 / 16 / 256),
#                                               # oriented at 20,000 / 50,722 (no brute force)
#   bash bench/issue26_gpu.sh all OUT_DIR       # match, then 5,000 and 10,000 robots (ROBOTS) for 15 s each
#
# The GPU bundle's Warp has no CPU compiler, so the CPU reference check runs on the CPU machine
# afterwards: python bench/match.py --counts 1379 --batches 1 --scores oriented,paper --turn 6
#   --queries 32 --bits 8 --brute-max 0 --compare-with OUT_DIR/match-small.json
#   bash bench/issue26_gpu.sh fleet OUT_DIR     # the 0.4 m floor built on the GPU, the worker's capacity
#                                               # ramp, vgm loadtest at 1,000 / 5,000 / 10,000 robots
#   bash bench/issue26_gpu.sh build OUT_DIR     # the 0.1 m floor (50,722 templates) built end to end
#   bash bench/issue26_gpu.sh after OUT_DIR     # one call after a kernel change: the profile of a global batch
#                                               # (bench/profile_search.py, EDGE_CHUNKS), match at SMALL_COUNTS
#                                               # (oriented, with brute force) and 50,722 templates, then
#                                               # vgm loadtest at ROBOTS, each step within its *_TIMEOUT_S
#                                               # (BIG_COUNTS=none: no 50,722)
set -euo pipefail
part=$1 out=$2
mkdir -p "$out"
vgm() { python -m fleet.cli -q "$@"; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
echo "cores: $(nproc), commit: ${COMMIT:-unknown}"
if [ "$part" = after ]; then
  timeout "${PROFILE_TIMEOUT_S:-90}" python bench/profile_search.py --device cuda:0 --count 5109 --batch 16 \
    --edge-chunks "${EDGE_CHUNKS:-32,128}" --json "$out/profile-16.json" > "$out/profile-16.txt" 2>&1 || echo "profile: exit $?"
  tail -14 "$out/profile-16.txt"
  timeout "${SMALL_TIMEOUT_S:-170}" python bench/match.py --device cuda:0 --counts ${SMALL_COUNTS:-5109} --batches 1,16,256 \
    --bits 8 --scores oriented --turn 6 --queries ${QUERIES:-16} --json "$out/match-small.json" > "$out/match-small.txt" 2>&1 \
    || echo "match-small: exit $?"
  if [ "${BIG_COUNTS:-50722}" != none ]; then
    timeout "${BIG_TIMEOUT_S:-200}" python bench/match.py --device cuda:0 --counts ${BIG_COUNTS:-50722} --bits 8 \
      --scores oriented --brute-max 0 --queries 16 --repeat 2 --batches ${BIG_BATCHES:-16,256} \
      --json "$out/match-big.json" > "$out/match-big.txt" 2>&1 || echo "match-big: exit $?"
    grep -v '^|' "$out/match-big.txt" | tail -4
  fi
  map=/tmp/issue26-maps/floor-g0.4
  for robots in ${ROBOTS:-}; do
    [ -f "$map/meta.json" ] || vgm map build --device cuda:0 --no-progress --grid 0.4 --out "$map"
    workers=$(( robots >= 5000 ? 6 : 2 )); generators=$(( robots / 1500 + 1 ))
    timeout "${LOAD_TIMEOUT_S:-90}" vgm loadtest --map "$map" --device cuda:0 --robots "$robots" --seconds 10 \
      --workers "$workers" --schedulers "$workers" --generators "$generators" --out "$out/loadtest-$robots" \
      > "$out/loadtest-$robots.txt" 2>&1 || echo "loadtest $robots: exit $?"
    tail -6 "$out/loadtest-$robots.txt"
  done
  grep -h '^|' "$out/match-small.txt" "$out/match-big.txt" 2>/dev/null || true
fi
if [ "$part" = match ] || [ "$part" = all ]; then
  timeout "${SMALL_TIMEOUT_S:-240}" python bench/match.py --device cuda:0 --counts ${SMALL_COUNTS:-1379,5109} --batches 1,16,256 --bits 8 \
    --scores oriented,paper --turn 6 --queries ${QUERIES:-32} --json "$out/match-small.json" > "$out/match-small.txt" 2>&1 \
    || echo "match-small: exit $?"
  grep -v '^|' "$out/match-small.txt" | tail -12
  timeout "${BIG_TIMEOUT_S:-330}" python bench/match.py --device cuda:0 --counts ${BIG_COUNTS:-20000,50722} \
    --bits 8 --scores oriented --brute-max 5109 --queries 16 --repeat 2 --batches ${BIG_BATCHES:-1,16,256} --json "$out/match-big.json" \
    > "$out/match-big.txt" 2>&1 || echo "match-big: exit $?"
  grep -v '^|' "$out/match-big.txt" | tail -8
  if [ "$part" = match ]; then grep '^|' "$out/match-small.txt" "$out/match-big.txt" || true; fi
fi
if [ "$part" = all ]; then
  map=/tmp/issue26-maps/floor-g0.4
  [ -f "$map/meta.json" ] || vgm map build --device cuda:0 --no-progress --grid 0.4 --out "$map"
  for robots in ${ROBOTS:-5000 10000}; do
    workers=$(( robots >= 10000 ? 8 : 5 )); generators=$(( robots / 1500 + 1 ))
    timeout "${LOAD_TIMEOUT_S:-100}" vgm loadtest --map "$map" --device cuda:0 --robots "$robots" --seconds 15 \
      --workers "$workers" --schedulers "$workers" --generators "$generators" --out "$out/loadtest-$robots" \
      > "$out/loadtest-$robots.txt" 2>&1 || echo "loadtest $robots: exit $?"
  done
  grep '^|' "$out/match-small.txt" "$out/match-big.txt" || true
  for robots in ${ROBOTS:-5000 10000}; do echo "== $robots robots"; tail -8 "$out/loadtest-$robots.txt" || true; done
elif [ "$part" = fleet ]; then
  map=/tmp/issue26-maps/floor-g0.4
  [ -f "$map/meta.json" ] || vgm map build --device cuda:0 --no-progress --grid 0.4 --out "$map"
  timeout 150 python bench/worker_capacity.py --map "$map" --device cuda:0 --robots "${CAPACITY_ROBOTS:-1000,2000,3000}" \
    --seconds 10 --json "$out/capacity.json" > "$out/capacity.txt" 2>&1 || echo "capacity: exit $?"
  for robots in ${ROBOTS:-1000 5000 10000}; do
    workers=$(( robots >= 5000 ? 6 : 2 )); schedulers=$(( robots >= 5000 ? 6 : 2 )); generators=$(( robots / 1500 + 1 ))
    timeout 120 vgm loadtest --map "$map" --device cuda:0 --robots "$robots" --seconds "${SECONDS_PER_RUN:-20}" \
      --workers "$workers" --schedulers "$schedulers" --generators "$generators" --out "$out/loadtest-$robots" \
      > "$out/loadtest-$robots.txt" 2>&1 || echo "loadtest $robots: exit $?"
  done
  tail -20 "$out/capacity.txt" || true
  for robots in ${ROBOTS:-1000 5000 10000}; do echo "== $robots robots"; tail -6 "$out/loadtest-$robots.txt" || true; done
elif [ "$part" = build ]; then
  python bench/map_build.py --help > /dev/null
  /usr/bin/time -v python -m fleet.cli map build --device cuda:0 --no-progress --grid 0.1 \
    --out /tmp/issue26-maps/floor-g0.1 > "$out/build-g0.1.txt" 2>&1 || echo "build: exit $?"
  grep -E "built|Elapsed|Maximum resident" "$out/build-g0.1.txt" || tail -5 "$out/build-g0.1.txt"
fi
