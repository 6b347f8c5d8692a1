#!/usr/bin/env bash
# Every test: system packages, the workspace's release build (hevpr, and hevpr-sql with DataFusion), the
# default encoder (for its parity test), formatting, lints and docs with warnings denied (one check pass
# of the workspace serves all three), that the `cuda` feature compiles (scripts/check-cuda.sh, PyPI's CUDA
# compiler, no GPU), cargo's tests (one integration-test binary, tests/it), and the independent checks
# (pyarrow reads a built database, numpy recomputes an evaluation report, DataFusion checks `hevpr sql`).
# benches/README.md times each step.
set -euo pipefail
cd "$(dirname "$0")/.."
step() { printf '\n== %s (%s)\n' "$1" "$(date -u +%H:%M:%S)"; }
step setup
bash scripts/setup.sh
export HEVPR_MKL=$PWD/build/venv-mkl/lib/libmkl_rt.so.3
step build
cargo build --release --workspace
step default-model
HEVPR=${CARGO_TARGET_DIR:-target}/release/hevpr bash scripts/default-model.sh
step fmt
cargo fmt --all --check
step clippy
cargo clippy --release --workspace --all-targets -- -D warnings
step doc
RUSTDOCFLAGS="-D warnings" cargo doc --release --workspace --no-deps
step cuda
bash scripts/check-cuda.sh
step test
cargo test --release --workspace
step independent
bash tests/independent/run.sh
step done
