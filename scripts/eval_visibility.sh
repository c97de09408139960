#!/usr/bin/env bash
# Where does early fusion win? Recall by LiDAR visibility (report.json's
# `recall_by_visibility`) of a family's shipped models on unseen worlds,
# plus early fusion with every partner's points cropped to that partner's own
# BEV grid (`--crop-partners`, the coverage a feature map or late fusion's
# detections have). Prints the two tables docs/results.md quotes.
set -euo pipefail
cd "$(dirname "$0")/.."
V2X="${V2X:-cargo run --release --}"
SCENARIO="${SCENARIO:-scenarios/dair_like.toml}"
FAMILY="$(basename "$SCENARIO" .toml)"
# The table also goes to out/scripts/eval_visibility_<family>.md, the source a
# regenerated docs/results.md quotes as a generated block (`v2x docs docs/results.md`).
mkdir -p out/scripts
exec > >(tee "out/scripts/eval_visibility_$FAMILY.md")
# The table is whole on disk when the script returns: at exit, stdout closes
# and the script waits for tee.
TEE=$!
trap 'exec >&-; wait "$TEE"' EXIT
SEEDS="${SEEDS:-101 202}"
FRAMES="${FRAMES:-}"   # e.g. 0..30; empty: all of world.frames
# Extra rows for weights that are not shipped, as label=arch:weights, e.g.
# EXTRA="pyramid_T10=pyramid_lidar:out/experiments/opv2v_pyramid_T10.safetensors"
EXTRA="${EXTRA:-}"
ROWS="${ROWS:-early early_cropped late pyramid_lidar prgaf}"
for e in $EXTRA; do ROWS="$ROWS ${e%%=*}"; done
for seed in $SEEDS; do
  for row in $ROWS; do
    case "$row" in
      early_cropped) args=(--arch early --crop-partners) ;;
      *) args=(--arch "$row") ;;
    esac
    for e in $EXTRA; do
      if [ "${e%%=*}" = "$row" ]; then
        spec="${e#*=}"
        args=(--arch "${spec%%:*}" --weights "${spec#*:}")
      fi
    done
    $V2X eval "${args[@]}" --scenario "$SCENARIO" --set world.seed="$seed" ${FRAMES:+--frames "$FRAMES"} \
      --pictures 0 --out "out/vis/$FAMILY/s$seed/$row" > /dev/null
  done
done
python3 - "$FAMILY" "$SEEDS" "$ROWS" <<'PY'
import json, sys
family, seeds, rows = sys.argv[1], sys.argv[2].split(), sys.argv[3].split()

def pooled(row, group):
    """Recall per stratum over all seeds, weighted by GT count."""
    acc, ap = {}, [0.0, 0.0]
    for s in seeds:
        r = json.load(open(f"out/vis/{family}/s{s}/{row}/report.json"))
        ap[0] += r["ap"]["ap50"] / len(seeds)
        ap[1] += r["ap"]["ap70"] / len(seeds)
        for k, x in r["recall_by_visibility"][group].items():
            e = acc.setdefault(k, [0, 0.0, 0.0])
            e[0] += x["num_gt"]
            e[1] += x["recall50"] * x["num_gt"]
            e[2] += x["recall70"] * x["num_gt"]
    cell = lambda k: f"{acc[k][1] / acc[k][0]:.3f} / {acc[k][2] / acc[k][0]:.3f} ({acc[k][0]})" if k in acc else "-"
    return ap, cell

print("| row | AP50 | AP70 | ego only | both | partners only | 1-9 points | 10-49 points | 50+ points |")
print("|---|---|---|---|---|---|---|---|---|")
for row in rows:
    ap, src = pooled(row, "by_source")
    _, pts = pooled(row, "by_points")
    print(f"| {row} | {ap[0]:.3f} | {ap[1]:.3f} | {src('ego_only')} | {src('both')} | {src('partners_only')} | {pts('1-9')} | {pts('10-49')} | {pts('50+')} |")
print()
print("| row | seen by a partner, inside its grid | outside its grid |")
print("|---|---|---|")
for row in rows:
    _, g = pooled(row, "by_partner_grid")
    print(f"| {row} | {g('inside')} | {g('outside')} |")
PY
