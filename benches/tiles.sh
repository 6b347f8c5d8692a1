#!/usr/bin/env bash
# Tiles per second of `hevpr tiles` on the sample against a Python rasterio cutter doing the same tiles
# with the same resampling, in the same run; and how the time grows with the number of tiles.
# Needs: a release build, and a Python venv with rasterio, numpy and pyarrow (benches/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
BIN=target/release/hevpr
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
for frac in 1.0 0.5 0.25; do
  sed "s/stride_m = 125/stride_fraction = $frac/" recipes/sample.toml > "$work/r.toml"
  sed -i "s#\.\./samples/#$PWD/samples/#" "$work/r.toml"
  start=$(date +%s.%N)
  $BIN tiles "$work/r.toml" --out "$work/tiles" -q > /dev/null
  end=$(date +%s.%N)
  n=$($PY -c "import pyarrow.parquet as pq; print(pq.read_metadata('$work/tiles/tiles.parquet').num_rows)")
  echo "hevpr stride_fraction=$frac tiles=$n seconds=$(echo "$end - $start" | bc) tiles_per_s=$(echo "$n / ($end - $start)" | bc -l | cut -c1-6)"
  $PY benches/py_cutter.py "$work/tiles/tiles.parquet" samples/haiti_rgbn_5m.tif "$work/py1" --workers 1
  $PY benches/py_cutter.py "$work/tiles/tiles.parquet" samples/haiti_rgbn_5m.tif "$work/py2" --workers "$(nproc)"
  rm -rf "$work/py1" "$work/py2"
done
