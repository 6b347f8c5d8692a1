#!/usr/bin/env bash
# Builds a small database with a tiny encoder and reads it back with pyarrow (PyPI), independently of
# hevpr's own reader, and opens its folders with Hive-aware readers (pyarrow.dataset, DuckDB, DataFusion);
# reads its map with tifffile (no GDAL) against a tile set;
# checks `hevpr sql` against numpy and DataFusion; then evaluates simulated queries on it and recomputes
# the report with numpy; then builds one in 3 parts through a local Ray cluster (loopback only) and
# compares it with a plain build. Needs a release build and python3 with pip.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=build/venv-independent
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -c "import pyarrow, numpy, duckdb, datafusion, ray, tifffile, imagecodecs, PIL" 2>/dev/null ||
  "$venv/bin/pip" install -q pyarrow numpy duckdb datafusion ray tifffile imagecodecs pillow
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
bin=${CARGO_TARGET_DIR:-target}/release/hevpr
$bin weights import --backbone tests/fixtures/encoder/tiny_meta.pth --heads 4 --image-size 112 --out "$work/tiny.safetensors" > /dev/null
for dtype in f16 f32; do
  sed -e "s#\.\./samples/#$PWD/samples/#" -e "s#weights = \"default\"#weights = \"$work/tiny.safetensors\"#" \
      -e "s#dtype = \"f16\"#dtype = \"$dtype\"#" -e "s#stride_m = 125#stride_fraction = 0.5#" recipes/sample.toml > "$work/r.toml"
  $bin build "$work/r.toml" --out "$work/db-$dtype" -q > /dev/null
  $bin info "$work/db-$dtype" --json --verify > "$work/info.json"
  "$venv/bin/python" tests/independent/check_db.py "$work/db-$dtype" "$work/info.json"
  "$venv/bin/python" tests/independent/check_hive.py "$work/db-$dtype"
done
# `hevpr sql` against numpy and DataFusion's own ranking, one tile's photo as the query.
$bin tiles "$work/r.toml" --levels 325 --out "$work/tiles" -q > /dev/null
photo=$(ls "$work"/tiles/centre_m=325/*.png | sed -n 3p)
# The map against tifffile's own reading of it and the tile set's pixels.
"$venv/bin/python" tests/independent/check_map.py "$work/db-f16" "$work/tiles"
$bin encode --weights "$work/tiny.safetensors" "$photo" --out "$work/q.parquet" > /dev/null
for dtype in f16 f32; do
  "$venv/bin/python" tests/independent/check_sql.py "$bin" "$work/db-$dtype" "$work/q.parquet"
done
# `hevpr eval` against numpy: simulated queries through each database, every metric recomputed.
$bin synth-queries "$work/r.toml" --heights 150,250,350,450,550 --count 30 --out "$work/queries" > /dev/null
for dtype in f16 f32; do
  $bin eval "$work/db-$dtype" "$work/queries/queries.csv" --weights "$work/tiny.safetensors" --recipe "$work/r.toml" \
      --examples 4 --out "$work/eval-$dtype" -q > /dev/null
  "$venv/bin/python" tests/independent/check_eval.py "$work/db-$dtype" "$work/eval-$dtype"
done
# A partitioned build through a real local Ray cluster (head + one worker on 127.0.0.1) against a plain one
# (no self-check: each database would record its own, with its own time).
sed -e "s#\.\./samples/#$PWD/samples/#" -e "s#weights = \"default\"#weights = \"$work/tiny.safetensors\"#" \
    -e "s#min_height_m = 100#min_height_m = 300#" -e "s#samples_per_level = 60#samples_per_level = 3#" \
    -e "s#stride_m = 125#stride_fraction = 1.0#" -e "s#photos = 200#photos = 0#" \
    recipes/sample.toml > "$work/ray.toml"
"$venv/bin/python" tests/independent/check_ray.py "$(cd "$(dirname "$bin")" && pwd)/hevpr" "$work/ray.toml" "$work"
