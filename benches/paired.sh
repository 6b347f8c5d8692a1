#!/usr/bin/env bash
# hevpr against PyTorch in pairs, for a machine whose speed drifts within minutes: one architecture at one
# batch size, hevpr (f32 and bf16) then PyTorch (fp32 and bf16 autocast), ROUNDS times, each pair seconds
# apart; prints each round's images/s and ratios, then the median ratios.
#   bash benches/paired.sh vitb14 16 [ROUNDS=5]
set -euo pipefail
cd "$(dirname "$0")/.."
arch=$1 batch=$2 rounds=${3:-5}
PY=${PY:-.venv/bin/python}
export HEVPR_MKL=${HEVPR_MKL:-$PWD/build/venv-mkl/lib/libmkl_rt.so.3}
cargo bench --bench encoder --no-run 2>/dev/null
rates=$(mktemp)
for round in $(seq "$rounds"); do
  h=$(cargo bench --bench encoder -- "$arch" "$batch" 2>/dev/null | grep -E '^candle')
  t=$(THREADS=$(nproc) "$PY" benches/encoder_torch.py "$arch" "$batch" 2>/dev/null)
  get() { grep -E "$1" <<< "$2" | grep -o 'images_per_s=[0-9.]*' | cut -d= -f2; }
  hf=$(get ' f32 ' "$h") hb=$(get ' bf16 ' "$h") tf=$(get ' fp32 ' "$t") tb=$(get ' bf16 ' "$t")
  echo "$hf $hb $tf $tb" >> "$rates"
  echo "round $round ($(date +%T)): hevpr f32 $hf bf16 ${hb:-none}, PyTorch fp32 $tf bf16 $tb images/s"
done
python3 - "$rates" "$arch" "$batch" <<'PY'
import statistics, sys
rows = [line.split() for line in open(sys.argv[1])]
def ratios(i, j):
    return sorted(float(r[i]) / float(r[j]) for r in rows if len(r) == 4)
for name, (i, j) in {"f32 / PyTorch fp32": (0, 2), "bf16 / PyTorch bf16": (1, 3)}.items():
    rs = ratios(i, j)
    if rs:
        print(f"{sys.argv[2]} batch {sys.argv[3]} {name}: median {statistics.median(rs):.2f}x, "
              f"range {rs[0]:.2f}-{rs[-1]:.2f}x over {len(rs)} rounds")
PY
rm -f "$rates"
