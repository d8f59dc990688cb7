#!/usr/bin/env bash
# Fitted photometric scenes (rendering-oriented 3DGS with exact geometry) for training and
# evaluating the depth network (issue 10). Each scene: `photo-scene` on one shape with its
# own seed (texture, room, camera jitter), 64 views at 320x240, fitted with `fit`.
# Cached under $OUT (default ~/.cache/anygs2mesh-fitted); a rerun skips finished scenes
# and resumes an interrupted fit from its checkpoint.
#
# Splits (fixed; evaluation shapes are never used for training or for choosing anything):
#   eval:  cow, suzanne, fandisk                       (seeds 1000+)
#   val:   woody, teapot                               (seeds 2000+; model selection: a
#          zero-thickness sheet and a closed solid, since the two kinds of shape
#          reward opposite depth rules)
#   train: alligator, beetle, cheburashka, homer, rocker-arm, sample (seeds 0+)
#   sheets: sheet0, sheet1, sheet2 (seeds 3000+; training only): procedural open sheets
#          (`photo-scene --mesh sheet:K`), the thin shapes the solids above lack
#   [BIN=path/to/anygs2mesh] scripts/gen-fitted-scenes.sh train|sheets|val|eval [SCENES_PER_SHAPE] [ITERATIONS (default 1500, as in the README table)]
# (BIN: a binary to use instead of building this checkout's, e.g. a copy that a build
# running beside it cannot replace)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/anygs2mesh-target}"
OUT=${OUT:-$HOME/.cache/anygs2mesh-fitted}
SPLIT=${1:-train}
PER=${2:-1}
ITERS=${3:-1500}
DATA=../shared/data/gt/train
case "$SPLIT" in
  train) SHAPES=(alligator beetle cheburashka homer rocker-arm sample); BASE=0 ;;
  val) SHAPES=(woody teapot); BASE=2000 ;;
  eval) SHAPES=(cow suzanne fandisk); BASE=1000 ;;
  sheets) SHAPES=(sheet0 sheet1 sheet2); BASE=3000 ;;
  *) echo "split must be train, sheets, val or eval" >&2; exit 2 ;;
esac
[ -n "${NO_BUILD:-}${BIN:-}" ] || cargo build --release -q
BIN=${BIN:-$CARGO_TARGET_DIR/release/anygs2mesh}
mkdir -p "$OUT/$SPLIT"
for k in $(seq 0 $((PER - 1))); do
  for i in "${!SHAPES[@]}"; do
    shape=${SHAPES[$i]}
    seed=$((BASE + k * 100 + i))
    d="$OUT/$SPLIT/$shape-$seed"
    [ -f "$d/scene.ply" ] && continue
    case $shape in
      sample) mesh=sample ;;
      sheet*) mesh="sheet:$seed" ;;
      *) mesh="$DATA/$shape.obj" ;;
    esac
    echo "== $SPLIT $shape seed $seed -> $d"
    "$BIN" photo-scene --mesh "$mesh" -o "$d" --views 64 --resolution 320x240 --iterations "$ITERS" --seed "$seed" --json > "$d.log" 2>&1 \
      || { echo "failed: see $d.log" >&2; exit 1; }
    tail -1 "$d.log"
  done
done
