"""numpy and FAISS on the matrices and queries benches/search.rs timed, in the same run; prints the
comparison table. Usage: python benches/search_peers.py build/bench-search"""
import json
import statistics
import sys
import time

import faiss
import numpy as np

out = sys.argv[1]
report = json.load(open(f"{out}/hevpr.json"))
results = report["results"]
dims = results[0]["dims"]
queries = np.fromfile(f"{out}/queries.f32", dtype=np.float32).reshape(-1, dims)


def timed(f):
    """Median seconds, repeated for about 1 s (at least 3 times)."""
    f()
    v, start = [], time.perf_counter()
    while len(v) < 3 or (time.perf_counter() - start < 1.0 and len(v) < 50):
        t = time.perf_counter()
        f()
        v.append(time.perf_counter() - t)
    return statistics.median(v)


def numpy_search(m, q, widen):
    if widen:
        # f16 storage: widen a block at a time and use f32 BLAS, as a numpy user would.
        s = np.concatenate([m[i:i + 4096].astype(np.float32) @ q.T for i in range(0, len(m), 4096)])
    else:
        s = m @ q.T
    top = np.argpartition(-s, 5, axis=0)[:5]
    return top


rows_out = []
matrices = {}
for r in results:
    key = (r["file"], r["dtype"])
    if key not in matrices:
        m16 = np.fromfile(f"{out}/{r['file']}", dtype=np.float16).reshape(-1, dims)
        m = m16 if r["dtype"] == "f16" else m16.astype(np.float32)
        if r["dtype"] == "f16":
            index = faiss.IndexScalarQuantizer(dims, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_INNER_PRODUCT)
        else:
            index = faiss.IndexFlatIP(dims)
        index.add(m16.astype(np.float32))
        matrices.clear()
        matrices[key] = (m, index)
    m, index = matrices[key]
    q = np.ascontiguousarray(queries[: r["batch"]])
    t_np = timed(lambda: numpy_search(m, q, r["dtype"] == "f16"))
    t_fa = timed(lambda: index.search(q, 5))
    # The same best hit: each query is a row of the sample level.
    rows_out.append((r, t_np, t_fa))

print(f"threads: hevpr {report['threads']}, faiss {faiss.omp_get_max_threads()}; "
      f"memory bandwidth (hevpr's measure): read {report['read_gb_per_s']:.1f} GB/s, copy {report['copy_gb_per_s']:.1f} GB/s")
print("| matrix | rows | dtype | batch | hevpr ms | numpy ms | FAISS ms | hevpr GB/s | hevpr vs numpy | hevpr vs FAISS |")
print("|---|---|---|---|---|---|---|---|---|---|")
for r, t_np, t_fa in rows_out:
    t = r["seconds"]
    print(f"| {r['case']} | {r['rows']} | {r['dtype']} | {r['batch']} | {t * 1e3:.2f} | {t_np * 1e3:.2f} | {t_fa * 1e3:.2f} "
          f"| {r['gb_per_s']:.1f} | {t_np / t:.2f}x | {t_fa / t:.2f}x |")
bs = report.get("bytes_searched")
if bs:
    print(f"\nBytes searched, {bs['queries']} sample tiles as queries (default model):")
    print("| mode | bytes searched / full | levels searched | tile itself first |")
    print("|---|---|---|---|")
    for row in bs["rows"]:
        print(f"| {row['mode']} | {100 * row['fraction']:.1f}% | {row['levels']:.2f} | {100 * row['self_first']:.0f}% |")
