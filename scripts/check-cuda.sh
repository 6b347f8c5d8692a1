#!/usr/bin/env bash
# Checks that the `cuda` feature still compiles (`cargo check --features cuda`), with no GPU: NVIDIA's CUDA
# 13.4 compiler wheels from PyPI go into build/venv-cuda (nvcc, NVVM, the CRT and runtime headers, CCCL;
# about 350 MB unpacked), and CUDA_COMPUTE_CAP=90 names the H100's architecture for candle's PTX. cudarc
# 0.19 accepts CUDA up to 13.4 (13.5 panics its build script), hence the pins. Most of its 11 minutes on 2
# cores is nvcc compiling candle's kernels.
#
# `--if-changed` (scripts/test.sh) skips the check when nothing it depends on changed since it last passed:
# the toolchain, Cargo.lock, Cargo.toml, this script and the sources that name the feature, whose SHA-256 a
# passing check writes to scripts/cuda-checked.sha256 (committed with them). hevpr's other code compiles
# the same with the feature on or off, since candle's API is the same either way.
set -euo pipefail
cd "$(dirname "$0")/.."
stamp=scripts/cuda-checked.sha256
inputs() {
  { rustc --version; cat Cargo.lock Cargo.toml scripts/check-cuda.sh
    grep -rl --include='*.rs' 'feature = "cuda"' src | sort | xargs cat; } | sha256sum | cut -d' ' -f1
}
if [ "${1:-}" = --if-changed ] && [ -f "$stamp" ] && [ "$(inputs)" = "$(cat "$stamp")" ]; then
  echo "check-cuda: skipped, nothing it depends on changed since it passed ($stamp)"
  exit 0
fi
venv=build/venv-cuda
[ -x "$venv/bin/pip" ] || python3 -m venv "$venv"
cu=$("$venv/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/nvidia/cu13
if [ ! -x "$cu/bin/nvcc" ]; then
  "$venv/bin/pip" install -q nvidia-cuda-nvcc==13.4.92 nvidia-nvvm==13.4.92 nvidia-cuda-crt==13.4.92 \
    nvidia-cuda-runtime==13.4.92 nvidia-cuda-cccl==13.3.5.0.6
  # Restore the executable bits where the unpacker dropped them.
  chmod +x "$cu"/bin/* "$cu"/nvvm/bin/*
fi
PATH=$cu/bin:$PATH CUDA_ROOT=$cu CUDA_PATH=$cu CUDA_COMPUTE_CAP=90 \
  cargo check --release -p hevpr --features cuda --all-targets
inputs > "$stamp"
echo "check-cuda: passed; $stamp records what it checked"
