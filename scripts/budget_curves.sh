#!/usr/bin/env bash
# The communication-budget curves of a scenario family (issue 15, "Curves
# that the field draws"), each a `v2x sweep` over unseen worlds with
# intervals, on the family's shipped weights:
#   select   AP50 against bytes: every shared-feature arch at select
#            fractions 1 .. 1/256, beside late and early fusion (run once)
#   codecs   the dense maps through each codec chain (f32, f16, int8; lz4
#            after), beside ptp's learned ratio-32 codec and late fusion
#   rates    the auto budget (ptp, prgaf; ptp also picking its lossy stage
#            per frame, model.auto_codecs) on fixed links 1-1000 Mb/s against
#            the same models' full sharing, late fusion and the ego alone
#            (paired against each of the four)
#   stepped  100 Mb/s that drops to 6 at frame 30 and recovers to 27 at
#            frame 60, every shared-feature arch on the auto budget (on
#            opv2v_like, whose link has no codec, coscoco and prgaf also
#            with model.camera_share_max = 0.5)
#   latency  AP against latency 0-500 ms: late, early and ptp with and
#            without stale data, the stale variants with and without pose
#            compensation (model.stale_pose_compensation; late also with
#            and without moving its boxes on, model.box_extrapolation)
#   camera_share  the auto budget of the archs that also send camera
#            features (prgaf, coscoco) on tight links (1-27 Mb/s), with and without
#            model.camera_share_max = 0.5 (the cameras left out of a frame
#            where they would take over half of its budget), paired
# The select and codecs curves run on a 1000 Mb/s link, so what a point
# sends, not whether it arrives in time, sets its AP; so does opv2v_like's
# latency curve, whose maps would not fit its 27 Mb/s link at 0 ms.
#
# Usage: scripts/budget_curves.sh FAMILY [SECTION...]   (default: all six)
#   SEEDS=7001..7021 (20 unseen worlds)  OUT=out/curves/<family>
#   FRAMES=30 (frames per run; the stepped link's runs take STEPPED_FRAMES=100,
#   as its steps are at frames 30 and 60)
#   STALENESS=300 (model.max_staleness_ms of the stale variants)
#   V2X=path/to/v2x (default: target/release/v2x, else $CARGO_TARGET_DIR's)
#   Relative paths (OUT, V2X) are taken from the repository root.
# Every run is kept (`--reuse`): rerun the same command after a stop and it
# goes on where it stopped. The agents' learned features of each world and
# model are encoded once for all the runs of a 30-frame section
# ($OUT/sim_cache/feature_cache/); the stepped section keeps none
# (--no-feature-cache: each of its runs encodes its frames once anyway).
# Each sweep writes sweep.md / sweep.json and the
# charts into $OUT/<section>/. All six share $OUT/sim_cache (each world's
# ground truth and sensor captures, simulated once: about 0.5 MB per agent
# and frame for a LiDAR-only capture and as much again with the camera, so
# about 4 GB for dair_like's 20 worlds; and each model's agent features of
# the 30-frame sections; delete it when the curves are done).
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/family_common.sh
FAM=${1:?usage: scripts/budget_curves.sh FAMILY [SECTION...]}
shift
family_scenario "$FAM"
SECTIONS=${*:-select codecs rates stepped latency camera_share}
SEEDS=${SEEDS:-7001..7021}
FRAMES=${FRAMES:-30}
STEPPED_FRAMES=${STEPPED_FRAMES:-100}
OUT=${OUT:-out/curves/$FAM}
STALENESS=${STALENESS:-300}
find_v2x
# RAW_LINK: the family's scenario sets no channel codec, so its maps go as
# f32 (opv2v_like; dair_like's link applies int8 + lz4). Its latency curve
# then runs on a faster link and its stepped link also with a camera share
# limit (the two sections say why).
RAW_LINK=
[ "$FAM" = opv2v_like ] && RAW_LINK=1

sweep() {
  local section=$1
  shift
  local frames=$FRAMES keep=()
  # The stepped link runs each (world, model) once, on 100 frames: its
  # features would fill the disk (opv2v_like: about 8 GB a model) for nothing.
  [ "$section" = stepped ] && frames=$STEPPED_FRAMES && keep=(--no-feature-cache)
  echo "== $section: $V2X sweep $SCENARIO --set world.frames=$frames ${keep[*]} $*" >&2
  "$V2X" sweep "$SCENARIO" --seeds "$SEEDS" --set "world.frames=$frames" --reuse \
    --sim-cache "$OUT/sim_cache" "${keep[@]}" --out "$OUT/$section" "$@"
}

# Late fusion sends its boxes raw (int8 would quantise the box coordinates).
LATE_SETS='model.detector=late;model.fallback=none;channel.default.codec=[]'
LATE="late:$LATE_SETS"
SINGLE='single:model.detector=single_lidar;model.fallback=none'
AUTO='model.select=confidence;model.budget_bytes="auto";channel.default.discard_after_ms=100'

