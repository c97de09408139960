#!/usr/bin/env bash
# Early fusion (raw points) through the emulated channel in `v2x run`: AP50
# and bytes on air for a few link settings, 50 frames of dair_like each.
# The fusion server detects on what arrived by the 100 ms deadline.
set -euo pipefail
cd "$(dirname "$0")/.."
# The table also goes to out/scripts/sweep_early_channel.md, the source a regenerated
# docs/results.md quotes as a generated block (`v2x docs docs/results.md`).
mkdir -p out/scripts
exec > >(tee out/scripts/sweep_early_channel.md)
# The table is whole on disk when the script returns: at exit, stdout closes
# and the script waits for tee.
TEE=$!
trap 'exec >&-; wait "$TEE"' EXIT
V2X="${V2X:-cargo run --release --}"
echo "| link (RSU -> vehicle) | RSU delivered / late | AP30 | AP50 | AP70 | Mb per frame on air |"
echo "|---|---|---|---|---|---|"
row() { name=$1; shift; out="out/sweep_early/$name"
  mkdir -p "$out"
  # The run's messages go to its directory; a failed run shows them and stops the script.
  $V2X run scenarios/dair_like.toml --set model.fallback=none --set 'channel.default.codec=[]' --set world.frames=50 --set 'model.share=["raw_points"]' --set model.detector=early "$@" --out "$out" > "$out/run.log" 2>&1 \
    || { cat "$out/run.log" >&2; echo "$name: v2x run failed" >&2; exit 1; }
  python3 -c "import json; r=json.load(open('$out/report.json')); a=r['detection']['ap']; l=r['ledger']['per_link']['rsu']; print('| $name | %d / %d | %.3f | %.3f | %.3f | %.2f |' % (l['delivered'], l['late'], a['ap30'], a['ap50'], a['ap70'], r['bytes_on_air']['mbit_per_frame']))"; }
row "link cut (ego alone)" --set 'channel.links.rsu.loss={ kind = "bernoulli", p = 1.0 }'
row "2000 Mb/s" --set channel.default.rate_mbps=2000
row "2000 Mb/s, pose noise 0.4 m / 0.4 deg" --set channel.default.rate_mbps=2000 --set 'channel.default.pose_noise={ sigma_p_m = 0.4, sigma_r_deg = 0.4 }'
row "27 Mb/s (802.11p max)" --set channel.default.rate_mbps=27
row "27 Mb/s, f16 + lz4" --set channel.default.rate_mbps=27 --set 'channel.default.codec=["f16", "lz4"]'
row "100 Mb/s, f16 + lz4" --set channel.default.rate_mbps=100 --set 'channel.default.codec=["f16", "lz4"]'
