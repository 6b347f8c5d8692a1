#!/usr/bin/env bash
# What the tile grid and the height database do to held-out accuracy, with the weights fixed: the 300
# queries `hevpr train --seed 0` simulates inside the sample's east half (seed 1000003, jitter 0.12, the
# level centres), against databases of the east half built from recipes/sample.toml with each weights
# file and each grid: tiles a side apart with 20 height windows a level (the sample's grid until
# 2026-12-18), a tile every 125 m with 20, and every 125 m with 60 (the sample's now).
#   bash benches/heldout.sh [WEIGHTS...]    (default: models/untrained.safetensors models/default.safetensors)
# Reports go to build/heldout/<weights stem>-<grid>/; the summary table is printed. About 12 minutes per
# weights file and grid on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${CARGO_TARGET_DIR:-target}/release/hevpr
out=build/heldout
mkdir -p "$out"
[ $# -gt 0 ] || set -- models/untrained.safetensors models/default.safetensors
read -r epsg bbox < <($bin plan recipes/sample.toml --json | python3 -c "import json, sys
p = json.load(sys.stdin); x0, y0, x1, y1 = p['area_bbox_m']; print(p['epsg'], f'{(x0 + x1) / 2},{y0},{x1},{y1}')")
heights=125,175,225,275,325,375,425,475,525,575
[ -f "$out/q/queries.csv" ] || $bin synth-queries recipes/sample.toml --heights $heights --count 300 --jitter 0.12 \
  --within "$bbox" --seed 1000003 --out "$out/q" > /dev/null
echo "| weights | grid | queries | full R@1 100 m | HE-VPR(1) R@1 | HE-VPR(1) ratio at memory | HE-VPR(5) R@1 | HE-VPR(5) ratio at memory | full R@1, heading unknown | height R@1 50 m |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for w in "$@"; do
  stem=$(basename "$w" .safetensors)
  wabs=$(realpath "$w")
  for grid in side-20 125m-20 125m-60; do
    case $grid in
      side-20) edits=(-e "s#stride_m = 125#stride_fraction = 1.0#" -e "s#samples_per_level = 60#samples_per_level = 20#") ;;
      125m-20) edits=(-e "s#samples_per_level = 60#samples_per_level = 20#") ;;
      125m-60) edits=() ;;
    esac
    dir="$out/$stem-$grid"
    mkdir -p "$dir"
    sed -e "s#\.\./samples/#$PWD/samples/#" -e "s#weights = \"default\"#weights = \"$wabs\"#" \
      -e "s#crs = \"auto\"#crs = \"EPSG:$epsg\"\nbbox = [$bbox]#" -e "s#\.\./build/sample-db#$PWD/$dir/db#" \
      "${edits[@]}" recipes/sample.toml > "$dir/r.toml"
    $bin build "$dir/r.toml" --force -q > /dev/null
    $bin eval "$dir/db" "$out/q/queries.csv" --recipe "$dir/r.toml" --out "$dir/report" -q > /dev/null
    python3 - "$stem" "$grid" "$dir/report/report.json" <<'EOF'
import json, sys
stem, grid, path = sys.argv[1:]
r = json.load(open(path))
modes = {m["name"]: m for m in r["modes"]}
h = r["height"]["recall"]
cells = [f"{stem} | {grid} | {len(r['per_query'])}"]
for name in ["full", "HE-VPR(1)", "HE-VPR(5)", "full, heading unknown (R=4)"]:
    m = modes[name]
    cells.append(f"{m['place_recall']['100'][0] * 100:.1f}")
    if name.startswith("HE"):
        cells.append(f"{m['performance_ratio']['100']:.3f} at {m['memory_usage'] * 100:.1f}%")
cells.append(f"{h['50'][0] * 100:.1f}")
print("| " + " | ".join(cells) + " |")
EOF
  done
done
