#!/usr/bin/env bash
# Every test: system packages, the default encoder (for its parity test), cargo's tests, and the
# independent pyarrow reading of a built database.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/default-model.sh
cargo test --release
bash tests/independent/run.sh
