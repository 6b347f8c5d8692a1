#!/usr/bin/env bash
# Encoder throughput, candle against PyTorch (fp32 and bf16 autocast) on the same model sizes, batch
# sizes and thread count, in the same run: one architecture at a time, hevpr then PyTorch, so that the
# two sides of each comparison run minutes apart, not the whole bench apart, on a machine whose speed
# drifts; then MKL's own sgemm on the linear layers' shapes (benches/mkl_sgemm.py). Needs a venv with
# torch and transformers (benches/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export HEVPR_MKL=${HEVPR_MKL:-$PWD/build/venv-mkl/lib/libmkl_rt.so.3}
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
for arch in vits14 vitb14; do
  cargo bench --bench encoder -- "$arch" 2>/dev/null | grep -E '^(candle|linear|mkl|bf16)'
  THREADS=$(nproc) "$PY" benches/encoder_torch.py "$arch" 2>/dev/null
  # MKL's own sgemm on the same linear shapes, where scripts/setup.sh installed MKL.
  if [ -e "$HEVPR_MKL" ]; then THREADS=$(nproc) "$PY" benches/mkl_sgemm.py "$arch"; fi
done
