#!/usr/bin/env bash
# hevpr track on simulated flights (benches/README.md, "Flights"): 5 flights of 200 frames over the
# sample's held-out east half, 150-550 m, hard realism, 1 frame/s at 10-15 m/s, two 20-frame dropouts each,
# tracked on build/sample-db (bash scripts/sample.sh makes it) by `hevpr eval` of each flight's folder.
# Each prints its per-frame answers beside its fused track against flight.csv's truth, the frames each
# dropout took to recover, and its frames a second; the last lines sum up all the flights' frames. OUT
# (default build/flights) holds the flights and the reports (each with track.csv, .geojson, .gpx, .png);
# SEED0 (default 40) the seeds, SEED0+1 to SEED0+5; a flight already in OUT is tracked again, not redrawn (FRESH=1 redraws it).
set -euo pipefail
cd "$(dirname "$0")/.."
export HEVPR_MKL=${HEVPR_MKL:-$PWD/build/venv-mkl/lib/libmkl_rt.so.3}
H=${HEVPR:-${CARGO_TARGET_DIR:-target}/release/hevpr}
M=${OUT:-build/flights}
mkdir -p "$M"
grep -m1 "model name" /proc/cpuinfo
i=0
for spec in "lawnmower 12" "transit 10" "random 15" "lawnmower 14" "random 11"; do
  set -- $spec
  i=$((i+1))
  [ -f "$M/f$i/flight.csv" ] && [ -z "${FRESH:-}" ] || $H synth-flight recipes/sample.toml --within east \
    --path $1 --speed-mps $2 --frames 200 --fps 1 --heights 150,550 --realism hard --dropouts 2:20 \
    --seed $((${SEED0:-40}+i)) --out $M/f$i
  echo "flight $i: $1 at $2 m/s"
  $H eval build/sample-db $M/f$i --out $M/e$i 2>$M/e$i.err
done
python3 - "$M" <<'PY'
import csv, json, math, sys
m = sys.argv[1]
fused, own, rec, fps = [], [], [], []
for i in range(1, 6):
    truth = {r["image"]: r for r in csv.DictReader(open(f"{m}/f{i}/flight.csv"))}
    for r in csv.DictReader(open(f"{m}/e{i}/track.csv")):
        t = truth[r["image"]]
        err = lambda x, y: math.hypot(float(x) - float(t["x"]), float(y) - float(t["y"])) if x else math.inf
        fused.append(err(r["x"], r["y"]))
        own.append(err(r["absolute_x"], r["absolute_y"]))
    rep = json.load(open(f"{m}/e{i}/report.json"))
    rec += [d["fused_after"] for d in rep["track"]["recoveries"]]
    fps.append(rep["frames_per_s"])
for name, e in (("per-frame answers", own), ("fused track", fused)):
    within = lambda d: 100 * sum(v <= d for v in e) / len(e)
    placed = [v for v in e if v < math.inf]
    print(f"all {len(e)} frames, {name}: {len(placed)} placed, mean {sum(placed) / len(placed):.1f} m, "
          f"max {max(placed):.1f} m, {within(25):.1f}% within 25 m, {within(50):.1f}% within 50 m")
print(f"frames after each dropout until within 25 m: {rec}; frames/s {min(fps):.2f}-{max(fps):.2f}")
PY
