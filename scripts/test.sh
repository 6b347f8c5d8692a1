#!/usr/bin/env bash
# Every test: system packages, the default encoder (for its parity test), formatting, lints (with and
# without the `sql` feature) and docs with warnings denied, that the `cuda` feature compiles
# (scripts/check-cuda.sh, PyPI's CUDA compiler, no GPU), cargo's tests, and the independent checks
# (pyarrow reads a built database, numpy recomputes an evaluation report, DataFusion checks `hevpr sql`).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HEVPR_MKL=$PWD/build/venv-mkl/lib/libmkl_rt.so.3
bash scripts/default-model.sh
cargo fmt --check
cargo clippy --release --all-targets -- -D warnings
cargo clippy --release --no-default-features --all-targets -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --release --no-deps
bash scripts/check-cuda.sh
cargo test --release
bash tests/independent/run.sh
