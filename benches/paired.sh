#!/usr/bin/env bash
# hevpr against PyTorch in pairs, for a machine whose speed drifts within minutes: one architecture at one
# batch size, hevpr (f32 and bf16) then PyTorch (fp32 and bf16 autocast), ROUNDS times, each pair seconds
# apart, on THREADS threads (default: every core). Each side runs just after a measurement of the
# machine's f32 FMA peak on those threads (benches/encoder.rs), what the host gave that minute. Prints
# each round's images/s and peaks, then the median ratios, as measured and per GFLOP/s of peak.
#   [THREADS=N] bash benches/paired.sh vitb14 16 [ROUNDS=5]
set -euo pipefail
cd "$(dirname "$0")/.."
arch=$1 batch=$2 rounds=${3:-5}
threads=${THREADS:-$(nproc)}
PY=${PY:-.venv/bin/python}
export HEVPR_MKL=${HEVPR_MKL:-$PWD/build/venv-mkl/lib/libmkl_rt.so.3}
export RAYON_NUM_THREADS=$threads
cargo bench --bench encoder --no-run 2>/dev/null
rates=$(mktemp)
peak() { grep '^machine' <<< "$1" | grep -o "$threads threads [0-9.]*" | cut -d' ' -f3; }
for round in $(seq "$rounds"); do
  h=$(cargo bench --bench encoder -- "$arch" "$batch" 2>/dev/null | grep -E '^(candle|machine)')
  p=$(cargo bench --bench encoder -- peak 2>/dev/null)
  t=$(THREADS=$threads "$PY" benches/encoder_torch.py "$arch" "$batch" 2>/dev/null)
  get() { grep -E "$1" <<< "$2" | grep -o 'images_per_s=[0-9.]*' | cut -d= -f2; }
  hf=$(get ' f32 ' "$h") hb=$(get ' bf16 ' "$h") tf=$(get ' fp32 ' "$t") tb=$(get ' bf16 ' "$t")
  hp=$(peak "$h") tp=$(peak "$p")
  echo "$hf $hb $tf $tb $hp $tp" >> "$rates"
  echo "round $round ($(date +%T)): hevpr f32 $hf bf16 ${hb:-none} (peak $hp GFLOP/s), PyTorch fp32 $tf bf16 $tb (peak $tp) images/s"
done
python3 - "$rates" "$arch" "$batch" "$threads" <<'PY'
import statistics, sys
rows = [[float(v) for v in line.split()] for line in open(sys.argv[1])]
for name, (i, j) in {"f32 / PyTorch fp32": (0, 2), "bf16 / PyTorch bf16": (1, 3)}.items():
    full = [r for r in rows if len(r) == 6]
    if not full:
        continue
    raw = sorted(r[i] / r[j] for r in full)
    per_peak = sorted(r[i] / r[4] / (r[j] / r[5]) for r in full)
    print(f"{sys.argv[2]} batch {sys.argv[3]}, {sys.argv[4]} threads, {name}: median {statistics.median(raw):.2f}x, "
          f"range {raw[0]:.2f}-{raw[-1]:.2f}x; per GFLOP/s of peak {statistics.median(per_peak):.2f}x, "
          f"range {per_peak[0]:.2f}-{per_peak[-1]:.2f}x, over {len(full)} rounds")
PY
rm -f "$rates"
