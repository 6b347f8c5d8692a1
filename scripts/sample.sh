#!/usr/bin/env bash
# The main job on the bundled sample: system packages, the default encoder, the plan, the database of
# recipes/sample.toml (2,837 tiles in 10 levels; about 3 minutes on 2 cores after a 10-minute compile) and
# its self-check (200 simulated photos, about a minute), its summary, and one lookup of a tile of the 275 m level used as a query photo, from the command line
# and over HTTP (hevpr serve), and an evaluation of the bundled simulated queries (build/sample-eval).
# SQL over the shards (`hevpr sql`) is the hevpr-sql binary, which this script does not build: README.md
# says how.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HEVPR_MKL=$PWD/build/venv-mkl/lib/libmkl_rt.so.3
bash scripts/default-model.sh
cargo run --release --quiet -p hevpr -- plan recipes/sample.toml
# --force: build/sample-db is this script's own; a database of an earlier sample recipe is rebuilt, this
# recipe's is reused as it is.
cargo run --release --quiet -p hevpr -- build recipes/sample.toml --force
cargo run --release --quiet -p hevpr -- info build/sample-db --verify
cargo run --release --quiet -p hevpr -- tiles recipes/sample.toml --out build/sample-tiles --levels 275 -q
cargo run --release --quiet -p hevpr -- query build/sample-db build/sample-tiles/centre_m=275/h0275-r0002-c0003.png --top 3

# The sample's simulated queries through full and two-stage search: build/sample-eval/report.md.
cargo run --release --quiet -p hevpr -- eval build/sample-db samples/queries/queries.csv --recipe recipes/sample.toml \
  --out build/sample-eval -q

# The same lookup over HTTP: serve on a free loopback port, post the tile, stop with SIGTERM.
log=$(mktemp)
"${CARGO_TARGET_DIR:-target}/release/hevpr" serve build/sample-db --addr 127.0.0.1:0 > "$log" 2>&1 &
pid=$!
for _ in $(seq 100); do grep -q listening "$log" && break; sleep 0.1; done
url=$(grep -o 'http://[0-9.:]*' "$log")
echo "POST $url/v1/locate?top=3:"
curl -sS --data-binary @build/sample-tiles/centre_m=275/h0275-r0002-c0003.png "$url/v1/locate?top=3" \
  | grep -o '"tile_id":"[^"]*"\|"score":[0-9.]*' | paste - - | head -3
echo "GET $url/ (the map page) and a map tile:"
curl -sS -o /dev/null -w '  / %{http_code} %{content_type} %{size_download} bytes\n' "$url/"
curl -sS -o /dev/null -w '  /v1/map/tiles/native/2/0/0 %{http_code} %{content_type} %{size_download} bytes\n' \
  "$url/v1/map/tiles/native/2/0/0"
kill -TERM $pid
wait $pid
rm -f "$log"
