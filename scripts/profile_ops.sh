#!/usr/bin/env bash
# Where the CPU time of inference and training goes, by kind of operation:
# runs `v2x bench profile` for each (arch, mode) under `perf record`, then
# sums the self time of every sampled symbol into a kind (matrix multiply,
# im2col and copies, samplers and index ops, element-wise arithmetic,
# reductions and softmax, memory allocation and zeroing, pillarisation and
# the rest of our code, and what perf cannot attribute: work inlined into
# thread-pool closures). Prints one markdown table per run and the
# kernels benchmark (matmul peak, the backbone's convolutions).
#
# Usage: [KERNELS=candle|fast] scripts/profile_ops.sh [SECONDS]
# (default 20 s per run, the models' default fast convolutions)
# Needs `perf` (linux-perf) and a release build.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER_RUN=${1:-20}
V2X=${V2X:-target/release/v2x}
[ -x "$V2X" ] || V2X="${CARGO_TARGET_DIR:-target}/release/v2x"
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

# Each sample's call stack (perf's DWARF unwinding, inlined frames
# included) -> one kind: the leaf decides allocation and waiting, else the
# first frame from the leaf up that names an operation. Samples of the
# set-up (simulating the frames, building the model) are left out.
classify='
function kind_of(frame) {
  if (frame ~ /gemm|matmul|MatMul/) return "matmul (gemm kernels)";
  if (frame ~ /[Ii]m2[Cc]ol/) return "im2col (convolution input copies)";
  if (frame ~ /conv2d_tiled|vec_dot/) return "convolution, candle direct kernels (conv2d_tiled, vec_dot)";
  if (frame ~ /conv2d|Conv2D|conv1d|ConvTranspose|conv_transpose/) return "convolution, other";
  if (frame ~ /index_select|IndexSelect|index_add|IndexAdd|gather|Gather|scatter|Scatter|where_cond|WCond/) return "samplers / index ops";
  if (frame ~ /softmax|[Rr]educe|fast_max|fast_sum|max_keepdim|sum_keepdim|argmax/) return "reductions / softmax";
  if (frame ~ /binary_map|unary_map|[Aa]ffine|BinaryOp|UnaryOp|powf|to_dtype|[Cc]mp/) return "element-wise (bn, activations, residuals)";
  if (frame ~ /copy_strided|copy2d|Copy2D|contiguous|transpose/) return "copies / layout";
  if (frame ~ /backward|backprop/) return "autograd bookkeeping";
  if (frame ~ /perception::|sim::/) return "our code (pillars, geometry, targets)";
  return "";
}
function finish() {
  if (n == 0) return;
  if (setup) { skipped++; n = 0; return }
  k = "";
  if (frames[1] ~ /page_fault|clear_page|alloc|malloc|free|memset|memcpy|memmove|mmap|munmap|madvise|memcg|folio|lru|pte_|zap_|unmap/) k = "allocation / page faults / zeroing";
  else if (frames[1] ~ /futex|schedule|finish_task_switch|park|Barrier|spin_lock|spin_unlock|sched_yield|rayon_core::sleep|crossbeam/) k = "threads waiting / synchronising";
  for (i = 1; i <= n && k == ""; i++) k = kind_of(frames[i]);
  if (k == "") k = "unattributed (inlined into thread-pool closures)";
  t[k]++; total++; n = 0;
}
/^[^ \t]/ { finish(); setup = 0; next }
/^[ \t]*$/ { finish(); next }
{
  sub(/^[ \t]*[0-9a-f]+ /, ""); frames[++n] = $0;
  if ($0 ~ /capture_sample|seeded_init|CoopDetector::new|LidarDetector::new|inference_inputs|agent_inputs|coop_train_gt/) setup = 1;
}
END {
  finish();
  for (k in t) printf "| %s | %.1f%% |\n", k, 100 * t[k] / total | "sort -t\"|\" -k3 -nr";
  close("sort -t\"|\" -k3 -nr");
  printf "\n(%d samples of the step; %d set-up samples left out)\n", total, skipped;
}
'

for arch in single_lidar pyramid_lidar ptp prgaf; do
  for mode in forward train; do
    json="$TMP/$arch-$mode.json"
    perf record -q -F 199 --call-graph dwarf,16384 -o "$TMP/perf.data" -- \
      "$V2X" bench profile --arch "$arch" --mode "$mode" --kernels "${KERNELS:-fast}" \
      --seconds "$SECONDS_PER_RUN" > "$json" 2> /dev/null
    p50=$(grep -o '"p50_ms": [0-9.]*' "$json" | awk '{print $2}')
    steps=$(grep -o '"steps": [0-9]*' "$json" | awk '{print $2}')
    echo
    echo "### $arch $mode: p50 ${p50} ms over ${steps} steps"
    echo
    echo "| kind | share of CPU time |"
    echo "|---|---|"
    perf script -i "$TMP/perf.data" 2> /dev/null | awk "$classify"
  done
done
echo
echo '### kernels'
"$V2X" bench kernels
