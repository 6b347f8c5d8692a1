"""FAISS IndexIVFPQ on the region benches/region.rs wrote, with the same budget (256 one-byte subquantisers),
the same 1,024 lists, the same training rows and queries, by inner product, on 2 threads; searched one query
at a time at each checkpoint and probe count. Writes OUT/faiss.json and OUT/lookup_time.png (time per lookup
against tiles, hevpr and FAISS, log-log), and prints the side-by-side table.

Usage: python benches/region_faiss.py OUT [--reuse]
--reuse takes FAISS's figures from OUT/faiss.json of an earlier run on the same region and queries (after a
rerun of benches/region.rs with other re-rank lengths), and only redraws the table and the plot.
"""

import json
import sys
import time
from pathlib import Path

import faiss
import numpy as np
import pyarrow.parquet as pq

out = Path(sys.argv[1])
meta = json.loads((out / "region.json").read_text())
d, lists, m, n = meta["dims"], meta["lists"], meta["bytes_per_tile"], meta["tiles"]
faiss.omp_set_num_threads(meta["threads"])
queries = np.fromfile(out / "queries.f32", dtype=np.float32).reshape(-1, d)
train_ids = np.fromfile(out / "train_rows.u32", dtype=np.uint32)
shards = [out / "region" / s for s in meta["shards"]]
shard_rows = 2048


def descriptors(path):
    col = pq.read_table(path, columns=["descriptor"]).column("descriptor").combine_chunks()
    return col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, d)


reuse = "--reuse" in sys.argv[2:]
if reuse:
    results = json.loads((out / "faiss.json").read_text())["results"]
    print(f"FAISS figures from {out / 'faiss.json'}")
else:
    # The training rows, shard by shard.
    t = time.time()
    train = np.empty((len(train_ids), d), dtype=np.float32)
    by_shard = train_ids // shard_rows
    k = 0
    for s in np.unique(by_shard):
        rows = descriptors(shards[s])
        want = train_ids[by_shard == s] - s * shard_rows
        train[k : k + len(want)] = rows[want]
        k += len(want)
    quantiser = faiss.IndexFlatIP(d)
    index = faiss.IndexIVFPQ(quantiser, d, lists, m, 8, faiss.METRIC_INNER_PRODUCT)
    index.train(train)
    train_s = time.time() - t
    del train

    results = []
    added, t_add = 0, 0.0
    checkpoints = meta["checkpoints"]
    for ci, size in enumerate(checkpoints):
        while added < size:
            rows = descriptors(shards[added // shard_rows])
            t = time.time()
            index.add(rows)
            t_add += time.time() - t
            added += len(rows)
        exact = np.array(meta["exact_best"][ci])
        for p in meta["probes"]:
            index.nprobe = p
            times, found, at1 = [], 0, 0
            index.search(queries[:1], 100)
            for qi in range(len(queries)):
                t = time.perf_counter()
                _, ids = index.search(queries[qi : qi + 1], 100)
                times.append((time.perf_counter() - t) * 1e3)
                found += exact[qi] in ids[0]
                at1 += ids[0][0] == exact[qi]
            times.sort()
            r = {
                "tiles": size,
                "probes": p,
                "lookup_ms_median": times[len(times) // 2],
                "lookup_ms_p95": times[len(times) * 95 // 100],
                "recall_at_100": found / len(queries),
                "r_at_1": at1 / len(queries),
                "code_bytes": int(index.ntotal) * (index.code_size + 8),
            }
            print(json.dumps(r), flush=True)
            results.append(r)
    (out / "faiss.json").write_text(
        json.dumps({"faiss": faiss.__version__, "train_s": train_s, "add_s": t_add, "results": results}, indent=1)
    )

print("\n| tiles | probes | re-ranked | hevpr lookup ms (scan + re-rank) | hevpr recall@100 | hevpr R@1 | FAISS lookup ms | FAISS recall@100 | FAISS R@1 | hevpr index in memory |")
print("|---|---|---|---|---|---|---|---|---|---|")
theirs = {(r["tiles"], r["probes"]): r for r in results}
for o in meta["results"]:
    r = theirs[(o["tiles"], o["probes"])]
    print(
        f"| {o['tiles']:,} | {o['probes']} | {o['rerank']} | {o['lookup_ms_median']:.1f} ({o['scan_ms_median']:.1f} + {o['rerank_ms_median']:.1f}) | "
        f"{o['recall_at_100']:.3f} | {o['r_at_1_after_rerank']:.3f} | {r['lookup_ms_median']:.1f} | {r['recall_at_100']:.3f} | "
        f"{r['r_at_1']:.3f} | {o['index_bytes'] / 2**20:.0f} MiB |"
    )

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

fig, ax = plt.subplots(figsize=(7, 4.5))
rerank = max(meta.get("reranks", [100]))
for p in meta["probes"]:
    ours = [r for r in meta["results"] if r["probes"] == p and r["rerank"] == rerank]
    xs = [r["tiles"] for r in ours]
    ax.plot(xs, [r["lookup_ms_median"] for r in ours], "o-", label=f"hevpr ivf-pq, {p} probes (scan + re-rank {rerank})")
    ax.plot(xs, [r["scan_ms_median"] for r in ours], "^:", label=f"hevpr code scan only, {p} probes")
    ax.plot(xs, [r["lookup_ms_median"] for r in results if r["probes"] == p], "s--", label=f"FAISS IndexIVFPQ, {p} probes")
ax.set_xscale("log")
ax.set_yscale("log")
ax.set_xlabel("tiles")
ax.set_ylabel("ms per lookup (median, 2 threads)")
ax.set_title(f"{m} B per tile, {lists} lists, {meta['cpu']}", fontsize=9)
ax.grid(True, which="both", alpha=0.3)
ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(out / "lookup_time.png", dpi=120)
print(f"plot: {out / 'lookup_time.png'}")
