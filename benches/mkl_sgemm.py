"""MKL's f32 product (cblas_sgemm) with MKL's own threading, on the shapes of one backbone block's linear
layers at batch 16 (benches/encoder.rs prints gemm's rate on the same shapes): whether MKL's sgemm would
be faster than the `gemm` crate that hevpr's f32 path runs. Usage: `mkl_sgemm.py ARCH`, with $HEVPR_MKL
naming libmkl_rt.so (OpenMP threading, $THREADS threads)."""

import ctypes
import os
import statistics
import sys
import time

import numpy as np

HIDDEN = {"vits14": 384, "vitb14": 768}
THREADING_INTEL = 0
arch = sys.argv[1]
threads = int(os.environ.get("THREADS", os.cpu_count()))

lib = ctypes.CDLL(os.environ["HEVPR_MKL"], mode=ctypes.RTLD_GLOBAL)
lib.MKL_Set_Threading_Layer(ctypes.c_int(THREADING_INTEL))
lib.MKL_Set_Num_Threads(ctypes.c_int(threads))
sgemm = lib.cblas_sgemm
i64, ptr, f32 = ctypes.c_int64, ctypes.c_void_p, ctypes.c_float
sgemm.argtypes = [ctypes.c_int] * 3 + [i64] * 3 + [f32, ptr, i64, ptr, i64, f32, ptr, i64]
ROW_MAJOR, NO_TRANS, TRANS = 101, 111, 112

d = HIDDEN[arch]
m = 16 * (16 * 16 + 1)
rng = np.random.default_rng(0)
for name, n, k in (("qkv", 3 * d, d), ("proj", d, d), ("fc1", 4 * d, d), ("fc2", d, 4 * d)):
    x = rng.standard_normal((m, k), dtype=np.float32)
    w = rng.standard_normal((n, k), dtype=np.float32)
    y = np.empty((m, n), np.float32)

    def run():
        sgemm(ROW_MAJOR, NO_TRANS, TRANS, m, n, k, 1.0, x.ctypes.data, k, w.ctypes.data, k, 0.0, y.ctypes.data, n)

    run()
    if not np.allclose(y[:4], x[:4] @ w.T, rtol=1e-3, atol=1e-2):
        sys.exit(f"mkl sgemm {name}: wrong product")
    times = []
    for _ in range(5):
        t = time.perf_counter()
        run()
        times.append(time.perf_counter() - t)
    rate = 2 * m * n * k / statistics.median(times) / 1e9
    print(f"mkl sgemm f32 {arch} batch=16 {name} {m}x{n}x{k} (OpenMP, {threads} threads): {rate:.1f} GFLOP/s")
