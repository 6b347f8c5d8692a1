#!/usr/bin/env bash
# `hevpr build`: peak memory (max RSS) and time against the number of tiles, with a tiny encoder so the
# pipeline, not the network, is measured (the default model's build rate is in benches/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
bin=${CARGO_TARGET_DIR:-target}/release/hevpr
$bin weights import --backbone tests/fixtures/encoder/tiny_meta.pth --heads 4 --image-size 112 --out "$work/tiny.safetensors" > /dev/null
for frac in 1.0 0.5 0.25 0.15; do
  sed -e "s#\.\./samples/#$PWD/samples/#" -e "s#weights = \"default\"#weights = \"$work/tiny.safetensors\"#" \
      -e "s#stride_m = 125#stride_fraction = $frac#" recipes/sample.toml > "$work/r.toml"
  rm -rf "$work/db"
  /usr/bin/time -f "%M %e" -o "$work/time" $bin build "$work/r.toml" --out "$work/db" -q --json > "$work/out.json"
  read -r rss secs < "$work/time"
  tiles=$(grep -o '"tiles_kept": [0-9]*' "$work/out.json" | grep -o '[0-9]*$')
  echo "stride_fraction=$frac tiles=$tiles seconds=$secs max_rss_mib=$((rss / 1024))"
done
