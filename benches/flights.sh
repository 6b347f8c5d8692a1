#!/usr/bin/env bash
# hevpr track on simulated flights (benches/README.md, "Flights"): 5 flights of 200 frames over the
# sample's held-out east half, 150-550 m, hard realism, 1 frame/s at 10-15 m/s, two 20-frame dropouts each,
# tracked on build/sample-db (bash scripts/sample.sh makes it). Each run prints its per-frame answers and
# its fused track against flight.csv's truth, and its frames a second. OUT (default build/flights) holds
# the flights and tracks.
set -euo pipefail
cd "$(dirname "$0")/.."
export HEVPR_MKL=${HEVPR_MKL:-$PWD/build/venv-mkl/lib/libmkl_rt.so.3}
H=${CARGO_TARGET_DIR:-target}/release/hevpr
M=${OUT:-build/flights}
mkdir -p "$M"
grep -m1 "model name" /proc/cpuinfo
i=0
for spec in "lawnmower 12" "transit 10" "random 15" "lawnmower 14" "random 11"; do
  set -- $spec
  i=$((i+1))
  $H synth-flight recipes/sample.toml --within east --path $1 --speed-mps $2 --frames 200 --fps 1 \
    --heights 150,550 --realism hard --dropouts 2:20 --seed $((40+i)) --out $M/f$i
  $H track build/sample-db $M/f$i/*.jpg --csv $M/f$i/flight.csv --out $M/t$i 2>$M/t$i.err || true
done
