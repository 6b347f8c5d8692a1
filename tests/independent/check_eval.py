"""Recomputes an `hevpr eval` report with numpy alone from the database's shards and the report's
descriptors.parquet, and checks every metric in report.json: positives, place recall for full search and
HE-VPR(K), memory usage, performance ratio, height recall, mean error and the confusion matrix.

    python tests/independent/check_eval.py DB REPORT_DIR
"""

import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq

db, out = sys.argv[1], sys.argv[2]
manifest = json.load(open(os.path.join(db, "manifest.json")))
report = json.load(open(os.path.join(out, "report.json")))
for name in ["report.md", "recall.png", "memory.png", "height_confusion.png"]:
    assert os.path.getsize(os.path.join(out, name)) > 0, name

place_rows, height_rows = [], []
for s in manifest["shards"]:
    t = pq.read_table(os.path.join(db, s["path"])).to_pydict()
    (place_rows if s["kind"] == "place" else height_rows).append(t)


def stack(tables, col):
    return np.concatenate([np.asarray(t[col], dtype=np.float64).reshape(len(t[col]), -1) for t in tables])


tiles_x = np.concatenate([t["x"] for t in place_rows])
tiles_y = np.concatenate([t["y"] for t in place_rows])
tiles_level = np.concatenate([t["level"] for t in place_rows])
tiles_id = np.concatenate([t["tile_id"] for t in place_rows])
place = stack(place_rows, "descriptor")
height = stack(height_rows, "descriptor")
height_level = np.concatenate([t["level"] for t in height_rows])
centres = np.array([l["centre_m"] for l in manifest["levels"]])
existing = [l["index"] for l in manifest["levels"] if l["tiles"] > 0]
bytes_per_row = manifest["encoder"]["place_dims"] * (2 if manifest["encoder"]["dtype"] == "f16" else 4)
full_bytes = len(place) * bytes_per_row

q = pq.read_table(os.path.join(out, "descriptors.parquet")).to_pydict()
qx, qy = np.array(q["x"]), np.array(q["y"])
qh = np.array([np.nan if h is None else h for h in q["height_m"]])
qheight = np.asarray(q["height"], dtype=np.float64)
qplace = np.asarray(q["place"], dtype=np.float64)
n = len(qx)
assert n == report["queries"]["count"] == len(report["per_query"])

dist = np.hypot(tiles_x[None, :] - qx[:, None], tiles_y[None, :] - qy[:, None])
nearest = dist.min(axis=1)
np.testing.assert_allclose(nearest, [p["nearest_tile_m"] for p in report["per_query"]], rtol=1e-9)

place_scores = qplace @ place.T
height_scores = qheight @ height.T
ns, hns = report["recall_ns"], report["height_ns"]


def top(scores, k):
    # Best first; ties keep the lower index, as hevpr's heap does.
    order = np.lexsort((np.arange(len(scores)), -scores))
    return order[:k]


def close(a, b, what):
    assert abs(a - b) < 1e-9, f"{what}: numpy {a} hevpr {b}"


