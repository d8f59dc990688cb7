#!/usr/bin/env bash
# The result that counts for the network: meshes from `--depth model` vs `--depth median`
# on scenes never used in training: held-out generated scenes (`gen-scene --split eval`,
# a seed stream the trainer never draws) and the real splats in ../shared/data with their
# ground truth. Prints a Markdown table (Chamfer, F-score@0.01, time per view).
#
#   bash scripts/eval-model.sh [WEIGHTS] [EVAL_SCENES]
set -euo pipefail
cd "$(dirname "$0")/.."
WEIGHTS=${1:-models/tiny.safetensors}
N=${2:-4}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/anygs2mesh-target}
cargo build --release --quiet
B=$CARGO_TARGET_DIR/release/anygs2mesh
W=$(mktemp -d)
trap 'rm -rf "$W"' EXIT
row() { # name scene cameras-args gt gt-transform-args...
  local name=$1 scene=$2 cams=$3 gt=$4; shift 4
  local out=""
  for mode in median model; do
    local extra=""
    [ "$mode" = model ] && extra="--weights $WEIGHTS"
    # shellcheck disable=SC2086
    local log; log=$($B mesh "$scene" $cams --depth $mode $extra -o "$W/$mode.ply" 2>&1 | grep "views in")
    local ms; ms=$(echo "$log" | sed -E 's/.*\(([0-9]+) ms\/view\).*/\1/')
    local js; js=$($B eval "$W/$mode.ply" --gt "$gt" "$@" 2>/dev/null | tail -1)
    local ch f; ch=$(echo "$js" | python3 -c 'import json,sys;print("%.5f"%json.load(sys.stdin)["chamfer"])')
    f=$(echo "$js" | python3 -c 'import json,sys;print("%.3f"%json.load(sys.stdin)["fscore"])')
    out="$out | $ch | $f | $ms ms"
  done
  echo "| $name$out |"
}
echo "| scene | median: Chamfer | F@0.01 | time/view | model: Chamfer | F@0.01 | time/view |"
echo "|---|---|---|---|---|---|---|"
for i in $(seq 0 $((N - 1))); do
  $B gen-scene --split eval --seed 0 --index "$i" --views 24 --resolution 320x240 -o "$W/eval$i" > /dev/null
  row "held-out generated #$i (24 at 320x240)" "$W/eval$i/scene.ply" "--cameras $W/eval$i/cameras.json" "$W/eval$i/gt.obj"
done
D=../shared/data
if [ -d "$D/splats" ]; then
  for s in stanford_bunny_10k.ply stanford_bunny_100k.ply; do
    row "$s (24 at 256x256)" "$D/splats/$s" "--orbit 24 --resolution 256x256" "$D/gt/stanford-bunny.obj" --gt-transform unit-bbox --gt-transform diag:-1,-1,1
  done
fi
