#!/usr/bin/env bash
# Trains models of a family's recipe one after the other, each resumed from
# its checkpoint when an earlier invocation was stopped (`--resume` is
# exact) and skipped once its weights and card exist. Safe to rerun after a
# kill: it picks up where the last checkpoint left off.
#
# Usage: scripts/train_recipe.sh models/<family>/recipe.toml MODEL [MODEL...]
#   V2X=path/to/v2x to use a given binary (default: target/release/v2x).
# On a 2-core machine, two queues with RAYON_NUM_THREADS=1, each on its own
# models, train 1.47x the models per hour of one queue on two threads, with
# the same numbers (docs/benchmarks.md, "Step 8").
set -euo pipefail
cd "$(dirname "$0")/.."
RECIPE=$1
shift
V2X=${V2X:-target/release/v2x}
[ -x "$V2X" ] || V2X="${CARGO_TARGET_DIR:-target}/release/v2x"
# The recipe's weights_dir (default: the recipe's directory).
DIR=$(sed -n 's/^weights_dir *= *"\(.*\)"/\1/p' "$RECIPE")
DIR=${DIR:-$(dirname "$RECIPE")}
for m in "$@"; do
  # Done once the card is written (the weights are saved just before the
  # final validation and the card; a kill between them resumes).
  if [ -f "$DIR/$m.safetensors" ] && [ -f "$DIR/$m.md" ]; then
    echo "$m: $DIR/$m.md exists, skipped"
    continue
  fi
  ck="$DIR/$m.ckpt.safetensors"
  if [ -f "$ck" ]; then
    echo "$m: resuming from $ck"
    "$V2X" train --recipe "$RECIPE" --model "$m" --resume "$ck"
  else
    echo "$m: from the start"
    "$V2X" train --recipe "$RECIPE" --model "$m"
  fi
  # Finished (weights and card written): the checkpoint has served
  # (scripts/ship_family.sh refuses while one is left).
  if [ -f "$DIR/$m.safetensors" ] && [ -f "$DIR/$m.md" ]; then
    rm -f "$ck"
  fi
done
