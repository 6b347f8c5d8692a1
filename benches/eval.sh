#!/usr/bin/env bash
# `hevpr eval` on the sample database: queries per second and where the time goes (from report.json),
# against `hevpr query` on the same images in the same run (the lookups alone, one mode, no report).
# Needs `bash scripts/sample.sh` first.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${CARGO_TARGET_DIR:-target}/release/hevpr
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
count=${COUNT:-100}
$bin synth-queries recipes/sample.toml --heights 150,250,350,450,550 --count "$count" --seed 2 --out "$work/q" > /dev/null
start=$EPOCHREALTIME
$bin eval build/sample-db "$work/q/queries.csv" --recipe recipes/sample.toml --out "$work/report" -q --heading known > /dev/null
eval_s=$(python3 -c "print($EPOCHREALTIME - $start)")
start=$EPOCHREALTIME
$bin query build/sample-db "$work"/q/q*.jpg --rotations 1 --json > /dev/null
query_s=$(python3 -c "print($EPOCHREALTIME - $start)")
python3 - "$work/report/report.json" "$eval_s" "$query_s" "$count" <<'PY'
import json, sys
r = json.load(open(sys.argv[1])); eval_s, query_s, n = float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
t = r["timing"]
print(f"{n} queries, {len(r['modes'])} modes (full, HE-VPR(1/5/10)), {r['database']['tiles']} tiles")
print(f"hevpr eval: {eval_s:.1f} s wall, {n / eval_s:.2f} queries/s; hevpr query on the same images: {query_s:.1f} s, "
      f"{n / query_s:.2f} queries/s (eval / query = {query_s / eval_s:.2f}x the rate)")
print(f"inside eval: read {t['read_s']:.2f} s, encode {t['encode_s']:.2f} s, search (all modes) {t['search_s']:.2f} s, "
      f"report and plots {eval_s - t['total_s']:.2f} s plus start-up; encode is {100 * t['encode_s'] / eval_s:.1f}% of the wall time")
PY
