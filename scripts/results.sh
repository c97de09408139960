#!/usr/bin/env bash
# Regenerates what docs/results.md shows for a family on its shipped
# weights, then refreshes the document's generated blocks (`v2x docs`):
#   tables   `v2x tables` (Tables 1-3, Fig. 5/6/7, compression, intervals
#            and paired differences) into out/tables/<family>/
#   curves   scripts/budget_curves.sh (the budget, codec, rate, stepped-link,
#            latency and camera-share sweeps over 20 unseen worlds) into
#            out/curves/<family>/
#   scripts  the recorded eval scripts into out/scripts/: who saw each box
#            (eval_visibility, every family), and dair_like's
#            eval_single_lidar, eval_baselines and sweep_early_channel
#   docs     `v2x docs docs/results.md` on this family's blocks (those whose
#            source is one of the directories above; the other family's are
#            left as they are), then `--check` on them
# On two cores each heavy step runs as two one-thread halves side by side
# (disjoint models for the tables, disjoint worlds for the curves), then
# one invocation over everything that only reads their results and writes
# the pooled tables. Every step is resumable: the tables cache their
# evaluations, the sweeps keep their runs (`--reuse`).
#
# Usage: scripts/results.sh FAMILY [STEP...]   (default: tables curves scripts docs)
#   FRAMES=200 (tables: val frames)   CURVE_FRAMES=30 (frames per sweep run;
#   the stepped link's runs take 100)   CURVE_SECTIONS (default: all six, in the
#   order rates select stepped latency codecs camera_share)
#   SEEDS_A=7001..7011 SEEDS_B=7011..7021 (the curves' two halves; 20 worlds)
#   V2X=path/to/v2x (default: target/release/v2x, else $CARGO_TARGET_DIR's)
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/family_common.sh
FAM=${1:?usage: scripts/results.sh FAMILY [STEP...]}
shift
family_scenario "$FAM"
STEPS=${*:-tables curves scripts docs}
FRAMES=${FRAMES:-200}
CURVE_FRAMES=${CURVE_FRAMES:-30}
CURVE_SECTIONS=${CURVE_SECTIONS:-rates select stepped latency codecs camera_share}
SEEDS_A=${SEEDS_A:-7001..7011}
SEEDS_B=${SEEDS_B:-7011..7021}
find_v2x
export V2X
TABLES=out/tables/$FAM
# The recorded eval scripts of this family beside eval_visibility.sh (which
# runs on every family): dair_like's, none elsewhere.
OWN_SCRIPTS=
[ "$FAM" = dair_like ] && OWN_SCRIPTS="eval_single_lidar eval_baselines sweep_early_channel"

# The two halves of the tables' models, so the two one-thread invocations
# take about as long: the two RG-Attn archs that also run Table 2 and
# Fig. 5/6 (11 evaluations each) against the rest. On opv2v_like a camera
# arch's evaluation of 200 frames takes about 100 s on one thread, a
# LiDAR-only one about 30 s.
HALF_A=ptp,prgaf
HALF_B=coscoco,single_lc,ptp_ae32,ptp_pe_none,ptp_pe_depth_height,single_lidar,early,early_on_single_lidar_weights,late,pyramid_lidar

# Runs "$@" twice side by side, each half on one thread, and fails if either does.
both_halves() {
  local a=$1 b=$2
  shift 2
  RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 bash -c "$a" &
  local pid_a=$!
  RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 bash -c "$b" &
  local pid_b=$!
  local failed=0
  wait "$pid_a" || failed=1
  wait "$pid_b" || failed=1
  [ "$failed" = 0 ] || { echo "a half failed (its output is above)" >&2; exit 1; }
}

for step in $STEPS; do
  case $step in
    tables)
      echo "== tables: $FAM, $FRAMES val frames" >&2
      common="\"$V2X\" tables --scenario $SCENARIO --frames $FRAMES"
      both_halves "$common --only $HALF_A --out $TABLES/half_a > /dev/null" \
                  "$common --only $HALF_B --out $TABLES/half_b > /dev/null"
      "$V2X" tables --scenario "$SCENARIO" --frames "$FRAMES" \
        --cache-from "$TABLES/half_a" --cache-from "$TABLES/half_b" --out "$TABLES" > /dev/null
      ;;
    curves)
      # Section by section, each pooled over all 20 worlds as soon as its two
      # halves are done, so a stopped invocation leaves whole sections.
      first=${SEEDS_A%%..*}
      last=${SEEDS_B##*..}
      for section in $CURVE_SECTIONS; do
        echo "== curves: $FAM $section, worlds $SEEDS_A and $SEEDS_B, $CURVE_FRAMES frames a run (stepped: 100)" >&2
        both_halves "SEEDS=$SEEDS_A FRAMES=$CURVE_FRAMES scripts/budget_curves.sh $FAM $section" \
                    "SEEDS=$SEEDS_B FRAMES=$CURVE_FRAMES scripts/budget_curves.sh $FAM $section"
        # Every run is done: this only pools them (all 20 worlds) into sweep.md.
        SEEDS="$first..$last" FRAMES=$CURVE_FRAMES scripts/budget_curves.sh "$FAM" "$section"
      done
      ;;
    scripts)
      # Who saw each box (the coverage behind early fusion's lead) runs on every family.
      for s in $OWN_SCRIPTS; do
        echo "== scripts/$s.sh" >&2
        scripts/$s.sh > /dev/null
      done
      echo "== scripts/eval_visibility.sh on $SCENARIO" >&2
      SCENARIO="$SCENARIO" scripts/eval_visibility.sh > /dev/null
      ;;
    docs)
      # Only this family's blocks; a family results.md does not quote yet is
      # left to the prose to be written around its new sources.
      if ! grep -qE "(generated|copied) from (out/tables|out/curves)/$FAM/" docs/results.md; then
        echo "== docs: docs/results.md quotes nothing of $FAM yet; its sources are in $TABLES and out/curves/$FAM" >&2
        continue
      fi
      only=(--only "$TABLES" --only "out/curves/$FAM" --only "out/scripts/eval_visibility_$FAM.md")
      for s in $OWN_SCRIPTS; do
        only+=(--only "out/scripts/$s.md")
      done
      "$V2X" docs docs/results.md "${only[@]}"
      "$V2X" docs docs/results.md "${only[@]}" --check
      ;;
    *)
      echo "unknown step $step (tables, curves, scripts, docs)" >&2
      exit 1
      ;;
  esac
done
