#!/usr/bin/env bash
# The map page of `hevpr serve` in a real browser (Debian's headless Chromium, driven by playwright-core
# under `node --test`): a database of the sample's 500-600 m levels (tiles a side apart) built with the
# default encoder in f32 (so that every CPU draws the same answers), three geotagged photos simulated from
# it, and `hevpr serve` on loopback; page.test.mjs says what it checks.
# scripts/test.sh runs it; $HEVPR names the hevpr binary (default: the release build).
set -euo pipefail
# A relative $HEVPR is the caller's, from the directory it was given in.
hevpr=${HEVPR:+$(realpath "$HEVPR")}
cd "$(dirname "$0")"
root=$(cd ../.. && pwd)
hevpr=${hevpr:-$root/target/release/hevpr}
model=$root/models/default.safetensors
[ -f "$model" ] || { echo "tests/ui: $model is absent: run scripts/default-model.sh" >&2; exit 1; }
command -v chromium >/dev/null || { echo "tests/ui: chromium is not installed: run scripts/setup.sh" >&2; exit 1; }
[ -d node_modules/playwright-core ] || { echo "tests/ui: its npm packages are not installed: run scripts/setup.sh" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
sed -e "s#\.\./samples/#$root/samples/#" \
    -e 's#^min_height_m = 100#min_height_m = 500#' \
    -e 's#^stride_m = 125#stride_fraction = 1.0#' \
    -e 's#^samples_per_level = 60#samples_per_level = 3#' \
    -e 's#^photos = 200#photos = 0#' \
    -e "s#^weights = \"default\"#weights = \"$model\"#" \
    "$root/recipes/sample.toml" > "$work/recipe.toml"
"$hevpr" build "$work/recipe.toml" --out "$work/db" -q --precision f32
"$hevpr" synth-queries "$work/recipe.toml" --heights 520,560,590 --count 3 --seed 33 --realism mild \
  --out "$work/photos" > /dev/null
printf 'not an image\n' > "$work/notes.txt"
HEVPR="$hevpr" HEVPR_DB="$work/db" HEVPR_PHOTOS="$work/photos" HEVPR_TEXT="$work/notes.txt" \
  node --test --test-reporter=spec page.test.mjs