full_sums = {}
near_ties = 0
# descriptors.parquet holds one row per query of the first heading mode; modes that searched rotations
# merge several rows per query and are hevpr's own (tests/heading.rs checks them).
checked = [m for m in report["modes"] if m["heading"] == report["descriptors_heading"] and m["rotations"] == 1]
assert checked, "no mode to check"
for mode in checked:
    k = mode["k"]
    hits, usage, fallbacks = [], 0.0, 0
    for i in range(n):
        if k is None:
            levels = existing
        else:
            picked = []
            for r in top(height_scores[i], k):
                if height_level[r] not in picked:
                    picked.append(int(height_level[r]))
            levels = [l for l in picked if l in existing]
            if not levels:
                levels, fallbacks = existing, fallbacks + 1
        mask = np.isin(tiles_level, levels)
        idx = np.nonzero(mask)[0]
        s = place_scores[i, idx]
        # hevpr orders equal scores by tile id; exact ties do not occur in practice.
        best = idx[np.argsort(-s, kind="stable")[: max(ns)]]
        got = report["per_query"][i]["modes"][mode["name"]]["tile_ids"]
        if list(tiles_id[best]) != got:
            # Only a reordering of scores equal to within rounding (f32 sums in another order) may differ.
            pos = {t: j for j, t in enumerate(tiles_id)}
            mine = place_scores[i, best]
            theirs = place_scores[i, [pos[t] for t in got]]
            assert np.abs(mine - theirs).max() < 1e-5, f"{mode['name']} query {i}: numpy {list(tiles_id[best])} hevpr {got}"
            near_ties += 1
        hits.append(dist[i, best])
        usage += mask.sum() * bytes_per_row / full_bytes
    close(usage / n, mode["memory_usage"], f"{mode['name']} memory usage")
    assert fallbacks == mode["fallbacks"], mode["name"]
    for t in report["thresholds_m"]:
        key = f"{t:g}"
        positive = nearest <= t
        assert report["no_positive"][key] == int((~positive).sum()), key
        recall = [np.mean([(h[:m] <= t).any() for h, p in zip(hits, positive) if p]) if positive.any() else 0.0 for m in ns]
        for a, b in zip(recall, mode["place_recall"][key]):
            close(a, b, f"{mode['name']} recall at {t} m")
        if k is None:
            full_sums[key] = sum(recall[:3])
        ratio = sum(recall[:3]) / full_sums[key] if full_sums[key] > 0 else None
        b = mode["performance_ratio"][key]
        assert (ratio is None) == (b is None), key
        if ratio is not None:
            close(ratio, b, f"{mode['name']} performance ratio at {t} m")

labels = np.array([[centres[height_level[r]] for r in top(height_scores[i], max(hns))] for i in range(n)])
known = ~np.isnan(qh)
for t in report["height_thresholds_m"]:
    for m, b in zip(hns, report["height"]["recall"][f"{t:g}"]):
        a = np.mean([(np.abs(labels[i, :m] - qh[i]) <= t).any() for i in range(n) if known[i]])
        close(a, b, f"height R@{m} at {t} m")
close(np.mean(np.abs(labels[known, 0] - qh[known])), report["height"]["mean_abs_error_m"], "height mean error")
confusion = np.zeros((len(centres), len(centres)), dtype=int)
for i in np.nonzero(known)[0]:
    truth = [j for j, l in enumerate(manifest["levels"]) if l["min_m"] <= qh[i] < l["max_m"]]
    if truth:
        confusion[truth[0], list(centres).index(labels[i, 0])] += 1
assert confusion.tolist() == report["height"]["confusion"], "confusion matrix"

# Localisation: every figure recomputed from the per-query table, refined and retrieval only, by mode.
located = 0
for key, fig in report["localisation"].items():
    for kind in ["refined", "retrieval_only"]:
        rows = [q["localisation"][key][kind] for q in report["per_query"]]
        err = np.array([np.hypot(r["x"] - q["x"], r["y"] - q["y"]) for r, q in zip(rows, report["per_query"])])
        for r, e in zip(rows, err):
            close(e, r["error_m"], f"{key} {kind} error")
        f = fig[kind]
        close(np.median(err), f["error_m"]["median"], f"{key} {kind} median error")
        close(np.mean(err), f["error_m"]["mean"], f"{key} {kind} mean error")
        close(np.percentile(err, 90), f["error_m"]["p90"], f"{key} {kind} p90 error")
        for d, v in f["within_m"].items():
            close(np.mean(err <= float(d)), v, f"{key} {kind} within {d} m")
        conf = np.array([r["confidence"] for r in rows])
        sure = conf >= 0.9
        close(np.mean(sure), f["confidence"]["coverage_at_0.9"], f"{key} {kind} coverage at 0.9")
        if sure.any():
            close(np.mean(err[sure] <= 25), f["confidence"]["precision_at_0.9"], f"{key} {kind} precision at 0.9")
        bins = np.minimum((conf * 10).astype(int), 9)
        ece = sum(abs(conf[bins == b].sum() - (err[bins == b] <= 25).sum()) for b in range(10)) / len(conf)
        close(ece, f["confidence"]["ece"], f"{key} {kind} ECE")
        close(np.mean([r["refined"] for r in rows]), f["refined_fraction"], f"{key} {kind} refined fraction")
        located += 1
print(f"check_eval: {n} queries, {len(checked)} of {len(report['modes'])} modes, every metric equals numpy's, "
      f"{located} localisation tables; "
      f"{near_ties} hit lists reorder near-equal scores ({out})")
