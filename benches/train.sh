#!/usr/bin/env bash
# Training throughput, candle against PyTorch on the same branch-only step (same sizes, batch, threads),
# in the same run. Needs a venv with torch, transformers and pytorch-metric-learning (benches/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
cargo bench --bench train 2>/dev/null
THREADS=$(nproc) "$PY" benches/train_torch.py 2>/dev/null
