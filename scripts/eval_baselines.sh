#!/usr/bin/env bash
# single_lidar vs the cooperative baselines (early: merged points, on its
# merged-cloud weights; late: merged boxes, on the single_lidar weights) on
# unseen dair_like worlds, the family's shipped weights. Prints the table
# docs/results.md quotes.
set -euo pipefail
cd "$(dirname "$0")/.."
# The table also goes to out/scripts/eval_baselines.md, the source a regenerated
# docs/results.md quotes as a generated block (`v2x docs docs/results.md`).
mkdir -p out/scripts
exec > >(tee out/scripts/eval_baselines.md)
# The table is whole on disk when the script returns: at exit, stdout closes
# and the script waits for tee.
TEE=$!
trap 'exec >&-; wait "$TEE"' EXIT
V2X="${V2X:-cargo run --release --}"
echo "| arch | seed 101 | seed 202 | seed 303 | seed 404 | seed 505 | mean AP50 |"
echo "|---|---|---|---|---|---|---|"
for arch in single_lidar early late; do
  row="| $arch"
  for seed in 101 202 303 404 505; do
    out="out/eval/${arch}_dair_like_seed$seed"
    $V2X eval --arch "$arch" --scenario scenarios/dair_like.toml --set world.seed=$seed --pictures 2 --out "$out" > /dev/null
    row="$row | $(python3 -c "import json; print('%.3f' % json.load(open('$out/report.json'))['ap']['ap50'])")"
  done
  mean=$(python3 -c "import json; v=[json.load(open('out/eval/${arch}_dair_like_seed%d/report.json' % s))['ap']['ap50'] for s in (101,202,303,404,505)]; print('%.3f' % (sum(v)/len(v)))")
  echo "$row | $mean |"
done
