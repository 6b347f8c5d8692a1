#!/usr/bin/env bash
# The main job on the bundled sample: system packages, the default encoder, the plan, the database of
# recipes/sample.toml (837 tiles in 10 levels; about 4 minutes on 2 cores) and its summary.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/default-model.sh
cargo run --release --quiet -- plan recipes/sample.toml
cargo run --release --quiet -- build recipes/sample.toml
cargo run --release --quiet -- info build/sample-db --verify
