#!/usr/bin/env bash
# candle's conv2d against im2col + gemm (perception::fast_conv) on whole
# models: `v2x bench profile` of each (arch, mode) with --kernels candle and
# --kernels fast, one after the other, SECONDS each; prints a markdown table
# with the ratio. Then `v2x bench kernels` (both paths on the backbone's
# convolutions, interleaved in one run).
#
# Usage: scripts/compare_kernels.sh [SECONDS]   (default 12 s per run)
set -euo pipefail
cd "$(dirname "$0")/.."
S=${1:-12}
V2X=${V2X:-target/release/v2x}
[ -x "$V2X" ] || V2X="${CARGO_TARGET_DIR:-target}/release/v2x"
p50() { "$V2X" bench profile --arch "$1" --mode "$2" --kernels "$3" --seconds "$S" 2> /dev/null |
  grep -o '"p50_ms": [0-9.]*' | awk '{print $2}'; }
echo "| arch | step | candle p50 | fast p50 | candle / fast |"
echo "|---|---|---|---|---|"
for arch in single_lidar pyramid_lidar ptp prgaf; do
  for mode in forward train; do
    c=$(p50 "$arch" "$mode" candle)
    f=$(p50 "$arch" "$mode" fast)
    awk -v a="$arch" -v m="$mode" -v c="$c" -v f="$f" \
      'BEGIN { printf "| %s | %s | %.1f ms | %.1f ms | %.2fx |\n", a, m, c, f, c / f }'
  done
done
echo
"$V2X" bench kernels
