#!/usr/bin/env bash
# Every test: system packages, the default encoder (for its parity test), formatting, lints and docs with
# warnings denied, cargo's tests, and the independent checks (pyarrow reads a built database, numpy
# recomputes an evaluation report).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/default-model.sh
cargo fmt --check
cargo clippy --release --all-targets -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --release --no-deps
cargo test --release
bash tests/independent/run.sh
