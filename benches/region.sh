#!/usr/bin/env bash
# A region-sized compact index against FAISS IndexIVFPQ (faiss-cpu from PyPI) on the same descriptors, in
# one run: benches/region.rs draws the region (2,000,000 tiles unless HEVPR_REGION_TILES says), writes its
# place shards, trains and searches hevpr's ivf-pq index; benches/region_faiss.py does the same with FAISS
# and plots the time per lookup against the tile count. Needs the sample database (bash scripts/sample.sh)
# and about 35 GB of disk for 2 million tiles' shards.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${HEVPR_BENCH_OUT:-build/bench-region}
venv=build/venv-bench
[ -x $venv/bin/python ] || python3 -m venv $venv
$venv/bin/pip install -q numpy faiss-cpu pyarrow matplotlib
HEVPR_BENCH_OUT=$out cargo bench --quiet --bench region
# HEVPR_FAISS_REUSE=1 keeps FAISS's figures from the last run on the same region (faiss.json).
$venv/bin/python benches/region_faiss.py "$out" ${HEVPR_FAISS_REUSE:+--reuse}
