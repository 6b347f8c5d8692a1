#!/usr/bin/env bash
# Refinement of the default lookup's top K = 5 candidates on 2 cores, split by stage (read, features,
# match, fit; summed over candidates, which run in parallel), against the lookup itself (encode, height,
# place) in the same run: fresh hard-realism photos of the sample's held-out east half at 150-550 m,
# heading known. Needs `bash scripts/sample.sh` first (or DB=another build of recipes/sample.toml). COUNT
# photos (default 100); K candidates (5); MATCHER sift (default) or dinov2.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${CARGO_TARGET_DIR:-target}/release/hevpr
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
count=${COUNT:-100}
$bin synth-queries recipes/sample.toml --within east --heights 150,200,250,300,350,400,450,500,550 \
  --count "$count" --seed 77 --realism hard --out "$work/q" > /dev/null
$bin eval "${DB:-build/sample-db}" "$work/q/queries.csv" --out "$work/report" -q --heading known --ks 5 \
  --refine "${K:-5}" --matcher "${MATCHER:-sift}" > /dev/null
python3 - "$work/report/report.json" <<'PY'
import json, sys
import statistics as st
r = json.load(open(sys.argv[1]))
q = [p["localisation"]["known"] for p in r["per_query"]]
def pct(v, p):
    v = sorted(v); k = (len(v) - 1) * p / 100; f = int(k)
    return v[f] + (v[min(f + 1, len(v) - 1)] - v[f]) * (k - f)
l = r["localisation"]["known"]
print(f"{len(q)} photos, K = {l['refine']}, matcher {l['matcher']}, {r['database']['tiles']} tiles")
tot = [x["refine_ms"] for x in q]
print(f"refinement per photo (wall): p50 {pct(tot, 50):.0f} ms, p95 {pct(tot, 95):.0f} ms")
for s in ["read", "features", "match", "fit"]:
    v = [x["refine_stages_ms"][s] for x in q]
    print(f"  {s:8s} (CPU, summed over candidates): p50 {pct(v, 50):.0f} ms, p95 {pct(v, 95):.0f} ms")
m = [x for x in r["modes"] if x["name"] == "HE-VPR(5)"][0]["latency_ms"]
print(f"the lookup before it: encode p50 {m['encode']['p50']:.0f} ms, height {m['height']['p50']:.1f} ms, "
      f"place {m['place']['p50']:.1f} ms; refinement / lookup = {pct(tot, 50) / m['total']['p50']:.2f}x")
f = r["localisation"]["known"]["refined"]
print(f"refined {100 * f['refined_fraction']:.0f}%, median error {f['error_m']['median']:.1f} m, "
      f"within 25 m {100 * f['within_m']['25']:.0f}%")
PY