for section in $SECTIONS; do
  case $section in
    select)
      sweep select --grid model.select_fraction=1,0.25,0.0625,0.015625,0.00390625 \
        --set channel.default.rate_mbps=1000 \
        --variant 'pyramid_lidar:model.detector=pyramid_lidar;model.select=confidence' \
        --variant 'ptp:model.detector=ptp;model.select=confidence' \
        --variant 'coscoco:model.detector=coscoco;model.select=confidence' \
        --variant 'prgaf:model.detector=prgaf;model.select=confidence' \
        --variant "$LATE" --variant 'early:model.detector=early' \
        --once late --once early --baseline late
      ;;
    codecs)
      AE32=models/$FAM/ptp_ae32.safetensors
      [ -f "$AE32" ] || { echo "$AE32: missing (the family's ratio-32 codec; train it first)" >&2; exit 1; }
      sweep codecs --grid 'channel.default.codec=[],["f16", "lz4"],["int8", "lz4"]' \
        --set channel.default.rate_mbps=1000 \
        --variant 'pyramid_lidar:model.detector=pyramid_lidar' \
        --variant 'ptp:model.detector=ptp' \
        --variant 'coscoco:model.detector=coscoco' \
        --variant 'prgaf:model.detector=prgaf' \
        --variant "ptp_ae32:model.detector=ptp;model.weights=\"$AE32\";channel.default.codec=[\"autoencoder\", \"lz4\"]" \
        --variant "$LATE" --once ptp_ae32 --once late --baseline late
      ;;
    rates)
      sweep rates --grid channel.default.rate_mbps=1,2,6,27,100,1000 \
        --variant "ptp_auto:model.detector=ptp;$AUTO" \
        --variant "prgaf_auto:model.detector=prgaf;$AUTO" \
        --variant "ptp_auto_codecs:model.detector=ptp;$AUTO;model.auto_codecs=[\"f16\", \"int8\"];channel.default.codec=[\"lz4\"]" \
        --variant 'ptp_dense:model.detector=ptp' \
        --variant 'prgaf_dense:model.detector=prgaf' \
        --variant "$LATE" --variant "$SINGLE" --once single --baseline late --baseline single \
        --baseline ptp_dense --baseline prgaf_dense
      ;;
    stepped)
      # The fallback measures the ego alone on every frame, which each
      # segment is checked against (dair_like's scenario has it already;
      # opv2v_like's has none). Late fusion and the single agent turn it off.
      # On a raw link the camera archs' f32 camera features (opv2v_like:
      # 204 KB a partner) cannot fit 6 Mb/s at any selection, so their auto
      # budget also runs with camera_share_max = 0.5 (the camera_share
      # section's remedy). dair_like's int8 + lz4 link carries them, and
      # its section stays as measured.
      share=()
      [ -n "$RAW_LINK" ] && share=(
        --variant "coscoco_auto_share:model.detector=coscoco;$AUTO;model.camera_share_max=0.5"
        --variant "prgaf_auto_share:model.detector=prgaf;$AUTO;model.camera_share_max=0.5")
      sweep stepped --grid channel.default.rate_mbps=100 \
        --set 'channel.default.schedule=[{from_frame=30, rate_mbps=6}, {from_frame=60, rate_mbps=27}]' \
        --set 'model.fallback="single_lidar"' \
        --variant "pyramid_lidar_auto:model.detector=pyramid_lidar;$AUTO" \
        --variant "ptp_auto:model.detector=ptp;$AUTO" \
        --variant "coscoco_auto:model.detector=coscoco;$AUTO" \
        --variant "prgaf_auto:model.detector=prgaf;$AUTO" "${share[@]}" \
        --variant "$LATE" --variant "$SINGLE" --baseline late --baseline single
      ;;
    latency)
      # The link must carry every variant's message within the deadline
      # at 0 ms, so that the latency alone decides what arrives late.
      # dair_like's link does (27 Mb/s, int8 + lz4: ptp's map 118 KB,
      # 35 ms on the air); a raw link does not: on opv2v_like's at 27 Mb/s
      # ptp's f32 map (1.05 MB a partner) takes 311 ms and early's raw
      # points (about 490 KB) 145 ms, late at any latency. A raw link's
      # curve runs at 1000 Mb/s, under 10 ms on the air.
      link=()
      [ -n "$RAW_LINK" ] && link=(--set channel.default.rate_mbps=1000)
      sweep latency --grid channel.default.latency_ms=0,100,200,300,400,500 "${link[@]}" \
        --variant "$SINGLE" \
        --variant "$LATE" \
        --variant "late_stale:$LATE_SETS;model.max_staleness_ms=$STALENESS;model.box_extrapolation=false" \
        --variant "late_stale_cv:$LATE_SETS;model.max_staleness_ms=$STALENESS" \
        --variant "late_stale_raw:$LATE_SETS;model.max_staleness_ms=$STALENESS;model.box_extrapolation=false;model.stale_pose_compensation=false" \
        --variant 'early:model.detector=early' \
        --variant "early_stale:model.detector=early;model.max_staleness_ms=$STALENESS" \
        --variant "early_stale_raw:model.detector=early;model.max_staleness_ms=$STALENESS;model.stale_pose_compensation=false" \
        --variant 'ptp:model.detector=ptp' \
        --variant "ptp_stale:model.detector=ptp;model.max_staleness_ms=$STALENESS" \
        --variant "ptp_stale_raw:model.detector=ptp;model.max_staleness_ms=$STALENESS;model.stale_pose_compensation=false" \
        --once single --baseline single
      ;;
    camera_share)
      sweep camera_share --grid channel.default.rate_mbps=1,2,6,27 \
        --variant "prgaf_auto:model.detector=prgaf;$AUTO" \
        --variant "prgaf_auto_share:model.detector=prgaf;$AUTO;model.camera_share_max=0.5" \
        --variant "coscoco_auto:model.detector=coscoco;$AUTO" \
        --variant "coscoco_auto_share:model.detector=coscoco;$AUTO;model.camera_share_max=0.5" \
        --baseline prgaf_auto --baseline coscoco_auto
      ;;
    *)
      echo "$section: no such section (select, codecs, rates, stepped, latency, camera_share)" >&2
      exit 1
      ;;
  esac
done
