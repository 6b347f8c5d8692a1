#!/usr/bin/env bash
# bf16 against f32 on the sample: the database of recipes/sample.toml built in each precision with the
# default model, and 300 queries simulated in the sample's east half (ground the default model never
# trained on; seed 1000003, jitter 0.12, the level centres, photos of known heading) evaluated against
# each database with queries encoded in each precision: both pure runs and both mixes.
#   bash benches/precision.sh     (needs scripts/setup.sh's MKL and bash scripts/sample.sh's f32 database)
# Reports go to build/precision/<database>-<queries>/; the table is printed. About 14 minutes for the bf16
# build and 2 minutes per evaluation on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
export HEVPR_MKL=${HEVPR_MKL:-$PWD/build/venv-mkl/lib/libmkl_rt.so.3}
bin=${CARGO_TARGET_DIR:-target}/release/hevpr
out=build/precision
mkdir -p "$out"
precision_of() { python3 -c "import json, sys; print(json.load(open(sys.argv[1]))['encoder'].get('precision', 'f32'))" "$1/manifest.json"; }
[ -f build/sample-db/manifest.json ] && [ "$(precision_of build/sample-db)" = f32 ] ||
  $bin build recipes/sample.toml --force --precision f32 -q > /dev/null
[ -f build/sample-db-bf16/manifest.json ] ||
  /usr/bin/time -f "bf16 build: %e s" $bin build recipes/sample.toml --out build/sample-db-bf16 --precision bf16 -q
read -r bbox < <($bin plan recipes/sample.toml --json | python3 -c "import json, sys
p = json.load(sys.stdin); x0, y0, x1, y1 = p['area_bbox_m']; print(f'{(x0 + x1) / 2},{y0},{x1},{y1}')")
[ -f "$out/q/queries.csv" ] || $bin synth-queries recipes/sample.toml --heights 125,175,225,275,325,375,425,475,525,575 \
  --count 300 --jitter 0.12 --within "$bbox" --seed 1000003 --out "$out/q" > /dev/null
echo "| database | queries | full R@1 100 m | HE-VPR(1) R@1 | HE-VPR(1) ratio | HE-VPR(5) R@1 | HE-VPR(5) ratio | height R@1 50 m | encode s |"
echo "|---|---|---|---|---|---|---|---|---|"
for db in f32 bf16; do
  dbdir=build/sample-db; [ $db = f32 ] || dbdir=build/sample-db-bf16
  for q in f32 bf16; do
    dir="$out/$db-$q"
    $bin eval "$dbdir" "$out/q/queries.csv" --recipe recipes/sample.toml --heading known --precision $q \
      --out "$dir" -q > /dev/null
    python3 - "$db" "$q" "$dir/report.json" <<'PY'
import json, sys
db, q, path = sys.argv[1:]
r = json.load(open(path))
modes = {m["name"]: m for m in r["modes"]}
cells = [db, q, f"{modes['full']['place_recall']['100'][0] * 100:.1f}"]
for name in ["HE-VPR(1)", "HE-VPR(5)"]:
    m = modes[name]
    cells += [f"{m['place_recall']['100'][0] * 100:.1f}", f"{m['performance_ratio']['100']:.3f}"]
cells += [f"{r['height']['recall']['50'][0] * 100:.1f}", f"{r['timing']['encode_s']:.1f}"]
print("| " + " | ".join(cells) + " |")
PY
  done
done
