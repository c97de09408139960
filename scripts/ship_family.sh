#!/usr/bin/env bash
# Ships a family's retrained models: every model of models/<family>/recipe.toml
# moves from the staging directory models/<family>/next/ up to
# models/<family>/, replacing the models trained before the recipe, and the
# tracked weight files no recipe model produces (older fine-tunes and
# variants) are removed. Refuses unless every model of the recipe has its
# weights, card and log and no checkpoint is left (a run still going).
# The cards' paths into next/ are rewritten to the new place; nothing else
# in them changes. Stages the changes with git; commit them after the
# code and docs that name the retired files are updated.
#
# Usage: scripts/ship_family.sh FAMILY
set -euo pipefail
cd "$(dirname "$0")/.."
FAM=${1:?usage: scripts/ship_family.sh FAMILY}
DIR=models/$FAM
NEXT=$DIR/next
RECIPE=$DIR/recipe.toml
[ -f "$RECIPE" ] || { echo "$RECIPE: no such recipe" >&2; exit 1; }
grep -q "^weights_dir = \"$NEXT\"" "$RECIPE" || { echo "$RECIPE: does not stage in $NEXT" >&2; exit 1; }
MODELS=$(sed -n 's/^\[models\.\([A-Za-z0-9_]*\)\]$/\1/p' "$RECIPE")
missing=0
for m in $MODELS; do
  for f in "$NEXT/$m.safetensors" "$NEXT/$m.md" "$NEXT/$m.log.jsonl"; do
    [ -f "$f" ] || { echo "$f: missing" >&2; missing=1; }
  done
  [ -f "$NEXT/$m.ckpt.safetensors" ] && { echo "$NEXT/$m.ckpt.safetensors: a checkpoint is left (still training?)" >&2; missing=1; }
done
[ "$missing" = 0 ] || exit 1
# Retire every tracked model file of the family that is not a recipe model.
for f in $(git ls-files "$DIR" | grep -v "^$NEXT/" | grep -E '\.(safetensors|md|log\.jsonl)$'); do
  name=$(basename "$f"); name=${name%%.*}
  if ! echo "$MODELS" | grep -qx "$name"; then
    git rm -q "$f"
    echo "retired $f"
  fi
done
for m in $MODELS; do
  for ext in safetensors md log.jsonl; do
    mv -f "$NEXT/$m.$ext" "$DIR/$m.$ext"
    git add "$DIR/$m.$ext"
    git rm -q --cached "$NEXT/$m.$ext" 2>/dev/null || true
  done
  sed -i "s#$NEXT/#$DIR/#g" "$DIR/$m.md"
  git add "$DIR/$m.md"
done
rmdir "$NEXT" 2>/dev/null || true
# The recipe now writes beside itself.
sed -i "\#^weights_dir = \"$NEXT\"#d" "$RECIPE"
sed -i "s#$NEXT/#$DIR/#g" models/*/recipe.toml
git add models/*/recipe.toml
echo "shipped $(echo $MODELS | wc -w) models of $FAM; edit the recipe's staging comment, then commit"
