#!/usr/bin/env bash
# Encoder throughput, candle against PyTorch (fp32 and bf16 autocast) on the same model sizes, batch
# sizes and thread count, in the same run. Needs a venv with torch and transformers (benches/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
cargo bench --bench encoder 2>/dev/null | grep -E '^(candle|mkl|bf16)'
THREADS=$(nproc) "$PY" benches/encoder_torch.py 2>/dev/null
