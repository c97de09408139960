#!/usr/bin/env bash
# Evaluates the shipped dair_like single_lidar model on worlds and scenario
# variants it was never trained on (training seeds are hashed from the base seed, so
# small seeds never coincide with them). Writes out/eval/<name>/report.json;
# docs/results.md quotes these reports.
set -euo pipefail
cd "$(dirname "$0")/.."
# The table also goes to out/scripts/eval_single_lidar.md, the source a regenerated
# docs/results.md quotes as a generated block (`v2x docs docs/results.md`).
mkdir -p out/scripts
exec > >(tee out/scripts/eval_single_lidar.md)
# The table is whole on disk when the script returns: at exit, stdout closes
# and the script waits for tee.
TEE=$!
trap 'exec >&-; wait "$TEE"' EXIT
V2X="${V2X:-cargo run --release --}"
run() { name=$1; shift; $V2X eval --arch single_lidar --out "out/eval/$name" "$@" > /dev/null; \
  python3 -c "import json,sys; r=json.load(open('out/eval/$name/report.json'))['ap']; b=r['by_range']; print('| $name | %.3f | %.3f | %.3f | %s | %.3f / %.3f / %.3f |' % (r['ap30'], r['ap50'], r['ap70'], r['num_gt'], b['0-30']['ap50'], b['30-50']['ap50'], b['50+']['ap50']))"; }
echo "| eval set | AP30 | AP50 | AP70 | GT boxes | AP50 by range 0-30 / 30-50 / 50+ m |"
echo "|---|---|---|---|---|---|"
for seed in 101 202 303 404 505; do
  run "dair_like_seed$seed" --scenario scenarios/dair_like.toml --set world.seed=$seed
done
run dair_like_dense_seed101 --scenario scenarios/dair_like.toml --set world.seed=101 --set world.traffic_density=60
# Another layout (grid town), agent set and LiDAR, on the dair_like weights:
# how far the detector carries to a scenario it was never trained on.
run opv2v_like_on_dair_like_weights --scenario scenarios/opv2v_like.toml --weights models/dair_like/single_lidar.safetensors
