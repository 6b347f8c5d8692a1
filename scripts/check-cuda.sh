#!/usr/bin/env bash
# Checks that the `cuda` feature still compiles (`cargo check --features cuda`), with no GPU: NVIDIA's CUDA
# 13.4 compiler wheels from PyPI go into build/venv-cuda (nvcc, NVVM, the CRT and runtime headers, CCCL;
# about 350 MB unpacked), and CUDA_COMPUTE_CAP=90 names the H100's architecture for candle's PTX. cudarc
# 0.19 accepts CUDA up to 13.4 (13.5 panics its build script), hence the pins. The whole workspace is
# checked, as scripts/test.sh's clippy pass checks it, so only candle and what uses it are checked again.
set -euo pipefail
cd "$(dirname "$0")/.."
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
  cargo check --release --workspace --features hevpr/cuda --all-targets
