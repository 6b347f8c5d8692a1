#!/usr/bin/env bash
# The place stage against numpy and FAISS (faiss-cpu from PyPI) on the same matrices, in one run, and the
# bytes two-stage search scores at K = 1, 5, 10. Needs the sample database (bash scripts/sample.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${HEVPR_BENCH_OUT:-build/bench-search}
venv=build/venv-bench
[ -x $venv/bin/python ] || python3 -m venv $venv
$venv/bin/pip install -q numpy faiss-cpu
HEVPR_BENCH_OUT=$out cargo bench --quiet --bench search
$venv/bin/python benches/search_peers.py "$out"
