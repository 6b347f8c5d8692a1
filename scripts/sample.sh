#!/usr/bin/env bash
# The main job on the bundled sample: system packages, the default encoder, the plan, the database of
# recipes/sample.toml (837 tiles in 10 levels; about 4 minutes on 2 cores), its summary, and one lookup
# of a tile of the 275 m level used as a query photo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/default-model.sh
cargo run --release --quiet -- plan recipes/sample.toml
cargo run --release --quiet -- build recipes/sample.toml
cargo run --release --quiet -- info build/sample-db --verify
cargo run --release --quiet -- tiles recipes/sample.toml --out build/sample-tiles --levels 275 -q
cargo run --release --quiet -- query build/sample-db build/sample-tiles/level=275/h0275-r0002-c0003.png --top 3
