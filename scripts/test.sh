#!/usr/bin/env bash
# Every test: system packages, hevpr's release build (the one scripts/sample.sh makes), the default encoder
# (for its parity test), formatting, lints and docs with warnings denied, hevpr-sql (DataFusion) linted,
# built and tested in the unoptimised `quick` profile, that the `cuda` feature compiles (scripts/check-cuda.sh,
# skipped when nothing it depends on changed since it last passed), cargo's tests (one integration-test
# binary, tests/it, which runs `hevpr sql` through the quick hevpr-sql), and the independent checks
# (pyarrow reads a built database, numpy recomputes an evaluation report, DataFusion checks `hevpr sql`), and
# the map page of `hevpr serve` in headless Chromium (tests/ui).
# benches/README.md times each step.
set -euo pipefail
cd "$(dirname "$0")/.."
step() { printf '\n== %s (%s)\n' "$1" "$(date -u +%H:%M:%S)"; }
target=${CARGO_TARGET_DIR:-target}
step setup
bash scripts/setup.sh
export HEVPR_MKL=$PWD/build/venv-mkl/lib/libmkl_rt.so.3
step build
cargo build --release -p hevpr
step default-model
HEVPR=$target/release/hevpr bash scripts/default-model.sh
step fmt
cargo fmt --all --check
step clippy
cargo clippy --release -p hevpr --all-targets -- -D warnings
step doc
RUSTDOCFLAGS="-D warnings" cargo doc --release -p hevpr --no-deps
step sql
cargo clippy --profile quick -p hevpr-sql --all-targets -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --profile quick -p hevpr-sql --no-deps
cargo test --profile quick -p hevpr-sql
# `hevpr sql` in the tests below runs this build.
HEVPR_SQL=$(cd "$target/quick" && pwd)/hevpr-sql
export HEVPR_SQL
step cuda
bash scripts/check-cuda.sh --if-changed
step test
cargo test --release -p hevpr
step independent
bash tests/independent/run.sh
step browser
HEVPR=$target/release/hevpr bash tests/ui/run.sh
step done
